//! Detection and localization per frame (decoding excluded): 8 balls, a cube and a cap on the board and the arm
//! parked in view, at 640x480 and 1280x720, with the camera calibrated and registered (the search is limited to the
//! board) and without (the whole frame). Then what bringing a photo to the registration's light costs at 1280x720:
//! measuring the board's squares and making the per-channel tables, and the tables' look-ups in the classification
//! pass (the whole frame with identity tables against none: the same pixels, so only the look-ups differ); and a
//! whole detection of a photo under a 2700 K lamp, corrected.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Point3;
use opencv::core::Rect;
use opencv::prelude::*;
use sorter::config::Config;
use sorter::kinematics::Joints;
use sorter::sim::photos;
use sorter::sim::render::{default_cell_camera, ArmState, CellRenderer, Illuminant, NamedColor, Object};
use sorter::solids::Shape;
use sorter::vision::color::{self, Classifier};
use sorter::vision::detect::Detector;
use sorter::vision::localize::Localizer;
use sorter::vision::white_balance::ChannelMap;
use std::path::Path;

fn frames(c: &mut Criterion) {
    let mut config = Config::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml"))).unwrap();
    let scene = photos::cell_scene(&config);
    let mut objects: Vec<Object> = (0..8)
        .map(|i| {
            let board = Point3::new(12.5 + 25.0 * (i % 4) as f64 * 2.5, 12.5 + 25.0 * (i / 4) as f64 * 2.0, 0.0);
            let p = scene.robot_from_board * board;
            let color = NamedColor::ALL[i % 4].rgb();
            Object::on_table(Shape::Ball { radius_mm: 10.0 }, color, p.x, p.y)
        })
        .collect();
    for (shape, board, color) in
        [(Shape::cube(0.4), [45.0, 90.0], NamedColor::Green), (Shape::CYLINDER, [165.0, 90.0], NamedColor::Orange)]
    {
        let p = scene.robot_from_board * Point3::new(board[0], board[1], 0.0);
        objects.push(Object::on_table(shape, color.rgb(), p.x, p.y));
    }
    let arm = ArmState { joints: Joints::from_deg(config.motion.park_deg), gripper_opening_mm: 30.0 };
    for (w, h) in [(640, 480), (1280, 720)] {
        (config.camera.width, config.camera.height) = (w, h);
        let camera = default_cell_camera(&scene.robot_from_board, w, h);
        let mut renderer = CellRenderer::new(camera, scene.clone());
        let image = renderer.render(&objects, Some(&arm), 1).to_mat().unwrap();
        let localizer = Localizer { camera, ball_radius_mm: config.objects.ball_radius_mm };
        let on_board = Detector::new(&config, Some(localizer), true);
        let found = on_board.detect(&image).unwrap();
        let summary: Vec<String> = found
            .detections
            .iter()
            .map(|d| format!("{} {:?} ({:.0}, {:.0}) r {:.1}", d.color, d.kind, d.pixel.x, d.pixel.y, d.radius_px))
            .collect();
        assert_eq!(found.detections.len(), 10, "{w}x{h}: {summary:?} {:?}", found.rejected);
        c.bench_function(&format!("detect_localize_{w}x{h}_board"), |b| b.iter(|| on_board.detect(&image).unwrap()));
        let whole = Detector::new(&config, None, false);
        c.bench_function(&format!("detect_{w}x{h}_whole_frame_pixels_only"), |b| {
            b.iter(|| whole.detect(&image).unwrap())
        });
        if w != 1280 {
            continue;
        }
        // Registered in neutral light; the photo under a warm lamp.
        let empty = renderer.render(&[], Some(&arm), 2).to_mat().unwrap();
        let reference = on_board.board_light(&empty).unwrap();
        let balanced = on_board.clone().with_reference(reference);
        renderer.set_illuminant(Illuminant::kelvin(2700.0));
        let warm = renderer.render(&objects, Some(&arm), 1).to_mat().unwrap();
        let corrected = balanced.detect(&warm).unwrap();
        assert!(corrected.white_balance.as_ref().is_some_and(|wb| wb.applied));
        assert_eq!(corrected.detections.len(), 10, "2700 K: {:?}", corrected.rejected);
        c.bench_function("white_balance_1280x720_measure_and_tables", |b| {
            b.iter(|| balanced.white_balance(&warm).unwrap().and_then(|wb| wb.map()))
        });
        let classifier = Classifier::new(&config.colors);
        let frame = Rect::new(0, 0, image.cols(), image.rows());
        let identity = ChannelMap::identity();
        c.bench_function("classify_1280x720_whole_frame", |b| {
            b.iter(|| color::masks(&image, &classifier, frame, None, None).unwrap())
        });
        c.bench_function("classify_1280x720_whole_frame_with_tables", |b| {
            b.iter(|| color::masks(&image, &classifier, frame, None, Some(&identity)).unwrap())
        });
        c.bench_function("detect_localize_1280x720_board_2700K_corrected", |b| {
            b.iter(|| balanced.detect(&warm).unwrap())
        });
    }
}

criterion_group!(benches, frames);
criterion_main!(benches);
