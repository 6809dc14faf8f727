//! `sorter doctor`: runs the checks in order and prints each, or all as JSON; exit status 1 if any is a problem.

use super::args::DoctorArgs;
use super::output::print_json;
use anyhow::{bail, Result};
use indicatif::ProgressBar;
use serde_json::json;
use sorter::config::Config;
use sorter::doctor::{self, Check, Status};
use std::time::Duration;

/// Runs the checks the flags ask for, prints them, and fails if any found a problem.
pub fn run(config: &Config, a: DoctorArgs) -> Result<()> {
    let mut sections: Vec<(&str, Vec<Check>)> = Vec::new();
    if let Some(port) = &a.port {
        let port_checks = doctor::port(port);
        let usable = port_checks.iter().all(|c| c.status != Status::Problem);
        sections.push(("port", port_checks));
        if usable {
            sections.push(("latency", doctor::latency(port).into_iter().collect()));
            let spinner = ProgressBar::new_spinner();
            spinner.enable_steady_tick(Duration::from_millis(100));
            sections
                .push(("servos", doctor::servos(port, &config.servos, &|step| spinner.set_message(step.to_owned()))));
            spinner.finish_and_clear();
        }
    }
    sections.push(("priority", doctor::scheduling()));
    sections.push(("calibration", doctor::calibration(&config.camera)));
    if !a.no_camera {
        let source = a.camera.clone().unwrap_or_else(|| config.camera.source.clone());
        sections.push(("camera", doctor::camera(&source, config)));
    }
    let all = || sections.iter().flat_map(|(s, checks)| checks.iter().map(move |c| (*s, c)));
    let count = |status| all().filter(|(_, c)| c.status == status).count();
    let (problems, warnings) = (count(Status::Problem), count(Status::Warning));
    if a.json {
        let checks: Vec<_> =
            all().map(|(s, c)| json!({"section": s, "status": c.status, "what": c.what, "fix": c.fix})).collect();
        print_json(json!({"checks": checks, "problems": problems, "warnings": warnings}))?;
    } else {
        for (section, c) in all() {
            let mark = match c.status {
                Status::Ok => "ok     ",
                Status::Warning => "warning",
                Status::Problem => "problem",
            };
            println!("{mark}  {section}: {}", c.what);
            if let Some(fix) = &c.fix {
                println!("         fix: {fix}");
            }
        }
        if a.port.is_none() {
            println!("(no --port: the serial port and the servos were not checked)");
        }
    }
    if problems > 0 {
        bail!("{problems} problem(s), {warnings} warning(s): fix the first one first, then `sorter doctor` again");
    }
    eprintln!("{warnings} warning(s), no problem");
    Ok(())
}
