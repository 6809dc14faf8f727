//! Detection and localization on rendered cells (known truth) and on a real photo: every ball found with its colour,
//! nothing else found, robot-frame positions within 1 mm.

use nalgebra::{Point2, Point3, Vector3};
use rand::{Rng, SeedableRng};
use sorter::config::Config;
use sorter::kinematics::Joints;
use sorter::projection::Camera;
use sorter::sim::photos::{self, Lens};
use sorter::sim::render::{ArmState, CellRenderer, Light, Object};
use sorter::solids::Shape;
use sorter::vision::detect::{Detection, Detector, Frame, Kind};
use sorter::vision::localize::Localizer;
use std::path::Path;

mod common;

use common::{config, sorter};

/// A ball (or other shape) of a colour at a board-frame position.
struct Placed {
    color: &'static str,
    shape: Shape,
    board_mm: [f64; 2],
}

fn ball(color: &'static str, x: f64, y: f64) -> Placed {
    Placed { color, shape: Shape::Ball { radius_mm: 10.0 }, board_mm: [x, y] }
}

/// The cell camera moved by `offset_board_mm` (board frame) and still looking at the board's centre.
fn camera(config: &Config, lens: Lens, offset_board_mm: [f64; 3]) -> Camera {
    let base = photos::cell_camera(config, lens);
    let rb = config.robot_from_board();
    let eye_board = Vector3::from(sorter::sim::render::DEFAULT_CAMERA_EYE_BOARD_MM) + Vector3::from(offset_board_mm);
    let eye = rb * Point3::from(eye_board);
    let target = rb * sorter::sim::board(config).center();
    Camera::look_at(base.intrinsics, &eye, &target, &Vector3::z())
}

struct Shot {
    frame: Frame,
    truth: Vec<(String, Kind, Point3<f64>)>,
}

fn shoot(config: &Config, camera: Camera, light: Light, placed: &[Placed], seed: u64) -> Shot {
    let renderer = common::cell_renderer(camera, photos::cell_scene(config), light);
    let rb = config.robot_from_board();
    let mut objects = Vec::new();
    let mut truth = Vec::new();
    for p in placed {
        let at = rb * Point3::new(p.board_mm[0], p.board_mm[1], 0.0);
        let o = Object::on_table(p.shape, photos::render_color(p.color).unwrap().rgb(), at.x, at.y);
        let kind = if matches!(p.shape, Shape::Ball { .. }) { Kind::Ball } else { Kind::Object };
        // Objects are grasped at half the configured object height.
        let grasp = if kind == Kind::Ball { o.center_mm } else { Point3::new(at.x, at.y, 10.0) };
        truth.push((p.color.to_string(), kind, grasp));
        objects.push(o);
    }
    let park = ArmState { joints: Joints::from_deg(config.motion.park_deg), gripper_opening_mm: 30.0 };
    let image = renderer.render(&objects, Some(&park), seed).to_mat().unwrap();
    let localizer = Localizer { camera, ball_radius_mm: config.objects.ball_radius_mm };
    let frame = Detector::new(config, Some(localizer), true).detect(&image).unwrap();
    Shot { frame, truth }
}

/// Every truth object matched by one detection of its colour and kind within `tol_mm` (horizontally; z exactly
/// the ball's radius or the grasp height), and no other detection. Returns the largest error.
fn check(shot: &Shot, tol_mm: f64, what: &str) -> f64 {
    let found: Vec<&Detection> = shot.frame.detections.iter().collect();
    let summary = || {
        let f: Vec<String> = found
            .iter()
            .map(|d| format!("{} {:?} {:?}", d.color, d.kind, d.robot_mm.map(|p| (p.x.round(), p.y.round()))))
            .collect();
        let t: Vec<String> = shot.truth.iter().map(|(c, k, p)| format!("{c} {k:?} ({:.0}, {:.0})", p.x, p.y)).collect();
        format!("{what}: found [{}], truth [{}], rejected {:?}", f.join("; "), t.join("; "), shot.frame.rejected)
    };
    assert_eq!(found.len(), shot.truth.len(), "{}", summary());
    let mut worst: f64 = 0.0;
    for (color, kind, p) in &shot.truth {
        let best = found
            .iter()
            .filter(|d| &d.color == color && d.kind == *kind)
            .filter_map(|d| d.robot_mm.map(|q| ((q.xy() - p.xy()).norm(), (q.z - p.z).abs())))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let Some((err, dz)) = best else {
            panic!("{color} {kind:?} at ({:.1}, {:.1}) not found; {}", p.x, p.y, summary())
        };
        assert!(err <= tol_mm, "{color} at ({:.1}, {:.1}) off by {err:.3} mm; {}", p.x, p.y, summary());
        assert!(dz < 1e-6, "{color}: z off by {dz}");
        worst = worst.max(err);
    }
    worst
}

/// `n` balls of assorted colours at random board positions, apart, some at the board's edges (the squares reach
/// from -25 to 250 mm along x and from -25 to 100 mm along y), all wholly in the camera's view.
fn layout(config: &Config, camera: &Camera, n: usize, seed: u64) -> Vec<Placed> {
    let colors = ["red", "orange", "yellow", "green"];
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    let mut placed: Vec<Placed> = Vec::new();
    let rb = config.robot_from_board();
    let localizer = Localizer { camera: *camera, ball_radius_mm: 10.0 };
    let in_view = |x: f64, y: f64| {
        let px = camera.project_world(&(rb * Point3::new(x, y, 0.0) + Vector3::z() * 10.0)).unwrap();
        let r = localizer.expected_radius_px(px).unwrap() + 3.0;
        let i = &camera.intrinsics;
        px.x > r && px.y > r && px.x < f64::from(i.width) - r && px.y < f64::from(i.height) - r
    };
    while placed.len() < n {
        let (x, y) = (rng.gen_range(-22.0..247.0), rng.gen_range(-22.0..97.0));
        if in_view(x, y) && placed.iter().all(|p| (p.board_mm[0] - x).hypot(p.board_mm[1] - y) > 24.0) {
            placed.push(ball(colors[placed.len() % 4], x, y));
        }
    }
    placed
}

#[test]
fn every_ball_is_found_within_a_millimetre_across_cameras_and_lights() {
    let c = config();
    let lights = [
        CellRenderer::DEFAULT_LIGHT,
        Light { toward: Vector3::new(-0.6, 0.4, 1.0), brightness: 0.75 },
        Light { toward: Vector3::new(0.1, 0.8, 0.6), brightness: 1.2 },
    ];
    let cameras = [
        (Lens::Pinhole, [0.0, 0.0, 0.0]),
        (Lens::Pinhole, [-40.0, 60.0, -40.0]),
        (Lens::Pinhole, [30.0, -50.0, 30.0]),
        (Lens::Fisheye, [0.0, 0.0, 0.0]),
    ];
    let (mut worst, mut worst_naive): (f64, f64) = (0.0, 0.0);
    let mut balls = 0;
    for (k, (lens, offset)) in cameras.iter().enumerate() {
        for (j, light) in lights.iter().enumerate() {
            let seed = (10 * k + j) as u64;
            let cam = camera(&c, *lens, *offset);
            let placed = layout(&c, &cam, 8, seed);
            let shot = shoot(&c, cam, *light, &placed, seed);
            worst = worst.max(check(&shot, 1.0, &format!("camera {k}, light {j}")));
            balls += placed.len();
            // The silhouette's centre taken for the image of the ball's centre, as usual elsewhere.
            let localizer = Localizer { camera: cam, ball_radius_mm: 10.0 };
            for (_, _, p) in &shot.truth {
                let d = shot.frame.detections.iter().min_by(|a, b| {
                    let e = |d: &&Detection| (d.robot_mm.unwrap().xy() - p.xy()).norm();
                    e(a).total_cmp(&e(b))
                });
                let naive = localizer.on_plane(d.unwrap().pixel, 10.0).unwrap();
                worst_naive = worst_naive.max((naive.xy() - p.xy()).norm());
            }
        }
    }
    assert_eq!(balls, 96);
    eprintln!(
        "{balls} balls, worst robot-frame error {worst:.3} mm; from the silhouette's centre: {worst_naive:.2} mm"
    );
    assert!(worst_naive > 1.5 * worst, "the silhouette fit should pay: {worst_naive} vs {worst}");
}

#[test]
fn touching_balls_are_separated() {
    let c = config();
    let placed = [
        // Same colour, touching.
        ball("red", 40.0, 20.0),
        ball("red", 60.0, 20.0),
        // Different colours, touching.
        ball("yellow", 120.0, 60.0),
        ball("green", 120.0, 80.0),
        // A cluster of three.
        ball("orange", 190.0, 10.0),
        ball("orange", 210.0, 10.0),
        ball("orange", 200.0, 27.3),
    ];
    for seed in 0..6 {
        let shot = shoot(&c, photos::cell_camera(&c, Lens::Pinhole), CellRenderer::DEFAULT_LIGHT, &placed, seed);
        check(&shot, 1.0, &format!("touching, seed {seed}"));
    }
    // Three colours in a triangle, each touching the other two.
    let triangle = [ball("red", 150.0, 40.0), ball("green", 170.0, 40.0), ball("yellow", 160.0, 57.3)];
    for seed in 0..6 {
        let shot = shoot(&c, photos::cell_camera(&c, Lens::Pinhole), CellRenderer::DEFAULT_LIGHT, &triangle, seed);
        check(&shot, 1.0, &format!("triangle, seed {seed}"));
    }
}

#[test]
fn every_ball_of_a_long_touching_cluster_is_found_or_in_a_rejected_region() {
    // A board of touching balls (22 mm apart) of mixed colours, half sorted: the row of ten nearest the camera,
    // a yellow and a green ball at its near end, was left out whole (neither found nor reported) when the rest of
    // its region held more than one more ball. (Balls of the farther rows that nearer ones hide all but a sliver of
    // cannot be seen in this photo at all.)
    let c = config();
    let placed = [
        ball("green", 22.0, 0.0),
        ball("yellow", 44.0, 0.0),
        ball("orange", 66.0, 0.0),
        ball("red", 88.0, 0.0),
        ball("red", 110.0, 0.0),
        ball("yellow", 22.0, 22.0),
        ball("orange", 44.0, 22.0),
        ball("red", 66.0, 22.0),
        ball("red", 88.0, 22.0),
        ball("green", 110.0, 22.0),
        ball("yellow", 132.0, 22.0),
        ball("orange", 22.0, 44.0),
        ball("red", 66.0, 44.0),
        ball("green", 88.0, 44.0),
        ball("yellow", 110.0, 44.0),
        ball("orange", 132.0, 44.0),
        ball("orange", 0.0, 66.0),
        ball("red", 22.0, 66.0),
        ball("red", 44.0, 66.0),
        ball("green", 66.0, 66.0),
        ball("yellow", 88.0, 66.0),
        ball("orange", 110.0, 66.0),
        ball("red", 132.0, 66.0),
        ball("red", 154.0, 66.0),
        ball("green", 176.0, 66.0),
        ball("yellow", 198.0, 66.0),
    ];
    let camera = photos::cell_camera(&c, Lens::Pinhole);
    let shot = shoot(&c, camera, CellRenderer::DEFAULT_LIGHT, &placed, 0);
    let inside = |poly: &[Point2<f64>], p: Point2<f64>| {
        let mut odd = false;
        for (a, b) in poly.iter().zip(poly.iter().cycle().skip(1)) {
            if (a.y > p.y) != (b.y > p.y) && p.x < a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y) {
                odd = !odd;
            }
        }
        odd
    };
    let near_row = shot.truth.iter().zip(&placed).filter(|(_, b)| b.board_mm[1] == 66.0);
    for ((color, _, p), _) in near_row {
        let found = shot
            .frame
            .detections
            .iter()
            .any(|d| &d.color == color && d.robot_mm.is_some_and(|q| (q.xy() - p.xy()).norm() < 15.0));
        let px = camera.project_world(p).unwrap();
        let rejected = shot.frame.rejected.iter().any(|r| !r.speck && inside(&r.outline_px, px));
        assert!(
            found || rejected,
            "the {color} ball at ({:.0}, {:.0}) is neither found nor in a rejected region: \
             {:?}",
            p.x,
            p.y,
            shot.frame.rejected.iter().map(|r| (&r.reason, r.pixel)).collect::<Vec<_>>()
        );
    }
}

#[test]
fn an_empty_board_shows_nothing() {
    let c = config();
    for (k, light) in [CellRenderer::DEFAULT_LIGHT, Light { toward: Vector3::new(-1.0, 1.0, 0.4), brightness: 1.3 }]
        .into_iter()
        .enumerate()
    {
        let shot = shoot(&c, photos::cell_camera(&c, Lens::Pinhole), light, &[], k as u64);
        assert!(shot.frame.detections.is_empty(), "{:?}", shot.frame.detections);
    }
}

#[test]
fn cubes_and_caps_are_objects_grasped_at_their_footprint() {
    let c = config();
    let placed = [
        Placed { color: "green", shape: Shape::cube(0.35), board_mm: [40.0, 65.0] },
        Placed { color: "yellow", shape: Shape::cube(1.1), board_mm: [200.0, 20.0] },
        Placed { color: "orange", shape: Shape::CYLINDER, board_mm: [100.0, 70.0] },
        Placed { color: "red", shape: Shape::CYLINDER, board_mm: [150.0, 10.0] },
        ball("red", 70.0, 20.0),
        // A ball touching a cube: both found.
        ball("orange", 40.0, 40.0),
    ];
    let shot = shoot(&c, photos::cell_camera(&c, Lens::Pinhole), CellRenderer::DEFAULT_LIGHT, &placed, 5);
    // Measured: 0.31..0.33 mm over noise seeds 0..11 (0.33 with this one); checked at 2.4 times that.
    let worst = check(&shot, 0.8, "objects");
    eprintln!("objects: worst footprint error {worst:.2} mm");
}

#[test]
fn specks_and_wrong_sized_balls_are_rejected() {
    let c = config();
    let placed = [
        ball("red", 60.0, 30.0),
        // A big ball (16 mm radius) and a marble (4 mm) of configured colours are not the cell's balls.
        Placed { color: "green", shape: Shape::Ball { radius_mm: 16.0 }, board_mm: [150.0, 40.0] },
        Placed { color: "yellow", shape: Shape::Ball { radius_mm: 4.0 }, board_mm: [210.0, 60.0] },
    ];
    let shot = shoot(&c, photos::cell_camera(&c, Lens::Pinhole), CellRenderer::DEFAULT_LIGHT, &placed, 6);
    let found: Vec<&str> = shot.frame.detections.iter().map(|d| d.color.as_str()).collect();
    assert_eq!(found, ["red"], "{:?}", shot.frame.rejected);
    assert_eq!(shot.frame.rejected.len(), 2, "{:?}", shot.frame.rejected);
}

#[test]
fn without_calibration_balls_are_found_in_pixels() {
    let c = config();
    let cam = photos::cell_camera(&c, Lens::Pinhole);
    let placed = layout(&c, &cam, 6, 42);
    let renderer = common::cell_renderer(cam, photos::cell_scene(&c), CellRenderer::DEFAULT_LIGHT);
    let rb = c.robot_from_board();
    let objects: Vec<Object> = placed
        .iter()
        .map(|p| {
            let at = rb * Point3::new(p.board_mm[0], p.board_mm[1], 0.0);
            Object::on_table(p.shape, photos::render_color(p.color).unwrap().rgb(), at.x, at.y)
        })
        .collect();
    let image = renderer.render(&objects, None, 1).to_mat().unwrap();
    let frame = Detector::new(&c, None, true).detect(&image).unwrap();
    assert_eq!(frame.detections.len(), placed.len(), "{:?}", frame.detections);
    for (p, o) in placed.iter().zip(&objects) {
        let px = cam.project_world(&o.center_mm).unwrap();
        let d = frame
            .detections
            .iter()
            .find(|d| d.color == p.color && (d.pixel - px).norm() < 3.0)
            .unwrap_or_else(|| panic!("{} at pixel {px:?} not found", p.color));
        assert!(d.robot_mm.is_none());
    }
}

/// OpenCV's sample photo of sweets (smarties.png, 413x356): a real photo under real light, with a colour table
/// tuned on it with `sorter detect --hsv` the way a user would (its orange sweets are redder than the cell's balls).
#[test]
fn real_photo_of_sweets() {
    let photo = Path::new("/usr/share/doc/opencv-doc/examples/data/smarties.png");
    assert!(photo.exists(), "{} is missing: run scripts/setup --test (package opencv-doc)", photo.display());
    let text = std::fs::read_to_string("config/sorter.toml").unwrap();
    let start = text.find("[[colors]]").unwrap();
    let end = text.find("# Drop points").unwrap();
    let colors = r#"
[[colors]]
name = "red"
hsv = [[0, 120, 70, 3, 255, 255], [165, 120, 70, 179, 255, 255]]
bin = "red"
[[colors]]
name = "orange"
hsv = [[4, 120, 70, 20, 255, 255]]
bin = "orange"
[[colors]]
name = "green"
hsv = [[40, 70, 50, 85, 255, 255]]
bin = "green"
[[colors]]
name = "blue"
hsv = [[95, 120, 70, 130, 255, 255]]
bin = "yellow"
"#;
    let tuned = format!("{}{colors}\n{}", &text[..start], &text[end..]);
    let dir = common::temp_dir("detect-smarties");
    let path = dir.join("sorter.toml");
    std::fs::write(&path, tuned).unwrap();
    let c = Config::load(&path).unwrap();
    let image = sorter::vision::photo::load_color(photo).unwrap();
    let frame = Detector::new(&c, None, false).detect(&image).unwrap();
    // Centres read off the photo by eye (px); the brown sweets are no configured colour.
    let truth = [
        ("red", 33.0, 228.0),
        ("red", 99.0, 259.0),
        ("red", 219.0, 306.0),
        ("red", 287.0, 213.0),
        ("orange", 205.0, 211.0),
        ("orange", 135.0, 328.0),
        ("green", 269.0, 117.0),
        ("green", 387.0, 170.0),
        ("blue", 378.0, 81.0),
        ("blue", 348.0, 237.0),
        ("blue", 295.0, 321.0),
    ];
    for (color, x, y) in truth {
        let d = frame
            .detections
            .iter()
            .find(|d| (d.pixel - Point2::new(x, y)).norm() < 4.0)
            .unwrap_or_else(|| panic!("nothing at ({x}, {y}): {:?}", frame.detections));
        assert_eq!((d.color.as_str(), d.kind), (color, Kind::Ball), "at ({x}, {y})");
        assert!((24.0..31.0).contains(&d.radius_px), "radius {} at ({x}, {y})", d.radius_px);
    }
    // The only other find is the green sweet cut by the photo's edge (bottom left), which is not round there.
    let others: Vec<&Detection> = frame
        .detections
        .iter()
        .filter(|d| truth.iter().all(|(_, x, y)| (d.pixel - Point2::new(*x, *y)).norm() >= 4.0))
        .collect();
    assert!(others.len() <= 1 && others.iter().all(|d| d.color == "green" && d.pixel.x < 40.0), "{others:?}");
}

/// The detector's own HSV conversion is OpenCV's, bit for bit, for every one of the 2^24 colours (so ranges measured
/// with OpenCV tools mean the same).
#[test]
fn hsv_matches_opencv_for_every_colour() {
    use opencv::core::{Mat, Scalar, CV_8UC3};
    use opencv::prelude::*;
    use sorter::vision::color::HsvTable;
    let mut bgr = Mat::new_rows_cols_with_default(4096, 4096, CV_8UC3, Scalar::all(0.0)).unwrap();
    for (i, px) in bgr.data_bytes_mut().unwrap().chunks_exact_mut(3).enumerate() {
        px.copy_from_slice(&[(i >> 16) as u8, (i >> 8) as u8, i as u8]);
    }
    let mut hsv = Mat::default();
    opencv::imgproc::cvt_color(&bgr, &mut hsv, opencv::imgproc::COLOR_BGR2HSV, 0).unwrap();
    let table = HsvTable::default();
    let mut wrong = 0;
    for (src, want) in bgr.data_bytes().unwrap().chunks_exact(3).zip(hsv.data_bytes().unwrap().chunks_exact(3)) {
        let px = [src[0], src[1], src[2]];
        let (s, v) = table.sv(px);
        if [table.h(px), s, v] != [want[0], want[1], want[2]] {
            wrong += 1;
        }
    }
    assert_eq!(wrong, 0);
}

fn ok(args: &[&str]) -> String {
    let out = sorter(args);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// The whole user path: render, `calibrate`, `register` on an empty board, then `detect` and `dry-run` on frames of
/// the demo scenario, against the renderer's truth; and bad input refused with exit status 2.
#[test]
fn the_commands_detect_and_dry_run_agree_with_the_truth() {
    let dir = common::temp_dir("detect-cli");
    let d = |p: &str| dir.join(p).to_str().unwrap().to_string();
    ok(&["sim", "render", "--out", &d("empty"), "--calibration-views", "18"]);
    ok(&["calibrate", "--images", &d("empty"), "--out", &d("camera.yml")]);
    ok(&["register", &d("empty/frame_000.png"), "--calib", &d("camera.yml"), "--out", &d("extrinsics.yml")]);
    ok(&["sim", "render", "--scenario", "scenarios/demo.toml", "--frames", "3", "--fps", "1", "--out", &d("frames")]);
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("frames/truth.json")).unwrap()).unwrap();
    let calib = ["--calib", &d("camera.yml"), "--extrinsics", &d("extrinsics.yml")];
    let frame2 = d("frames/frame_002.png");
    let mut args = vec!["detect", frame2.as_str(), "--json", "--annotate"];
    let annotated = d("annotated.png");
    args.push(&annotated);
    args.extend(calib);
    let found: serde_json::Value = serde_json::from_str(&ok(&args)).unwrap();
    let want = truth["frames"][2]["objects"].as_array().unwrap();
    let got = found["detections"].as_array().unwrap();
    assert_eq!(got.len(), want.len(), "{got:?}");
    for w in want {
        let p: Vec<f64> = w["robot_mm"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        let kind = if w["kind"] == "ball" { "ball" } else { "object" };
        let err = got
            .iter()
            .filter(|g| g["color"] == w["color"] && g["kind"] == kind)
            .map(|g| {
                let q: Vec<f64> = g["robot_mm"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
                (q[0] - p[0]).hypot(q[1] - p[1])
            })
            .fold(f64::INFINITY, f64::min);
        // Through the calibration and registration the commands made, not the renderer's camera.
        assert!(err < 1.0, "{w}: nearest is {err} mm off");
    }
    assert!(sorter::vision::photo::load_color(&dir.join("annotated.png")).is_ok());
    let (frames_dir, drawn) = (d("frames"), d("drawn"));
    let mut args = vec!["dry-run", "--images", &frames_dir, "--json", "--annotate", &drawn];
    args.extend(calib);
    let run: serde_json::Value = serde_json::from_str(&ok(&args)).unwrap();
    let frames = run["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 3);
    for (f, t) in frames.iter().zip(truth["frames"].as_array().unwrap()) {
        assert_eq!(f["detections"].as_array().unwrap().len(), t["objects"].as_array().unwrap().len(), "{f}");
    }
    assert_eq!(std::fs::read_dir(dir.join("drawn")).unwrap().count(), 3);
    // Bad input: exit status 2, with the thing and the reason.
    for (args, says) in [
        (vec!["detect", "/nonexistent.png"], "/nonexistent.png: no such file"),
        (vec!["dry-run", "--images", &frames_dir, "--annotate", &frames_dir], "would overwrite"),
        (
            vec![
                "detect",
                "/usr/share/doc/opencv-doc/examples/data/smarties.png",
                calib[0],
                calib[1],
                calib[2],
                calib[3],
            ],
            "calibration is for 1280x720",
        ),
        (vec!["detect", frame2.as_str(), "--hsv", "1270", "0", "20", "20"], "not inside the 1280x720 photo"),
    ] {
        let out = sorter(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

/// PNG frames are decoded by the `png` crate: the same pixels as OpenCV's decoder, for RGB and palette files.
#[test]
fn png_decoding_matches_opencv() {
    use opencv::prelude::*;
    let data = Path::new("/usr/share/doc/opencv-doc/examples/data");
    for name in ["smarties.png", "detect_blob.png", "chicky_512.png", "ml.png"] {
        let path = data.join(name);
        let ours = sorter::vision::photo::load_color(&path).unwrap();
        let theirs = opencv::imgcodecs::imread(path.to_str().unwrap(), opencv::imgcodecs::IMREAD_COLOR).unwrap();
        assert_eq!(ours.data_bytes().unwrap(), theirs.data_bytes().unwrap(), "{name}");
    }
}

/// Objects' widths across the gripper's closing direction, from one oblique photo: for cubes at several turns and the
/// cap, in several directions, within 2.6 mm of the truth (twice the worst measured, 1.3 mm, the cube square to the
/// camera; the same over other noise seeds). Both objects must be found in every photo.
#[test]
fn object_widths_across_a_direction_are_measured() {
    let c = config();
    let cam = photos::cell_camera(&c, Lens::Pinhole);
    let localizer = Localizer { camera: cam, ball_radius_mm: 10.0 };
    let detector = Detector::new(&c, Some(localizer), true);
    let mut worst: f64 = 0.0;
    for (k, yaw) in [0.0, 0.4, 0.8, 1.2].into_iter().enumerate() {
        let placed = [
            Placed { color: "green", shape: Shape::cube(yaw), board_mm: [40.0 + 50.0 * k as f64, 30.0] },
            Placed { color: "orange", shape: Shape::CYLINDER, board_mm: [60.0 + 40.0 * k as f64, 75.0] },
        ];
        let shot = shoot(&c, cam, CellRenderer::DEFAULT_LIGHT, &placed, k as u64);
        let mut found: Vec<&str> = shot.frame.detections.iter().map(|d| d.color.as_str()).collect();
        found.sort_unstable();
        assert_eq!(found, ["green", "orange"], "yaw {yaw}: {:?}", shot.frame.rejected);
        for d in &shot.frame.detections {
            for angle in [0.0f64, 0.5, 1.0, 1.57, 2.3] {
                let dir = nalgebra::Vector2::new(angle.cos(), angle.sin());
                let width = detector.width_across_mm(d, &dir).unwrap();
                let truth = match d.color.as_str() {
                    "green" => 20.0 * ((yaw - angle).cos().abs() + (yaw - angle).sin().abs()),
                    _ => 16.0,
                };
                worst = worst.max((width - truth).abs());
                assert!((width - truth).abs() < 2.6, "{} yaw {yaw} dir {angle}: {width:.1} vs {truth:.1}", d.color);
            }
        }
    }
    eprintln!("object widths: worst error {worst:.2} mm");
}

#[test]
fn a_ball_hidden_in_a_cluster_is_found_or_an_obstacle() {
    // Touching balls (1 mm apart, as a handful lands) whose middle one reaches the cluster's outline only in the
    // notches between its neighbours: the centre of a plus of five, the middle of a row of three with one more on
    // from each end, a triangle; in several colour mixes and places. Each ball is either found (its colour, within
    // 1 mm) or inside a rejected region whose footprint the cell keeps its fingers out of.
    let c = config();
    let camera = photos::cell_camera(&c, Lens::Pinhole);
    let d = 21.0;
    let (s, h) = (d * 10f64.to_radians().sin(), d * 10f64.to_radians().cos());
    // The row of three at (60, 25) along 10° (as the crowded board's, where the hidden green was first seen), the
    // two on from its ends at right angles to it.
    let row = |x: f64, y: f64, [a, b, e, f, g]: [&'static str; 5]| {
        vec![
            ball(a, x + h, y + s),
            ball(b, x, y),
            ball(e, x - h, y - s),
            ball(f, x + h - s, y + s + h),
            ball(g, x - h - s, y - s + h),
        ]
    };
    let plus = |x: f64, y: f64, [a, b, e, f, g]: [&'static str; 5]| {
        vec![ball(a, x, y), ball(b, x + d, y), ball(e, x - d, y), ball(f, x, y + d), ball(g, x, y - d)]
    };
    let triangle = |x: f64, y: f64, [a, b, e]: [&'static str; 3]| {
        vec![ball(a, x, y), ball(b, x + d, y), ball(e, x + d / 2.0, y + d * 3f64.sqrt() / 2.0)]
    };
    let clusters = [
        ("row of three, red-green-red", row(60.0, 25.0, ["red", "green", "red", "green", "green"])),
        ("row of three, orange-yellow-orange", row(160.0, 30.0, ["orange", "yellow", "orange", "yellow", "red"])),
        ("plus, green centre", plus(60.0, 40.0, ["green", "red", "red", "red", "red"])),
        ("plus, yellow centre", plus(180.0, 40.0, ["yellow", "orange", "green", "orange", "red"])),
        ("triangle, green", triangle(40.0, 20.0, ["red", "red", "green"])),
        ("triangle, mixed", triangle(170.0, 50.0, ["orange", "green", "yellow"])),
    ];
    let detector = Detector::new(&c, Some(Localizer { camera, ball_radius_mm: 10.0 }), true);
    let mut missed = Vec::new();
    for (k, (what, placed)) in clusters.iter().enumerate() {
        let shot = shoot(&c, camera, CellRenderer::DEFAULT_LIGHT, placed, k as u64);
        let regions: Vec<_> =
            shot.frame.rejected.iter().filter(|r| !r.speck).filter_map(|r| detector.region_on_table(r)).collect();
        for (color, _, p) in &shot.truth {
            let found = shot.frame.detections.iter().any(|d| {
                &d.color == color && d.kind == Kind::Ball && d.robot_mm.is_some_and(|q| (q.xy() - p.xy()).norm() <= 1.0)
            });
            let obstacle = regions.iter().any(|(center, reach)| (center.xy() - p.xy()).norm() <= *reach);
            if !(found || obstacle) {
                missed.push(format!("{what}: the {color} ball at ({:.1}, {:.1})", p.x, p.y));
            }
        }
        // Nothing else is found.
        assert!(shot.frame.detections.len() <= placed.len(), "{what}: {:?}", shot.frame.detections);
    }
    assert!(missed.is_empty(), "neither found nor an obstacle: {missed:?}");
}
