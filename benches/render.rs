//! Frame time of the cell renderer with the static background cached: 8 balls on the board and the arm reaching over
//! it, at 640x480 and 1280x720.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion};
use sorter::kinematics::{Joints, Kinematics, Pose};
use sorter::sim::render::{
    default_cell_camera, ArmState, Bin, Board, CellRenderer, CellScene, NamedColor, Object, Shape,
};

/// The default cell of config/sorter.toml.
fn scene() -> CellScene {
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0));
    let robot_from_board =
        Isometry3::from_parts(Translation3::new(113.0, -83.0, 0.0), UnitQuaternion::from_rotation_matrix(&rotation));
    let bins = [[0.0, 200.0], [0.0, -200.0], [-120.0, 160.0], [-120.0, -160.0]]
        .map(|[x, y]| Bin::under_drop_point(&Point3::new(x, y, 40.0)))
        .to_vec();
    CellScene { robot_from_board, board: Board::DEFAULT_CELL, bins, kinematics: Kinematics::default() }
}

fn frames(c: &mut Criterion) {
    let scene = scene();
    let objects: Vec<Object> = (0..8)
        .map(|i| {
            let board = Point3::new(12.5 + 25.0 * (i % 4) as f64 * 2.5, 12.5 + 25.0 * (i / 4) as f64 * 2.0, 0.0);
            let p = scene.robot_from_board * board;
            let color = NamedColor::ALL[i % NamedColor::ALL.len()].rgb();
            Object::on_table(Shape::Ball { radius_mm: 10.0 }, color, p.x, p.y)
        })
        .collect();
    let over = scene.robot_from_board * Point3::new(112.5, 25.0, 0.0);
    let joints = Kinematics::default().ik(&Pose::new(over.x, over.y, 50.0, 90.0), &Joints::default()).unwrap();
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
criterion_main!(benches);
