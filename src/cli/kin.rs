//! `sorter kin`: forward and inverse kinematics and the Jacobian, from the config's geometry.

use super::args::{FkArgs, IkArgs, JacobianArgs, Kin};
use super::output::{fmt3, fmt_row, print_json};
use anyhow::Result;
use serde_json::json;
use sorter::config::Config;
use sorter::kinematics::{rows, Joints, Pose};

/// Runs one `kin` subcommand.
pub fn run(config: &Config, command: Kin) -> Result<()> {
    let kin = config.kinematics();
    match command {
        Kin::Fk(FkArgs { joints, json }) => {
            let q = joints.joints();
            let pose = kin.fk(&q);
            let frames = kin.frames(&q);
            let transform = rows(&frames[5]);
            let refused = kin.refusal(&q).map(|r| r.to_string());
            if json {
                return print_json(json!({
                    "joints_deg": q.to_deg(),
                    "position_mm": pose.position_mm.as_slice(),
                    "pitch_deg": pose.pitch_rad.to_degrees(),
                    "transform": transform,
                    "frames_mm": frames.iter().map(|f| [f[(0, 3)], f[(1, 3)], f[(2, 3)]]).collect::<Vec<_>>(),
                    "refused": refused,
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
            if let Some(r) = refused {
                println!("warning: the arm may not be here: {r}");
            }
            Ok(())
        }
        Kin::Ik(IkArgs { x, y, z, pitch, near, json }) => {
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
                        "refused": c.refusal.map(|r| r.to_string()),
                    })).collect::<Vec<_>>(),
                }));
            }
            println!("joints ({}) deg", fmt3(&q.to_deg()));
            println!("solutions:");
            for c in &candidates {
                let mark = if c.joints == q { "*" } else { " " };
                let note = c.refusal.map(|r| format!("  refused: {r}")).unwrap_or_default();
                println!("{mark} {:<32} ({}) deg{note}", c.branch.to_string(), fmt3(&c.joints.to_deg()));
            }
            Ok(())
        }
        Kin::Jacobian(JacobianArgs { joints, json }) => {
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
