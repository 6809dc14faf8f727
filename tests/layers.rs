//! docs/architecture.md's layer table against the code: every `crate::` path in a module's files (its `use` lines,
//! paths written out, doc links) names a module its row lists, every module listed there is used, every module of
//! the library has a row, and the table has no cycle.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// The top-level module a source file belongs to (`src/cell/run.rs` -> `cell`), None for the crate's roots.
fn module_of(path: &Path) -> Option<String> {
    let rel = path.strip_prefix("src").ok()?;
    let first = rel.components().next()?.as_os_str().to_str()?;
    let name = first.strip_suffix(".rs").unwrap_or(first);
    (!matches!(name, "main" | "lib" | "cli")).then(|| name.to_string())
}

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// What each module of the library uses of the others, read from its files.
fn used() -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(Path::new("src"), &mut files);
    let mut used: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for file in files {
        let Some(module) = module_of(&file) else { continue };
        let text = std::fs::read_to_string(&file).unwrap();
        let uses = used.entry(module.clone()).or_default();
        for (at, _) in text.match_indices("crate::") {
            let name: String = text[at + 7..]
                .chars()
                .take_while(|c| c.is_ascii_lowercase() || *c == '_' || c.is_ascii_digit())
                .collect();
            if !name.is_empty() && name != module {
                uses.insert(name);
            }
        }
    }
    used
}

/// The layer table: each module listed in a row's first cell, with the modules its second cell names.
fn table() -> BTreeMap<String, BTreeSet<String>> {
    let doc = std::fs::read_to_string("docs/architecture.md").unwrap();
    let section = doc.split("### Layers").nth(1).expect("a Layers section").split("\n## ").next().unwrap();
    let ticked = |cell: &str| -> Vec<String> { cell.split('`').skip(1).step_by(2).map(str::to_string).collect() };
    let mut rows = BTreeMap::new();
    for line in section.lines().filter(|l| l.starts_with("| `")) {
        let cells: Vec<&str> = line.split('|').collect();
        let uses: BTreeSet<String> = ticked(cells[2]).into_iter().collect();
        for module in ticked(cells[1]).into_iter().filter(|m| m != "main.rs" && m != "cli") {
            rows.insert(module, uses.clone());
        }
    }
    rows
}

#[test]
fn the_layer_table_says_what_each_module_uses_and_has_no_cycle() {
    let used = used();
    let table = table();
    let mut wrong = Vec::new();
    for (module, uses) in &used {
        match table.get(module) {
            None => wrong.push(format!("`{module}` has no row")),
            Some(listed) => {
                let unlisted: Vec<_> = uses.difference(listed).collect();
                let unused: Vec<_> = listed.difference(uses).collect();
                if !unlisted.is_empty() {
                    wrong.push(format!("`{module}` uses {unlisted:?}, not in its row"));
                }
                if !unused.is_empty() {
                    wrong.push(format!("`{module}`'s row lists {unused:?}, which it does not use"));
                }
            }
        }
    }
    for module in table.keys().filter(|m| !used.contains_key(*m)) {
        wrong.push(format!("the row of `{module}` names no module of the library"));
    }
    assert!(wrong.is_empty(), "docs/architecture.md's layer table against the code:\n{}", wrong.join("\n"));

    // No cycle: modules taken away once nothing left uses them, until none is left.
    let mut left = table.clone();
    while !left.is_empty() {
        let free: Vec<String> = left
            .iter()
            .filter(|(_, uses)| uses.iter().all(|u| !left.contains_key(u)))
            .map(|(m, _)| m.clone())
            .collect();
        assert!(!free.is_empty(), "a cycle among {:?}", left.keys().collect::<Vec<_>>());
        for m in free {
            left.remove(&m);
        }
    }
}
