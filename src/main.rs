//! The `sorter` command line: argument parsing and output formatting only.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use serde_json::json;
use sorter::config::{Config, ConfigError, DEFAULT_PATH};
use sorter::kinematics::{rows, IkError, Joints, Pose};
use std::path::PathBuf;
use std::process::ExitCode;

/// Vision-guided colour sorting on an OpenManipulator-X.
#[derive(Parser)]
#[command(name = "sorter", version, about)]
struct Cli {
    /// The cell's configuration file.
    #[arg(long, global = true, default_value = DEFAULT_PATH)]
    config: PathBuf,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Kinematics by hand: forward, inverse, Jacobian.
    #[command(subcommand)]
    Kin(Kin),
}

#[derive(Subcommand)]
enum Kin {
    /// Forward kinematics: the grasp point and pitch for joint angles (degrees).
    #[command(allow_negative_numbers = true)]
    Fk {
        #[command(flatten)]
        joints: JointArgs,
        #[arg(long)]
        json: bool,
    },
    /// Inverse kinematics: joint angles (degrees) for a grasp point (mm) and pitch (degrees, 90 = pointing down).
    #[command(allow_negative_numbers = true)]
    Ik {
        x: f64,
        y: f64,
        z: f64,
        pitch: f64,
        /// Choose the solution nearest these joint angles (degrees); default the init pose.
        #[arg(long, num_args = 4, value_names = ["Q1", "Q2", "Q3", "Q4"], allow_negative_numbers = true)]
        near: Option<Vec<f64>>,
        #[arg(long)]
        json: bool,
    },
    /// The geometric Jacobian (6x4) and manipulability at joint angles (degrees).
    #[command(allow_negative_numbers = true)]
    Jacobian {
        #[command(flatten)]
        joints: JointArgs,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
struct JointArgs {
    q1: f64,
    q2: f64,
    q3: f64,
    q4: f64,
}

impl JointArgs {
    fn joints(&self) -> Joints {
        Joints::from_deg([self.q1, self.q2, self.q3, self.q4])
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            // Input that cannot be used exits 2; failures while running exit 1 (design.md).
            let bad_input = e.chain().any(|c| c.is::<ConfigError>() || c.is::<IkError>());
            ExitCode::from(if bad_input { 2 } else { 1 })
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    let config = Config::load(&cli.config)?;
    match cli.command {
        Command::Kin(k) => kin(&config, k),
    }
}

/// A number for people: three decimals, and no "-0.000" for rounding noise.
fn num(x: f64) -> String {
    let s = format!("{x:.3}");
    if s == "-0.000" {
        "0.000".into()
    } else {
        s
    }
}

fn fmt3(v: &[f64]) -> String {
    v.iter().map(|&x| num(x)).collect::<Vec<_>>().join(", ")
}

/// One matrix row, in aligned columns.
fn fmt_row(r: &[f64]) -> String {
    r.iter().map(|&x| format!("{:>9}", num(x))).collect::<Vec<_>>().join(" ")
}

fn print_json(value: serde_json::Value) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(&value).context("writing JSON")?);
    Ok(())
}

fn kin(config: &Config, command: Kin) -> Result<()> {
    let kin = config.kinematics();
    match command {
        Kin::Fk { joints, json } => {
            let q = joints.joints();
            let pose = kin.fk(&q);
            let frames = kin.frames(&q);
            let transform = rows(&frames[5]);
            let limit = kin.limits.violation(&q).map(|v| v.to_string());
            if json {
                return print_json(json!({
                    "joints_deg": q.to_deg(),
                    "position_mm": pose.position_mm.as_slice(),
                    "pitch_deg": pose.pitch_rad.to_degrees(),
                    "transform": transform,
                    "frames_mm": frames.iter().map(|f| [f[(0, 3)], f[(1, 3)], f[(2, 3)]]).collect::<Vec<_>>(),
                    "outside_limits": limit,
                }));
            }
            println!("position  ({}) mm", fmt3(pose.position_mm.as_slice()));
            println!("pitch     {:.3} deg below horizontal", pose.pitch_rad.to_degrees());
            for (name, f) in ["shoulder", "elbow", "wrist"].iter().zip(&frames[2..5]) {
                println!("{name:<9} ({}) mm", fmt3(&[f[(0, 3)], f[(1, 3)], f[(2, 3)]]));
            }
            println!("transform (tool in robot frame, mm):");
            for r in transform {
                println!("  [{}]", fmt_row(&r));
            }
            if let Some(l) = limit {
                println!("warning: outside the joint limits: {l}");
            }
            Ok(())
        }
        Kin::Ik { x, y, z, pitch, near, json } => {
            let target = Pose::new(x, y, z, pitch);
            let current = near.map(|v| Joints::from_deg([v[0], v[1], v[2], v[3]])).unwrap_or_default();
            let candidates = kin.ik_candidates(&target, &current)?;
            let q = kin.ik(&target, &current)?;
            if json {
                return print_json(json!({
                    "joints_deg": q.to_deg(),
                    "solutions": candidates.iter().map(|c| json!({
                        "branch": c.branch.to_string(),
                        "joints_deg": c.joints.to_deg(),
                        "outside_limits": c.violation.map(|v| v.to_string()),
                    })).collect::<Vec<_>>(),
                }));
            }
            println!("joints ({}) deg", fmt3(&q.to_deg()));
            println!("solutions:");
            for c in &candidates {
                let mark = if c.joints == q { "*" } else { " " };
                let note = c.violation.map(|v| format!("  outside limits: {v}")).unwrap_or_default();
                println!("{mark} {:<32} ({}) deg{note}", c.branch.to_string(), fmt3(&c.joints.to_deg()));
            }
            Ok(())
        }
        Kin::Jacobian { joints, json } => {
            let q = joints.joints();
            let j = kin.jacobian(&q);
            let w = kin.manipulability(&q);
            let guard = config.singularity_guard();
            let near = guard.check(&kin, &q).err().map(|e| e.to_string());
            if json {
                return print_json(json!({
                    "jacobian": rows(&j),
                    "manipulability": w,
                    "singularity_threshold": guard.threshold,
                    "near_singularity": near,
                }));
            }
            println!("jacobian (rows vx vy vz in mm/rad, then wx wy wz; columns q1..q4):");
            for r in rows(&j) {
                println!("  [{}]", fmt_row(&r));
            }
            println!("manipulability {w:.4e} mm^4 (threshold {:.4e})", guard.threshold);
            if let Some(n) = near {
                println!("warning: {n}");
            }
            Ok(())
        }
    }
}
