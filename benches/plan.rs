//! Planning speed of the cell: a whole pick planned (IK, the straight descent and lift, the carry, every setpoint
//! checked), a pick no grasp of which fits among its neighbours, the pushes that could separate two touching balls, the pick order over a board of objects, and whether
//! the arm is in the camera's view of the board.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::Point3;
use sorter::cell::order::{least_travel, Stop};
use sorter::cell::plan::Planner;
use sorter::cell::view::ArmView;
use sorter::config::Config;
use sorter::kinematics::Joints;
use sorter::sim::photos::{self, Lens};
use sorter::vision::detect::{Detector, Kind};
use sorter::vision::localize::Localizer;
use std::path::Path;

fn benches(c: &mut Criterion) {
    let config = Config::load(Path::new("config/sorter.toml")).expect("the shipped config");
    let planner = Planner::new(&config);
    let park = Joints::from_deg(config.motion.park_deg);
    let grasp = Point3::new(160.0, 20.0, 10.0);
    assert!(planner.plan_object(park, "red", Kind::Ball, grasp, None, &[]).is_ok());
    c.bench_function("plan_pick", |b| {
        b.iter(|| planner.plan_object(black_box(park), "red", Kind::Ball, black_box(grasp), None, &[]))
    });
    // A ball of a triangle of touching balls with a corner pointing across the reach: every grasp is tried at every
    // pitch and none fits (the cell skips it, too close).
    let triangle = [[170.5, 6.06], [149.5, 6.06], [160.0, -12.12]]
        .map(|[x, y]| planner.obstacle(Kind::Ball, Point3::new(x, y, 10.0)));
    assert!(planner.plan_object(park, "red", Kind::Ball, triangle[0].center_mm, None, &triangle[1..]).is_err());
    c.bench_function("plan_pick_blocked", |b| {
        b.iter(|| planner.plan_object(black_box(park), "red", Kind::Ball, triangle[0].center_mm, None, &triangle[1..]))
    });
    // A pair lying askew to the reach (scenarios/crowd-groups.toml's): the search for a push of each, as the cell
    // makes it when both are blocked (one has none).
    let pair =
        [Point3::new(162.5, 117.0, 10.0), Point3::new(183.5, 117.0, 10.0)].map(|p| planner.obstacle(Kind::Ball, p));
    assert!(pair
        .iter()
        .any(|me| planner.plan_push(park, me, &pair.iter().filter(|o| *o != me).copied().collect::<Vec<_>>()).is_ok()));
    c.bench_function("plan_push_askew_pair", |b| {
        b.iter(|| {
            let [a, z] = black_box(pair);
            (planner.plan_push(park, &a, &[z]).is_ok(), planner.plan_push(park, &z, &[a]).is_ok())
        })
    });
    let bins: Vec<Point3<f64>> = config.bins.values().map(|b| Point3::from(b.position_mm)).collect();
    for n in [8, 12] {
        let stops: Vec<Stop> = (0..n)
            .map(|k| {
                let (x, y) = (90.0 + (k as f64 * 37.0) % 120.0, -100.0 + (k as f64 * 53.0) % 260.0);
                Stop { grasp_mm: Point3::new(x, y, 10.0), drop_mm: bins[k % bins.len()] }
            })
            .collect();
        c.bench_function(&format!("pick_order_{n}_objects"), |b| {
            b.iter(|| least_travel(black_box(&Point3::new(0.0, 200.0, 40.0)), black_box(&stops)))
        });
    }
    let camera = photos::cell_camera(&config, Lens::Pinhole);
    let localizer = Localizer { camera, ball_radius_mm: config.objects.ball_radius_mm };
    let region = Detector::new(&config, Some(localizer), true).search_region_px().expect("a search region");
    let view = ArmView::new(camera, config.kinematics(), region, config.cell.open_width_mm);
    c.bench_function("arm_in_view", |b| b.iter(|| view.covers(black_box(&park))));
}

criterion_group!(plan, benches);
criterion_main!(plan);
