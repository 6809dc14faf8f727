//! Registration from one photo of the empty cell (1280x720, the default camera): the whole of it from found
//! corners (the board's origin from its squares, PnP for each reading left), and the origin's part alone (sampling
//! the four corner squares and choosing the readings), for a symmetric 10x4 and an asymmetric 9x6 board. Finding
//! the corners, which dominates, is timed too.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Point3;
use opencv::core::Mat;
use opencv::imgproc;
use sorter::config::Config;
use sorter::sim::photos::{self, Lens};
use sorter::sim::render::CellRenderer;
use sorter::vision::board;
use sorter::vision::{origin, registration};
use std::path::Path;

fn registration(c: &mut Criterion) {
    let mut config = Config::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml"))).unwrap();
    for corners in [[10, 4], [9, 6]] {
        config.board.inner_corners = corners;
        let camera = photos::cell_camera(&config, Lens::Pinhole);
        let bgr = CellRenderer::new(camera, photos::cell_scene(&config)).render(&[], None, 1).to_mat().unwrap();
        let mut gray = Mat::default();
        imgproc::cvt_color(&bgr, &mut gray, imgproc::COLOR_BGR2GRAY, 0).unwrap();
        let pattern = sorter::sim::board(&config).pattern();
        let found = board::find_corners(&gray, &pattern).unwrap().unwrap();
        let (rb, hint) = (config.robot_from_board(), Point3::from(config.camera.position_hint_mm));
        let intrinsics = camera.intrinsics;
        let name = format!("{pattern}");
        c.bench_function(&format!("register_corners_{name}"), |b| {
            b.iter(|| registration::register_corners(&gray, &found, &intrinsics, &pattern, &rb, &hint).unwrap())
        });
        c.bench_function(&format!("origin_orient_{name}"), |b| {
            b.iter(|| origin::orient(&gray, &pattern, &found).unwrap())
        });
        c.bench_function(&format!("find_corners_{name}"), |b| {
            b.iter(|| board::find_corners(&gray, &pattern).unwrap().unwrap())
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = registration
}
criterion_main!(benches);
