//! The simulated world and the running simulated cell. The world's physics (grasping balls, a turned cube and
//! nothing; carrying; dropping into a bin, onto the board and onto the floor; appearances and pushes) driven through
//! the real arm driver on an in-memory line, stepped against the servos on the bus's simulated clock; the running
//! cell (its world stepped on the real clock behind a pseudo-terminal) for its pushes and its photographs.

mod common;

use common::{config, ready, settle, SimWorld};
use nalgebra::{Point2, Point3, Rotation2, Vector2};
use opencv::core::{Vec3b, CV_8UC3};
use opencv::prelude::*;
use sorter::arm::{Arm, ArmState};
use sorter::cell::plan::Planner;
use sorter::kinematics::Pose;
use sorter::sim::live::SimCell;
use sorter::sim::photos::{self, Lens};
use sorter::sim::render::CellRenderer;
use sorter::sim::scenario::{Kind, Scenario, ScenarioObject};
use sorter::sim::servos::memory::{MemoryBus, MemoryLink};
use sorter::sim::servos::Faults;
use sorter::sim::world::{gripper_angle_rad, gripper_opening_mm, width_across_mm, World};
use sorter::sim::SimError;
use sorter::vision::detect::Kind as PlanKind;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

fn ball(color: &str, board_mm: [f64; 2]) -> ScenarioObject {
    ScenarioObject {
        color: color.into(),
        kind: Kind::Ball,
        board_mm,
        appear_after_s: 0.0,
        path_mm: Vec::new(),
        speed_mm_s: 0.0,
        move_after_s: 0.0,
        size_mm: None,
    }
}

/// The world of `objects` on the bus clock and the arm on it, configured, torque on.
fn world_and_arm(objects: Vec<ScenarioObject>) -> (SimWorld, Arm<MemoryLink>) {
    let world = SimWorld::start(&Scenario { objects, ..Scenario::default() });
    let arm = ready(&world.bus);
    (world, arm)
}

/// Moves the grasp point to (x, y, z) with the hand pointing down and waits for the servos to settle.
fn go(arm: &mut Arm<MemoryLink>, x: f64, y: f64, z: f64) {
    let c = config();
    let here = arm.read_state().unwrap().joints;
    let q = c.kinematics().ik(&Pose::new(x, y, z, 90.0), &here).unwrap();
    arm.move_to(q, &c.motion_limits(), 0.0, &AtomicBool::new(false)).unwrap();
    settle(arm.client_mut().transport_mut().bus());
}

/// Opens or closes the gripper and waits until it has stopped (on an object, or at its goal).
fn grip(arm: &mut Arm<MemoryLink>, open: bool) -> ArmState {
    arm.gripper(open).unwrap();
    settle(arm.client_mut().transport_mut().bus());
    arm.read_state().unwrap()
}

/// Where FK puts the grasp point for the arm's present joints.
fn grasp_point(arm: &mut Arm<MemoryLink>) -> Point3<f64> {
    let q = arm.read_state().unwrap().joints;
    Point3::from(config().kinematics().fk(&q).position_mm)
}

/// Picks the object centred at `center` (from 40 mm above) and lifts it 50 mm; the gripper state when closed.
fn pick(arm: &mut Arm<MemoryLink>, center: &Point3<f64>) -> ArmState {
    go(arm, center.x, center.y, center.z + 40.0);
    grip(arm, true);
    go(arm, center.x, center.y, center.z);
    let closed = grip(arm, false);
    go(arm, center.x, center.y, center.z + 50.0);
    closed
}

fn final_place(world: &SimWorld, id: usize) -> String {
    world.world().objects()[id].final_place.clone()
}

fn position_mm(world: &SimWorld, id: usize) -> Option<Point3<f64>> {
    world.world().position_mm(id)
}

fn violations(bus: &MemoryBus) -> Vec<String> {
    bus.lock().violations().iter().map(|v| v.text.clone()).collect()
}

#[test]
fn a_ball_is_grasped_at_its_width_carried_and_dropped_into_its_bin() {
    let c = config();
    let (world, mut arm) = world_and_arm(vec![ball("red", [100.0, 50.0])]);
    let center = position_mm(&world, 0).unwrap();
    // Board (100, 50) is robot (113 + 50, -83 + 100); the ball rests with its centre at its radius.
    assert!((center - Point3::new(163.0, 17.0, 10.0)).norm() < 1e-9, "{center}");
    go(&mut arm, center.x, center.y, center.z + 40.0);
    go(&mut arm, center.x, center.y, center.z);
    let closed = grip(&mut arm, false);
    // A 20 mm ball stops the fingers at opening 20 mm: the simulated gripper's table says +15 deg.
    assert!((gripper_angle_rad(20.0).to_degrees() - 15.0).abs() < 1e-9);
    let deg = closed.gripper_rad.to_degrees();
    assert!((deg - 15.0).abs() < 3.0, "gripper stopped at {deg:.2} deg, not near 15 deg");
    let limit = c.gripper.current_limit_ma;
    assert!((closed.gripper_current_ma - limit).abs() < 0.05 * limit, "{} mA", closed.gripper_current_ma);
    assert_eq!(final_place(&world, 0), "gripper");

    go(&mut arm, center.x, center.y, 60.0);
    let tool = grasp_point(&mut arm);
    let held = position_mm(&world, 0).unwrap();
    assert!((held - tool).norm() < 1.0, "held ball at {held}, grasp point at {tool}");
    assert!((held.z - 60.0).abs() < 1.0, "lifted to {held}");

    let [x, y, z] = c.bins["red"].position_mm;
    go(&mut arm, x, y, z);
    let held = position_mm(&world, 0).unwrap();
    assert!((held.xy() - Point2::new(x, y)).norm() < 1.0, "over the bin at {held}");
    let opened = grip(&mut arm, true);
    assert!(opened.gripper_rad.to_degrees() < -30.0, "{}", opened.gripper_rad.to_degrees());
    let truth = &world.world().objects()[0];
    assert_eq!(truth.final_place, "bin:red");
    assert_eq!((truth.expected_bin.as_str(), truth.was_held, truth.position_mm), ("red", true, None));
    let binned = truth.binned_at_s.unwrap();
    assert!(binned > 0.0 && binned < world.bus.now_s());
    assert_eq!(violations(&world.bus), Vec::<String>::new());
    let json = serde_json::to_value(truth).unwrap();
    assert_eq!((json["final"].as_str(), json["kind"].as_str()), (Some("bin:red"), Some("ball")));
}

#[test]
fn closing_on_nothing_holds_nothing_and_drops_land_on_the_board_or_the_floor() {
    let (world, mut arm) = world_and_arm(vec![ball("orange", [100.0, 50.0])]);
    let closed = grip(&mut arm, false);
    let deg = closed.gripper_rad.to_degrees();
    assert!((deg - 50.0).abs() < 2.0, "closed on nothing at {deg:.2} deg");
    assert!((gripper_opening_mm(closed.gripper_rad) - 6.0).abs() < 1.0);
    let truth = &world.world().objects()[0];
    assert_eq!((truth.final_place.as_str(), truth.was_held), ("board", false));
    grip(&mut arm, true);

    // Onto the board, 40 mm off (robot (180, -40) is board (43, 67)), dropped from 20 mm up.
    pick(&mut arm, &position_mm(&world, 0).unwrap());
    assert_eq!(final_place(&world, 0), "gripper");
    go(&mut arm, 180.0, -40.0, 30.0);
    let release = grasp_point(&mut arm);
    grip(&mut arm, true);
    assert_eq!(final_place(&world, 0), "board");
    let landed = position_mm(&world, 0).unwrap();
    let under = Point3::new(release.x, release.y, 10.0);
    assert!((landed - under).norm() < 1.0, "landed at {landed}, released over {release}");
    assert!((landed.xy() - Point2::new(180.0, -40.0)).norm() < 2.0, "{landed}");
    world.bus.advance(Duration::from_millis(300));
    assert_eq!(position_mm(&world, 0), Some(landed), "a dropped ball stays put");

    // Beside the base: off the board (robot x >= 63 mm) and 107 mm from the nearest bin.
    pick(&mut arm, &landed);
    go(&mut arm, 40.0, -100.0, 40.0);
    grip(&mut arm, true);
    let truth = &world.world().objects()[0];
    assert_eq!((truth.final_place.as_str(), truth.position_mm, truth.binned_at_s), ("floor", None, None));
    assert_eq!(violations(&world.bus), Vec::<String>::new());
}

#[test]
fn a_turned_cube_stops_the_fingers_at_its_width_across_them() {
    // Cubes lie at 0.35 rad per scenario index: the cube is object 1.
    let mut cube = ball("green", [100.0, 50.0]);
    cube.kind = Kind::Cube;
    let (world, mut arm) = world_and_arm(vec![ball("red", [200.0, 100.0]), cube]);
    let center = position_mm(&world, 1).unwrap();
    assert!((center - Point3::new(163.0, 17.0, 10.0)).norm() < 1e-9, "{center}");
    let closed = pick(&mut arm, &center);
    let deg = closed.gripper_rad.to_degrees();
    let q1 = closed.joints.0[0];

    let closing_rad = q1 + std::f64::consts::FRAC_PI_2;
    let width = width_across_mm(&sorter::solids::Shape::cube(0.35), closing_rad);
    // Independently: the span of the cube's four corners along the fingers' closing direction (the pitch axis).
    let across = Vector2::new(-q1.sin(), q1.cos());
    let spans: Vec<f64> = [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)]
        .iter()
        .map(|&(a, b)| (Rotation2::new(0.35) * Vector2::new(10.0 * a, 10.0 * b)).dot(&across))
        .collect();
    let geometric =
        spans.iter().copied().fold(f64::NEG_INFINITY, f64::max) - spans.iter().copied().fold(f64::INFINITY, f64::min);
    assert!((width - geometric).abs() < 1e-9, "formula {width} mm, corners {geometric} mm");
    assert!(width > 24.0, "turned, the cube is wider than its 20 mm side: {width} mm");
    for (what, w) in [("formula", width), ("corners", geometric)] {
        let predicted = gripper_angle_rad(w).to_degrees();
        assert!((deg - predicted).abs() < 2.0, "stopped at {deg:.2} deg, {what} predicts {predicted:.2} deg");
    }
    assert!((deg - 15.0).abs() > 8.0, "not stopped as if the cube were 20 mm across: {deg:.2} deg");
    assert_eq!(final_place(&world, 1), "gripper");
    assert_eq!(final_place(&world, 0), "board");
}

/// A ball pushed along board +y at 35 mm/s from 0.3 s on, from board (150, 25) to (150, 100).
fn pushed_ball() -> ScenarioObject {
    let mut pushed = ball("yellow", [150.0, 25.0]);
    (pushed.path_mm, pushed.speed_mm_s, pushed.move_after_s) = (vec![[150.0, 25.0], [150.0, 100.0]], 35.0, 0.3);
    pushed
}

#[test]
fn objects_appear_on_time_and_are_pushed_at_their_speed() {
    let c = config();
    let mut late = ball("red", [50.0, 25.0]);
    late.appear_after_s = 0.5;
    let scenario = Scenario { objects: vec![late, pushed_ball()], ..Scenario::default() };

    // On a manual clock, exactly.
    let mut bus = sorter::sim::arm_bus(&c).with_manual_clock();
    let mut world = World::new(&c, &scenario).unwrap();
    world.step(0.49, &mut bus);
    assert_eq!(world.visible().len(), 1);
    assert_eq!((world.objects()[0].final_place.as_str(), world.position_mm(0)), ("pending", None));
    world.step(0.5, &mut bus);
    let shown: Vec<Point3<f64>> = world.visible().iter().map(|o| o.center_mm).collect();
    let appeared = Point3::new(113.0 + 25.0, -83.0 + 50.0, 10.0);
    assert_eq!(shown.len(), 2);
    assert!(shown.iter().any(|p| (p - appeared).norm() < 1e-9), "{shown:?}");
    assert_eq!(world.objects()[0].final_place, "board");
    world.step(1.3, &mut bus);
    // 1 s of pushing at 35 mm/s along board +y: board (150, 60), robot (173, 67).
    let p = world.position_mm(1).unwrap();
    assert!((p - Point3::new(173.0, 67.0, 10.0)).norm() < 1.0, "{p}");
    world.step(10.0, &mut bus);
    let end = world.position_mm(1).unwrap();
    assert!((end - Point3::new(213.0, 67.0, 10.0)).norm() < 1e-9, "stops at the end of its path: {end}");
}

/// The running cell steps its world on the bus's real clock: a pushed ball is where its speed puts it at the bus
/// time it is looked at.
#[test]
fn realtime_the_running_cell_pushes_objects_on_the_bus_clock() {
    let c = config();
    let cell = SimCell::start(&c, &Scenario { objects: vec![pushed_ball()], ..Scenario::default() }, Faults::default())
        .unwrap();
    let before = cell.position_mm(0).unwrap();
    assert!((before - Point3::new(138.0, 67.0, 10.0)).norm() < 1e-9, "{before}");
    common::wait_for("1.3 s of bus time", Duration::from_secs(30), || cell.now_s() >= 1.3);
    // Looked at between two readings of the bus clock: where the push puts it within that time.
    let t0 = cell.now_s();
    let p = cell.position_mm(0).unwrap();
    let t1 = cell.now_s();
    let x = |t: f64| 138.0 + 35.0 * (t - 0.3);
    assert!((p.y - 67.0).abs() < 1e-6 && (p.z - 10.0).abs() < 1e-6, "{p}");
    assert!(
        p.x > x(t0) - 1.0 && p.x < x(t1) + 1.0,
        "between {t0:.3} and {t1:.3} s: {p}, expected x in [{}, {}]",
        x(t0),
        x(t1)
    );
}

#[test]
fn a_photograph_shows_the_ball_in_its_colour() {
    let c = config();
    let cell = SimCell::start(
        &c,
        &Scenario { objects: vec![ball("red", [100.0, 50.0])], ..Scenario::default() },
        Faults::default(),
    )
    .unwrap();
    let photo = cell.photograph().unwrap();
    assert_eq!((photo.cols(), photo.rows(), photo.channels(), photo.typ()), (1280, 720, 3, CV_8UC3));
    let renderer = CellRenderer::new(photos::cell_camera(&c, Lens::Pinhole), photos::cell_scene(&c));
    let px = renderer.pixel_of(&cell.position_mm(0).unwrap()).unwrap();
    let [b, g, r] = photo.at_2d::<Vec3b>(px.y.round() as i32, px.x.round() as i32).unwrap().0.map(i32::from);
    assert!(r > 100 && r > 3 * g && r > 3 * b, "ball pixel {px} is BGR ({b}, {g}, {r})");
    let again = cell.photograph().unwrap();
    assert_ne!(photo.data_bytes().unwrap(), again.data_bytes().unwrap(), "each photo has its own noise");
}

#[test]
fn unknown_colours_are_refused() {
    let c = config();
    let purple = Scenario { objects: vec![ball("purple", [0.0, 0.0])], ..Scenario::default() };
    let err = World::new(&c, &purple).unwrap_err();
    assert!(matches!(&err, SimError::CannotDraw { color, .. } if color == "purple"), "{err}");
    // Blue can be drawn but has no bin in the default config.
    let blue = Scenario { objects: vec![ball("blue", [0.0, 0.0])], ..Scenario::default() };
    let err = World::new(&c, &blue).unwrap_err();
    assert_eq!(err, SimError::NoBin { object: 0, color: "blue".into() }, "{err}");
}

#[test]
fn the_gripper_model_is_its_table_interpolated() {
    // The rows, and 0 deg two fifths of the way from -10 deg (31 mm) to 15 deg (20 mm).
    for (deg, mm) in [(-35.0, 40.0), (-10.0, 31.0), (15.0, 20.0), (50.0, 6.0), (0.0, 26.6)] {
        let rad = f64::to_radians(deg);
        assert!((gripper_opening_mm(rad) - mm).abs() < 1e-9, "{deg} deg");
        assert!((gripper_angle_rad(mm) - rad).abs() < 1e-12, "{mm} mm");
    }
    assert_eq!(gripper_opening_mm(80f64.to_radians()), 6.0, "held at the table's end");
}

#[test]
fn a_finger_landing_on_a_neighbour_pushes_it_away_and_is_counted() {
    // Red and green touching across the fingers' closing direction (board x is nearly robot y here).
    let (world, mut arm) = world_and_arm(vec![ball("red", [100.0, 50.0]), ball("green", [121.0, 50.0])]);
    let (red, green) = (position_mm(&world, 0).unwrap(), position_mm(&world, 1).unwrap());
    go(&mut arm, red.x, red.y, red.z + 40.0);
    grip(&mut arm, true);
    assert!(world.world().finger_collisions().is_empty(), "nothing met 40 mm up");
    // Down onto the red with the fingers open 40 mm: the right finger (20..26 mm out) lands in the green (11..31).
    go(&mut arm, red.x, red.y, red.z);
    let hits = world.world().finger_collisions().to_vec();
    assert_eq!(hits.len(), 1, "{hits:?}");
    let hit = &hits[0];
    assert_eq!((hit.object, hit.grasping, hit.stopped), (1, Some(0), false), "{hit:?}");
    let moved = position_mm(&world, 1).unwrap();
    // Pushed out of the finger's way along the closing direction: its near side now at the finger's outer face.
    let across = (green - red).xy().normalize();
    let out = (moved - red).xy().dot(&across);
    assert!((out - 36.0).abs() < 1.5, "the green's centre {out:.1} mm out, not 26 + 10");
    // Where the finger left it (it may roll on a hair: the finger went down, hardly sideways).
    assert!((Point3::from(hit.to_mm) - moved).norm() < 0.01 && (Point3::from(hit.from_mm) - green).norm() < 0.5);
    // The red was between the fingers: untouched, and still grasped.
    assert_eq!(position_mm(&world, 0), Some(red));
    grip(&mut arm, false);
    assert_eq!(final_place(&world, 0), "gripper");
    // The green no longer moves, and lifting the hand out touches nothing more.
    go(&mut arm, red.x, red.y, red.z + 50.0);
    assert_eq!(world.world().finger_collisions().len(), 1);
    assert!((position_mm(&world, 1).unwrap() - moved).norm() < 0.01);
}

#[test]
fn a_ball_pushed_by_a_finger_escapes_where_there_is_room() {
    // Three in a row across the closing direction: the finger lands in the middle one, which cannot go towards
    // either neighbour and escapes sideways into free space.
    let (world, mut arm) =
        world_and_arm(vec![ball("red", [100.0, 50.0]), ball("green", [121.0, 50.0]), ball("yellow", [141.0, 50.0])]);
    let (red, yellow) = (position_mm(&world, 0).unwrap(), position_mm(&world, 2).unwrap());
    go(&mut arm, red.x, red.y, red.z + 40.0);
    grip(&mut arm, true);
    go(&mut arm, red.x, red.y, red.z);
    let hits = world.world().finger_collisions().to_vec();
    assert_eq!(hits.len(), 1, "{hits:?}");
    assert_eq!((hits[0].object, hits[0].shoved.len()), (1, 0), "{hits:?}");
    let green = position_mm(&world, 1).unwrap();
    for other in [red, yellow] {
        assert!((green - other).xy().norm() >= 20.0 - 1e-6, "{green} overlaps {other}");
    }
    assert_eq!((position_mm(&world, 0), position_mm(&world, 2)), (Some(red), Some(yellow)));
}

/// The planned push of the ball at board (150, 50) away from one touching it across the fingers, streamed through
/// the arm driver on a world whose balls slow by `roll_decel_mm_s2` when rolling, by a planner whose strokes brake
/// no harder than `push_brake_mm_s2`: where the push was planned to leave the ball, and where it came to rest.
fn pushed_to(roll_decel_mm_s2: f64, push_brake_mm_s2: f64) -> (Point3<f64>, Point3<f64>) {
    let objects = vec![ball("red", [150.0, 50.0]), ball("green", [171.0, 50.0])];
    let world = SimWorld::start(&Scenario { objects, roll_decel_mm_s2: Some(roll_decel_mm_s2), ..Scenario::default() });
    let mut arm = ready(&world.bus);
    grip(&mut arm, false);
    let mut c = config();
    c.cell.push_brake_mm_s2 = push_brake_mm_s2;
    let planner = Planner::new(&c);
    let [red, green] = [0, 1].map(|id| planner.obstacle(PlanKind::Ball, position_mm(&world, id).unwrap()));
    let here = arm.read_state().unwrap().joints;
    let plan = planner.plan_push(here, &red, &[green]).expect("a push");
    let stop = AtomicBool::new(false);
    for part in [&plan.to_push, &plan.push] {
        arm.stream(part, &stop).unwrap();
    }
    settle(&world.bus);
    // Long enough for a ball left rolling at the stroke's top speed to come to rest.
    world.bus.run_until(Duration::from_secs(2), |_| false);
    let touched = world.world().finger_collisions().to_vec();
    assert!(touched.iter().all(|c| c.object == 0 && c.closed && c.shoved.is_empty()), "{touched:?}");
    (plan.to_mm, position_mm(&world, 0).unwrap())
}

#[test]
fn a_pushed_ball_stops_with_the_fingers_when_they_brake_gently_and_rolls_on_when_they_brake_harder() {
    // The shipped settings on the simulated board: the ball ends where the push was planned to leave it.
    let (planned, rest) = pushed_to(300.0, 185.0);
    assert!((rest - planned).norm() < 1.5, "planned {planned}, came to rest at {rest}");
    // A slicker board (the ball slows at 60 mm/s^2): braking at 185 leaves it rolling on past the fingers...
    let (planned, rest) = pushed_to(60.0, 185.0);
    assert!((rest - planned).norm() > 10.0, "planned {planned}, came to rest at {rest}");
    // ...and braking well under how hard it slows keeps it against them (measured: 0.5, 27.4 and 0.6 mm off).
    let (planned, rest) = pushed_to(60.0, 36.0);
    assert!((rest - planned).norm() < 1.5, "planned {planned}, came to rest at {rest}");
}
