//! The cell renderer: building it for the simulated cell's 1280x720 camera (every viewing ray unprojected through the
//! lens and the static scene shaded once), and the frame time with that background cached: 8 balls on the board and
//! the arm reaching over it, at 640x480 and 1280x720.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Point3;
use sorter::config::Config;
use sorter::kinematics::{Joints, Pose};
use sorter::sim::photos;
use sorter::sim::render::{default_cell_camera, ArmState, CellRenderer, NamedColor, Object};
use sorter::solids::Shape;
use std::path::Path;

fn config() -> Config {
    Config::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml"))).unwrap()
}

/// Building the renderer the simulated cell starts with (its camera's lens has distortion to undo per ray).
fn build(c: &mut Criterion) {
    let config = config();
    let (camera, scene) = (photos::cell_camera(&config, photos::Lens::Pinhole), photos::cell_scene(&config));
    c.bench_function("build_renderer_1280x720", |b| b.iter(|| CellRenderer::new(camera, scene.clone())));
}

fn frames(c: &mut Criterion) {
    let config = config();
    let scene = photos::cell_scene(&config);
    let objects: Vec<Object> = (0..8)
        .map(|i| {
            let board = Point3::new(12.5 + 25.0 * (i % 4) as f64 * 2.5, 12.5 + 25.0 * (i / 4) as f64 * 2.0, 0.0);
            let p = scene.robot_from_board * board;
            let color = NamedColor::ALL[i % NamedColor::ALL.len()].rgb();
            Object::on_table(Shape::Ball { radius_mm: 10.0 }, color, p.x, p.y)
        })
        .collect();
    let over = scene.robot_from_board * Point3::new(112.5, 25.0, 0.0);
    let joints = config.kinematics().ik(&Pose::new(over.x, over.y, 50.0, 90.0), &Joints::default()).unwrap();
    let arm = ArmState { joints, gripper_opening_mm: 30.0 };
    for (w, h) in [(640, 480), (1280, 720)] {
        let renderer = CellRenderer::new(default_cell_camera(&scene.robot_from_board, w, h), scene.clone());
        let mut seed = 0;
        c.bench_function(&format!("render_frame_{w}x{h}_8_balls_arm"), |b| {
            b.iter(|| {
                seed += 1;
                renderer.render(&objects, Some(&arm), seed)
            })
        });
    }
}

criterion_group!(benches, frames);
criterion_group! {
    name = building;
    config = Criterion::default().sample_size(10);
    targets = build
}
criterion_main!(benches, building);
