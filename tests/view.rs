//! The controller's model of the arm in the camera's view against the simulator's renderer, which draws the arm with
//! its own solids: wherever the model says the arm is out of the board's region, a frame rendered with the arm
//! there is the same inside the region, pixel for pixel, as one rendered without it; and it does say so for the
//! arm over the bins, where the cell photographs from.

use nalgebra::Point2;
use sorter::cell::view::ArmView;
use sorter::config::Config;
use sorter::kinematics::{Joints, Pose};
use sorter::sim::photos::{self, Lens};
use sorter::sim::render::{ArmState, CellRenderer, Image};
use sorter::vision::detect::Detector;
use sorter::vision::localize::Localizer;
use std::path::PathBuf;

fn config() -> Config {
    Config::load(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/sorter.toml")).unwrap()
}

/// Whether `p` is inside the convex polygon `poly` (either winding).
fn inside(poly: &[Point2<f64>], p: Point2<f64>) -> bool {
    let sides: Vec<f64> =
        (0..poly.len()).map(|i| (poly[(i + 1) % poly.len()] - poly[i]).perp(&(p - poly[i]))).collect();
    sides.iter().all(|&s| s >= 0.0) || sides.iter().all(|&s| s <= 0.0)
}

/// Pixels inside `region` where two frames differ.
fn differing(a: &Image, b: &Image, region: &[Point2<f64>]) -> usize {
    let mut n = 0;
    for y in 0..a.height {
        for x in 0..a.width {
            if a.pixel(x, y) != b.pixel(x, y) && inside(region, Point2::new(f64::from(x) + 0.5, f64::from(y) + 0.5)) {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn the_arm_model_is_out_of_the_board_only_where_the_rendered_arm_is() {
    let config = config();
    let kin = config.kinematics();
    let camera = photos::cell_camera(&config, Lens::Pinhole);
    let localizer = Localizer { camera, ball_radius_mm: config.objects.ball_radius_mm };
    let region = Detector::new(&config, Some(localizer), true).search_region_px().expect("a search region");
    let view = ArmView::new(camera, kin, region.clone(), config.cell.open_width_mm);
    let renderer = CellRenderer::new(camera, photos::cell_scene(&config));
    let empty = renderer.render(&[], None, 1);
    let park = Joints::from_deg(config.motion.park_deg);
    // Over each bin as a drop leaves the arm; above the board's corners and middle; a spread of other poses.
    let mut poses: Vec<(String, Joints)> = vec![("park".into(), park)];
    for (name, bin) in &config.bins {
        let p = bin.position_mm;
        poses.push((format!("over bin {name}"), kin.ik(&Pose::new(p[0], p[1], p[2], 90.0), &park).unwrap()));
    }
    for (x, y) in [(100.0, -100.0), (200.0, -100.0), (150.0, 30.0), (100.0, 160.0), (190.0, 150.0)] {
        let q = kin.ik(&Pose::new(x, y, 60.0, 60.0), &park).unwrap();
        poses.push((format!("above ({x}, {y})"), q));
    }
    for k in 0..12 {
        let q1 = -170.0 + 340.0 * (k as f64 * 0.618_034).fract();
        let q = Joints::from_deg([q1, -40.0 + 7.0 * k as f64 % 60.0, 20.0 + 5.0 * k as f64 % 50.0, 30.0]);
        poses.push((format!("q1 {q1:.0} deg"), q));
    }
    let mut clear = Vec::new();
    for (name, q) in &poses {
        let arm = ArmState { joints: *q, gripper_opening_mm: config.cell.open_width_mm };
        let n = differing(&renderer.render(&[], Some(&arm), 1), &empty, &region);
        let covers = view.covers(q);
        eprintln!("{name}: model {}, rendered arm on {n} px of the region", if covers { "covers" } else { "clear" });
        assert!(covers || n == 0, "{name}: the model says clear, the rendered arm covers {n} px of the board");
        if !covers {
            clear.push(name.clone());
        }
    }
    assert!(poses.iter().filter(|(n, _)| n.starts_with("above")).all(|(_, q)| view.covers(q)));
    assert!(clear.iter().any(|n| n == "park"), "{clear:?}");
    assert!(clear.iter().filter(|n| n.starts_with("over bin")).count() >= 2, "{clear:?}");
}
