//! README's examples, run as a user runs them. Each example is read from README.md itself: the command after `$ `
//! is run, and every line README shows under it must come out, in order (a line "..." stands for lines left out).
//! Where the truth is known the output is also judged by it: the recorded frames in examples/recorded were rendered
//! from scenarios/demo.toml, so every object found and every pick planned is checked against that scenario.

mod common;

use common::{config, sorter};
use nalgebra::Point3;
use opencv::prelude::{MatTraitConst, MatTraitConstManual};
use serde_json::Value;
use sorter::kinematics::{Joints, Kinematics};
use std::path::Path;
use std::process::Output;

const RECORDED: &str = "examples/recorded";

fn manifest_path(path: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path).to_str().unwrap().to_string()
}

/// The output README shows for `$ command`: the lines after it, up to a blank line or the next `$`.
fn readme_example(command: &str) -> Vec<String> {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let mut lines = readme.lines().skip_while(|l| l.trim() != format!("$ {command}"));
    assert!(lines.next().is_some(), "README has no example `$ {command}`");
    lines
        .take_while(|l| !l.trim().is_empty() && !l.trim_start().starts_with("$ "))
        .map(|l| l.strip_prefix("    ").unwrap_or(l).to_string())
        .collect()
}

/// Runs README's `$ sorter ARGS` example (with `replace` applied to its arguments, for paths) and checks that
/// every line README shows is in the output (stdout, then stderr), in order. Returns the output.
fn run_example(command: &str, replace: &[(&str, &str)]) -> Output {
    let args: Vec<String> = command
        .strip_prefix("sorter ")
        .unwrap()
        .split_whitespace()
        .map(|a| replace.iter().fold(a.to_string(), |a, (from, to)| a.replace(from, to)))
        .collect();
    let out = sorter(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let got: Vec<&str> = text.lines().collect();
    let mut at = 0;
    for want in readme_example(command) {
        if want.trim() == "..." {
            continue;
        }
        let want = replace.iter().fold(want, |w, (from, to)| w.replace(from, to));
        match got[at..].iter().position(|g| *g == want) {
            Some(k) => at += k + 1,
            None => panic!("`{command}`: README shows\n{want}\nwhich is not in the output (after line {at}):\n{text}"),
        }
    }
    out
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap_or_else(|| panic!("not an array: {v}")).iter().map(|x| x.as_f64().unwrap()).collect()
}

fn json(out: &Output) -> Value {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("one JSON document")
}

#[test]
fn the_kinematics_examples() {
    for command in ["sorter kin fk -30 10 0 0", "sorter kin ik 200 0 10 90", "sorter kin jacobian 0 20 -79.38 10"] {
        assert!(run_example(command, &[]).status.success(), "{command}");
    }
    let out = run_example("sorter kin ik 600 0 100 90", &[]);
    assert_eq!(readme_example("echo $?"), ["2"]);
    assert_eq!(out.status.code(), Some(2));
}

/// The starred line of `kin ik`'s solutions, and the `joints` line it must agree with.
fn chosen(out: &Output) -> (String, String) {
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let star = text.lines().find(|l| l.starts_with("* ")).unwrap_or_else(|| panic!("nothing marked: {text}"));
    let joints = text.lines().next().unwrap().strip_prefix("joints ").unwrap().to_string();
    assert!(star.ends_with(&joints), "the marked solution is not the joints given: {text}");
    (star[2..].split("  ").next().unwrap().to_string(), joints)
}

#[test]
fn kin_ik_near_picks_the_valid_solution_nearest_the_given_joints() {
    // Behind and to the left of the base, two solutions are within the limits: the base facing the target
    // (q1 174 deg) and turned around leaning back (q1 -6 deg). From the init pose the turned base is nearer.
    let target = ["-300", "30", "100", "45"];
    let mut args = vec!["kin", "ik"];
    args.extend(target);
    let (branch, _) = chosen(&sorter(&args));
    assert_eq!(branch, "base turned around, elbow up");
    args.extend(["--near", "170", "30", "-30", "40"]);
    let (branch, joints) = chosen(&sorter(&args));
    assert_eq!(branch, "base forward, elbow up");
    // The same through --json, and the joints reach the target.
    args.push("--json");
    let v = json(&sorter(&args));
    let q = floats(&v["joints_deg"]);
    assert_eq!(joints, format!("({:.3}, {:.3}, {:.3}, {:.3}) deg", q[0], q[1], q[2], q[3]));
    let valid = v["solutions"].as_array().unwrap().iter().filter(|s| s["refused"].is_null()).count();
    assert_eq!(valid, 2, "{v}");
    let pose = Kinematics::default().fk(&Joints::from_deg([q[0], q[1], q[2], q[3]]));
    let want = [-300.0, 30.0, 100.0];
    assert!((0..3).all(|i| (pose.position_mm[i] - want[i]).abs() < 1e-6), "{pose:?}");
    assert!((pose.pitch_rad.to_degrees() - 45.0).abs() < 1e-6);
}

/// Where the demo scenario's objects are (robot frame, mm) and what they are: the recorded frames show them.
fn demo_truth() -> Vec<(String, &'static str, Point3<f64>)> {
    let c = config();
    let scenario = sorter::sim::scenario::Scenario::load(
        Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/demo.toml")),
        &c,
    )
    .unwrap();
    scenario
        .objects
        .iter()
        .map(|o| {
            let p = c.robot_from_board() * Point3::new(o.board_mm[0], o.board_mm[1], 0.0);
            // Balls by their centre (the radius up), other objects at half their height: 10 mm for all of these.
            let kind = if o.kind == sorter::sim::scenario::Kind::Ball { "ball" } else { "object" };
            (o.color.clone(), kind, Point3::new(p.x, p.y, 10.0))
        })
        .collect()
}

/// Each detection of a `detect` or `dry-run` JSON frame matched to its own truth object (colour, kind, within
/// 1 mm, as README says of positions through `calibrate` and `register`); returns the truth index of each.
fn match_truth(detections: &[Value], truth: &[(String, &str, Point3<f64>)], what: &str) -> Vec<usize> {
    let mut used = vec![false; truth.len()];
    detections
        .iter()
        .map(|d| {
            let p = floats(&d["robot_mm"]);
            let (k, err) = truth
                .iter()
                .enumerate()
                .filter(|(k, t)| !used[*k] && d["color"] == t.0.as_str() && d["kind"] == t.1)
                .map(|(k, t)| (k, (t.2.x - p[0]).hypot(t.2.y - p[1]) + (t.2.z - p[2]).abs()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap_or_else(|| panic!("{what}: {d} matches no object of the scenario"));
            assert!(err < 1.0, "{what}: {d} is {err:.3} mm from the truth {:?}", truth[k]);
            used[k] = true;
            k
        })
        .collect()
}

#[test]
fn the_dry_run_example_on_the_shipped_frames_plans_what_the_truth_needs() {
    let command = "sorter dry-run --images examples/recorded --calib examples/recorded/camera.yml --extrinsics \
                   examples/recorded/extrinsics.yml";
    let out = run_example(command, &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let args: Vec<&str> = command.split_whitespace().skip(1).chain(["--json"]).collect();
    let doc = json(&sorter(&args));
    let c = config();
    let kin = c.kinematics();
    let truth = demo_truth();
    let frames = doc["frames"].as_array().unwrap();
    let names: Vec<&str> = frames.iter().map(|f| f["file"].as_str().unwrap().rsplit('/').next().unwrap()).collect();
    assert_eq!(names, ["frame_000.jpg", "frame_005.jpg", "frame_015.jpg"]);
    let mut picks = 0;
    for f in frames {
        let name = f["file"].as_str().unwrap();
        let detections = f["detections"].as_array().unwrap();
        let matched = match_truth(detections, &truth, name);
        // The yellow ball put down 2 s in is on the last frame only (README's `detect` example shows it there);
        // everything else on all three.
        let late = truth.len() - 1;
        let want = if name.ends_with("frame_015.jpg") { truth.len() } else { late };
        assert_eq!(matched.len(), want, "{name}: {detections:?}");
        // Passes colour by colour in the config's order, each object of the colour once, to its colour's bin.
        let passes = f["passes"].as_array().unwrap();
        let colors: Vec<&str> = passes.iter().map(|p| p["color"].as_str().unwrap()).collect();
        let order: Vec<&str> = c.colors.iter().map(|k| k.name.as_str()).collect();
        assert_eq!(colors, order, "{name}");
        let park = kin.fk(&Joints::from_deg(c.motion.park_deg)).position_mm;
        for pass in passes {
            let color = pass["color"].as_str().unwrap();
            let mut hand = park;
            let mut left: Vec<usize> = (0..detections.len()).filter(|&i| detections[i]["color"] == color).collect();
            for pick in pass["picks"].as_array().unwrap() {
                let i = pick["detection"].as_u64().unwrap() as usize;
                let p = floats(&detections[i]["robot_mm"]);
                // Nearest first, from where the hand is (parked, then over the last bin).
                let d = |k: &usize| {
                    let q = floats(&detections[*k]["robot_mm"]);
                    (q[0] - hand.x).hypot(q[1] - hand.y)
                };
                let nearest = left.iter().min_by(|a, b| d(a).total_cmp(&d(b))).copied();
                assert_eq!(Some(i), nearest, "{name}: {color} picked out of order");
                left.retain(|&k| k != i);
                let bin = c.bin_of(color).unwrap();
                assert_eq!(pick["bin"], bin);
                let plan = &pick["plan"];
                assert!(pick["skipped"].is_null() && plan.is_object(), "{name}: {pick}");
                // The plan's joints put the grasp point on the object at the plan's pitch, the hand the approach
                // height above it, and over the bin at its drop point pointing down; all within the limits.
                let at = |key: &str| {
                    let q = floats(&plan[key]);
                    let q = Joints::from_deg([q[0], q[1], q[2], q[3]]);
                    assert!(kin.refusal(&q).is_none(), "{name}: {key} {q:?}");
                    kin.fk(&q)
                };
                let pitch = plan["pitch_deg"].as_f64().unwrap();
                let (grasp, above, over) = (at("grasp_deg"), at("above_deg"), at("over_bin_deg"));
                let drop = c.bins[bin].position_mm;
                for (pose, want, pitch_deg) in [
                    (grasp, [p[0], p[1], p[2]], pitch),
                    (above, [p[0], p[1], p[2] + c.cell.approach_mm], pitch),
                    (over, drop, 90.0),
                ] {
                    assert!((0..3).all(|k| (pose.position_mm[k] - want[k]).abs() < 1e-6), "{name}: {pose:?} {want:?}");
                    assert!((pose.pitch_rad.to_degrees() - pitch_deg).abs() < 1e-6, "{name}: {pose:?}");
                }
                assert!((c.cell.min_grasp_pitch_deg..=90.0).contains(&pitch));
                let durations = floats(&plan["durations_s"]);
                assert!(durations.len() == 4 && durations.iter().all(|&t| t > 0.0), "{durations:?}");
                hand = over.position_mm;
                picks += 1;
            }
            assert!(left.is_empty(), "{name}: {color} objects not planned: {left:?}");
        }
    }
    assert_eq!(picks, 7 + 7 + 8);
}

#[test]
fn the_detect_example_and_its_tuning_aids() {
    let dir = common::temp_dir("detect");
    let seen = dir.join("seen.png");
    let command = "sorter detect examples/recorded/frame_015.jpg --calib examples/recorded/camera.yml --extrinsics \
                   examples/recorded/extrinsics.yml --annotate /tmp/seen.png";
    let out = run_example(command, &[("/tmp/seen.png", seen.to_str().unwrap())]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let annotated = sorter::vision::photo::load_color(&seen).unwrap();
    assert_eq!(annotated.size().unwrap(), opencv::core::Size::new(1280, 720));

    let frame = format!("{RECORDED}/frame_015.jpg");
    let calib = ["--calib", "examples/recorded/camera.yml", "--extrinsics", "examples/recorded/extrinsics.yml"];
    let masks = dir.join("masks");
    let mut args = vec!["detect", frame.as_str(), "--json", "--masks", masks.to_str().unwrap()];
    args.extend(calib);
    let found = json(&sorter(&args));
    let detections = found["detections"].as_array().unwrap();
    assert_eq!(match_truth(detections, &demo_truth(), "frame_015").len(), 8);
    // --masks: one mask per colour, white where that colour was classified: on every object of that colour's
    // centre and on no other object's, and little else.
    let c = config();
    for color in c.colors.iter().map(|k| k.name.as_str()) {
        let path = masks.join(format!("mask_{color}.png"));
        let mask = opencv::imgcodecs::imread(path.to_str().unwrap(), opencv::imgcodecs::IMREAD_UNCHANGED).unwrap();
        assert_eq!((mask.cols(), mask.rows(), mask.channels()), (1280, 720, 1), "{color}");
        let bytes = mask.data_bytes().unwrap();
        assert!(bytes.iter().all(|&b| b == 0 || b == 255), "{color}: not a binary mask");
        let white = bytes.iter().filter(|&&b| b == 255).count();
        assert!(white > 0 && white < 1280 * 720 / 50, "{color}: {white} white pixels");
        for d in detections {
            let px = floats(&d["pixel"]);
            let at = bytes[px[1].round() as usize * 1280 + px[0].round() as usize];
            assert_eq!(at == 255, d["color"] == color, "{color} mask at {d}");
        }
    }
    // --hsv over a 20 x 20 px square inside each ball: 400 px, the 5th/50th/95th percentiles of H, S and V those
    // of OpenCV's own HSV of that square (imread, cvtColor), the median within the colour's configured range, and
    // the suggested range covering the percentiles.
    let bgr = opencv::imgcodecs::imread(manifest_path(&frame).as_str(), opencv::imgcodecs::IMREAD_COLOR).unwrap();
    let mut hsv_image = opencv::core::Mat::default();
    opencv::imgproc::cvt_color(&bgr, &mut hsv_image, opencv::imgproc::COLOR_BGR2HSV, 0).unwrap();
    let all = hsv_image.data_bytes().unwrap();
    for d in detections.iter().filter(|d| d["kind"] == "ball") {
        let px = floats(&d["pixel"]);
        let (x0, y0) = ((px[0] - 10.0).round() as usize, (px[1] - 10.0).round() as usize);
        let (x, y) = (x0.to_string(), y0.to_string());
        let mut args = vec!["detect", frame.as_str(), "--hsv", &x, &y, "20", "20"];
        args.extend(calib);
        let text = String::from_utf8_lossy(&sorter(&args).stdout).into_owned();
        args.push("--json");
        let v = json(&sorter(&args));
        let hsv = &v["hsv"];
        assert_eq!(hsv["pixels"], 400);
        let [h, s, val] = ["h", "s", "v"].map(|k| floats(&hsv[k]));
        let percentiles = |channel: usize| {
            let mut values: Vec<f64> = (y0..y0 + 20)
                .flat_map(|row| (x0..x0 + 20).map(move |col| (row, col)))
                .map(|(row, col)| f64::from(all[(row * 1280 + col) * 3 + channel]))
                .collect();
            values.sort_by(f64::total_cmp);
            vec![values[20], values[200], values[380]]
        };
        assert_eq!((s.clone(), val.clone()), (percentiles(1), percentiles(2)), "{d}: S and V percentiles");
        if h[0] <= h[2] {
            assert_eq!(h, percentiles(0), "{d}: H percentiles");
        }
        let color = c.colors.iter().find(|k| d["color"] == k.name.as_str()).unwrap();
        let within = |r: &[i64; 6]| {
            let m = [h[1], s[1], val[1]].map(|x| x as i64);
            (0..3).all(|i| r[i] <= m[i] && m[i] <= r[i + 3])
        };
        assert!(color.hsv.iter().any(within), "{d}: median HSV {h:?} {s:?} {val:?} outside {:?}", color.hsv);
        let suggested: Vec<[i64; 6]> = serde_json::from_value(hsv["suggested"].clone()).unwrap();
        let covered =
            |x: [f64; 3]| suggested.iter().any(|r| (0..3).all(|i| r[i] as f64 <= x[i] && x[i] <= r[i + 3] as f64));
        for q in 0..3 {
            assert!(covered([h[q], s[q], val[q]]), "{d}: percentile {q} not covered by {suggested:?}");
        }
        // The text form, as README shows it.
        let line = format!(
            "HSV over 400 px: H {}..{} (median {}), S {}..{} ({}), V {}..{} ({}) [5th..95th percentile]",
            h[0], h[2], h[1], s[0], s[2], s[1], val[0], val[2], val[1]
        );
        assert!(text.contains(&line), "{text}");
        assert!(text.contains(&format!("suggested: hsv = {suggested:?}")), "{text}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_sim_render_example_writes_what_it_says() {
    let dir = common::temp_dir("render");
    let out_dir = dir.join("cell");
    let out = run_example(
        "sorter sim render --scenario scenarios/demo.toml --out /tmp/cell --calibration-views 18",
        &[("/tmp/cell", out_dir.to_str().unwrap())],
    );
    assert!(out.status.success());
    let truth: Value = serde_json::from_slice(&std::fs::read(out_dir.join("truth.json")).unwrap()).unwrap();
    let files: Vec<String> = (0..18).map(|k| format!("calib_{k:03}.png")).chain(["frame_000.png".into()]).collect();
    for f in &files {
        assert!(out_dir.join(f).exists(), "{f}");
    }
    assert_eq!(truth["calibration_views"].as_array().unwrap().len(), 18);
    // At t = 0 the demo scenario's objects but the late one, where the scenario puts them.
    let objects = truth["frames"][0]["objects"].as_array().unwrap();
    let want = demo_truth();
    assert_eq!(objects.len(), want.len() - 1);
    for (o, (color, _, p)) in objects.iter().zip(&want) {
        let got = floats(&o["robot_mm"]);
        assert_eq!(o["color"], color.as_str());
        assert!((got[0] - p.x).abs() < 1e-9 && (got[1] - p.y).abs() < 1e-9 && (got[2] - p.z).abs() < 1e-9, "{o}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
