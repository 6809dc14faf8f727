//! Colours under changed light, on rendered photos: the cell registered once in neutral light (its board's light
//! stored as the reference), then the light's colour temperature, a fluorescent tint or the exposure changed (in
//! linear light, as a webcam with fixed settings sees a room's light change). Without the board as white reference
//! balls are lost; with it they are found with the right colour, and neutral light is classified bit for bit as
//! without it.

use nalgebra::{Point3, Vector3};
use opencv::core::Rect;
use opencv::prelude::*;
use rand::{Rng, SeedableRng};
use sorter::config::Config;
use sorter::kinematics::Joints;
use sorter::projection::Camera;
use sorter::sim::photos::{self, Lens};
use sorter::sim::render::{ArmState, CellRenderer, Illuminant, Object};
use sorter::solids::Shape;
use sorter::vision::color::{self, Classifier};
use sorter::vision::detect::{Detector, Frame, Kind};
use sorter::vision::localize::Localizer;
use sorter::vision::white_balance::{BoardLight, ChannelMap};
use std::path::Path;

mod common;

fn config() -> Config {
    Config::load(Path::new("config/sorter.toml")).unwrap()
}

/// `n` balls of the configured colours at random board positions, apart, wholly in view.
fn layout(config: &Config, camera: &Camera, n: usize, seed: u64) -> Vec<(String, Object)> {
    let colors: Vec<&str> = config.colors.iter().map(|c| c.name.as_str()).collect();
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    let rb = config.robot_from_board();
    let localizer = Localizer { camera: *camera, ball_radius_mm: 10.0 };
    let mut placed: Vec<(String, Object)> = Vec::new();
    while placed.len() < n {
        let (x, y) = (rng.gen_range(-22.0..247.0), rng.gen_range(-22.0..97.0));
        let at = rb * Point3::new(x, y, 0.0);
        let px = camera.project_world(&(at + Vector3::z() * 10.0)).unwrap();
        let r = localizer.expected_radius_px(px).unwrap() + 3.0;
        let i = &camera.intrinsics;
        let in_view = px.x > r && px.y > r && px.x < f64::from(i.width) - r && px.y < f64::from(i.height) - r;
        if in_view && placed.iter().all(|p| (p.1.center_mm.xy() - at.xy()).norm() > 24.0) {
            let color = colors[placed.len() % colors.len()];
            let rgb = photos::render_color(color).unwrap().rgb();
            placed.push((color.to_string(), Object::on_table(Shape::Ball { radius_mm: 10.0 }, rgb, at.x, at.y)));
        }
    }
    placed
}

/// The cell camera, a renderer of it, the arm parked as the cell parks it, and the detector of config/sorter.toml on
/// the true camera.
struct Bench {
    config: Config,
    camera: Camera,
    renderer: CellRenderer,
    park: ArmState,
    plain: Detector,
}

fn bench() -> Bench {
    let config = config();
    let camera = photos::cell_camera(&config, Lens::Pinhole);
    // A copy of the file's one renderer: a test changes its copy's light.
    let renderer =
        CellRenderer::clone(&common::cell_renderer(camera, photos::cell_scene(&config), CellRenderer::DEFAULT_LIGHT));
    let park = ArmState { joints: Joints::from_deg(config.motion.park_deg), gripper_opening_mm: 30.0 };
    let localizer = Localizer { camera, ball_radius_mm: config.objects.ball_radius_mm };
    let plain = Detector::new(&config, Some(localizer), true);
    Bench { config, camera, renderer, park, plain }
}

impl Bench {
    /// The true camera as a localizer.
    fn plain_localizer(&self) -> Option<Localizer> {
        Some(Localizer { camera: self.camera, ball_radius_mm: self.config.objects.ball_radius_mm })
    }

    /// The board's light in a photo of the empty cell under the renderer's present light: what registering stores.
    fn registration_reference(&self) -> BoardLight {
        let empty = self.renderer.render(&[], Some(&self.park), 999).to_mat().unwrap();
        self.plain.board_light(&empty).unwrap().expect("the board is in view")
    }
}

/// Per light: balls, found within 1.5 mm (as balls), of those with the right colour, their worst error (mm), and
/// detections that are none of the balls.
#[derive(Default, Debug, Clone, Copy, PartialEq)]
struct Tally {
    balls: usize,
    found: usize,
    right: usize,
    worst_mm: f64,
    false_detections: usize,
}

impl Tally {
    fn add(&mut self, frame: &Frame, placed: &[(String, Object)]) {
        self.balls += placed.len();
        let mut used = vec![false; frame.detections.len()];
        for (color, o) in placed {
            let error = |k: usize| {
                let d = &frame.detections[k];
                d.robot_mm.map_or(f64::INFINITY, |p| (p.xy() - o.center_mm.xy()).norm())
            };
            let nearest = (0..frame.detections.len())
                .filter(|&k| frame.detections[k].kind == Kind::Ball)
                .min_by(|&a, &b| error(a).total_cmp(&error(b)));
            if let Some(k) = nearest.filter(|&k| error(k) <= 1.5) {
                used[k] = true;
                self.found += 1;
                if &frame.detections[k].color == color {
                    self.right += 1;
                    self.worst_mm = self.worst_mm.max(error(k));
                }
            }
        }
        self.false_detections += used.iter().filter(|u| !**u).count();
    }

    fn share_right(&self) -> f64 {
        self.right as f64 / self.balls as f64
    }

    fn row(&self) -> String {
        format!(
            "{}/{} | {}/{} | {:.2} mm | {}",
            self.found, self.balls, self.right, self.balls, self.worst_mm, self.false_detections
        )
    }
}

/// The lights of the goal: 2700..7500 K, a fluorescent tint, -1.5..+0.5 EV, and a few of them together.
fn lights() -> Vec<(String, Illuminant)> {
    let mut v = vec![("neutral (6500 K)".to_string(), Illuminant::NEUTRAL)];
    for k in [2700.0, 3200.0, 4000.0, 5000.0, 7500.0] {
        v.push((format!("{k} K"), Illuminant::kelvin(k)));
    }
    v.push(("fluorescent (4100 K, +15% green)".into(), Illuminant::fluorescent()));
    for ev in [-1.5, -1.0, -0.5, 0.5] {
        v.push((format!("{ev:+} EV"), Illuminant::NEUTRAL.with_exposure_ev(ev)));
    }
    v.push(("2700 K, -1 EV".into(), Illuminant::kelvin(2700.0).with_exposure_ev(-1.0)));
    v.push(("fluorescent, -1.5 EV".into(), Illuminant::fluorescent().with_exposure_ev(-1.5)));
    v.push(("7500 K, +0.5 EV".into(), Illuminant::kelvin(7500.0).with_exposure_ev(0.5)));
    v
}

/// Forty balls in four layouts under every light of the goal, registered once in neutral light: today's detector
/// (photos used as they are) against the one that takes the board as white reference.
#[test]
fn balls_keep_their_colours_under_changed_light() {
    let mut b = bench();
    let balanced = b.plain.clone().with_reference(Some(b.registration_reference()));
    let layouts: Vec<_> = (0..4).map(|s| layout(&b.config, &b.camera, 10, 100 + s)).collect();
    let mut table =
        vec!["| light | before: found | right colour | worst | false | after: found | right colour | worst | false |"
            .to_string()];
    let mut results = Vec::new();
    let mut worst_gain_error = [0.0f64; 2];
    for (name, light) in lights() {
        b.renderer.set_illuminant(light);
        let (mut before, mut after) = (Tally::default(), Tally::default());
        for (k, placed) in layouts.iter().enumerate() {
            let objects: Vec<Object> = placed.iter().map(|p| p.1).collect();
            let image = b.renderer.render(&objects, Some(&b.park), k as u64).to_mat().unwrap();
            before.add(&b.plain.detect(&image).unwrap(), placed);
            let frame = balanced.detect(&image).unwrap();
            after.add(&frame, placed);
            let wb = frame.white_balance.expect("the board is measured");
            // The gains found undo the light's (where the white is not clipped).
            // The gains found undo the light's: within 3% from the white squares, 6% from the black ones where the
            // white is clipped (or nearly).
            let truth = light.gains_rgb();
            for (c, channel) in ["red", "green", "blue"].into_iter().enumerate() {
                let clipped = wb.white_rgb[c] > 0.9 || wb.warnings.iter().any(|w| w.contains(channel));
                let error = wb.gains_rgb[c] * truth[c] - 1.0;
                worst_gain_error[usize::from(clipped)] = worst_gain_error[usize::from(clipped)].max(error.abs());
                let tolerance = if clipped { 0.06 } else { 0.03 };
                assert!(
                    error.abs() < tolerance,
                    "{name}: {channel} gain {} for a light of {}",
                    wb.gains_rgb[c],
                    truth[c]
                );
            }
        }
        table.push(format!("| {name} | {} | {} |", before.row(), after.row()));
        results.push((name, before, after));
    }
    eprintln!("{}", table.join("\n"));
    eprintln!(
        "gains against the light's: worst {:.1}% from the white squares, {:.1}% where the white is clipped",
        100.0 * worst_gain_error[0],
        100.0 * worst_gain_error[1]
    );
    for (name, before, after) in &results {
        assert!(after.share_right() >= 0.97, "{name}: {after:?}");
        assert!(after.false_detections <= before.false_detections, "{name}: {after:?} against {before:?}");
        assert!(after.worst_mm <= 1.5, "{name}: {after:?}");
    }
    // The problem is visible without the reference: a warm lamp and a darker room lose balls.
    for lost in ["2700 K", "-1.5 EV"] {
        let (_, before, _) = results.iter().find(|r| r.0 == lost).unwrap();
        assert!(before.share_right() < 0.9, "{lost} should lose balls without the board's reference: {before:?}");
    }
}

/// In neutral light the correction is within the noise of the identity and nothing changes, bit for bit: the same
/// detections, the same rejections. And the identity tables give the same labels as no tables at all.
#[test]
fn neutral_light_is_classified_exactly_as_before() {
    let b = bench();
    let balanced = b.plain.clone().with_reference(Some(b.registration_reference()));
    for seed in 0..3 {
        let placed = layout(&b.config, &b.camera, 10, 200 + seed);
        let objects: Vec<Object> = placed.iter().map(|p| p.1).collect();
        let image = b.renderer.render(&objects, Some(&b.park), seed).to_mat().unwrap();
        let (plain, corrected) = (b.plain.detect(&image).unwrap(), balanced.detect(&image).unwrap());
        let wb = corrected.white_balance.as_ref().unwrap();
        assert!(!wb.applied && wb.warnings.is_empty(), "{wb:?}");
        assert!(wb.gains_rgb.iter().all(|g| (g - 1.0).abs() < 0.02) && wb.exposure_ev.abs() < 0.03, "{wb:?}");
        assert_eq!(plain.detections, corrected.detections);
        assert_eq!(plain.rejected, corrected.rejected);
        let classifier = Classifier::new(&b.config.colors);
        let whole = Rect::new(0, 0, image.cols(), image.rows());
        let without = color::masks(&image, &classifier, whole, None, None).unwrap();
        let identity = color::masks(&image, &classifier, whole, None, Some(&ChannelMap::identity())).unwrap();
        assert_eq!(without.labels.data_bytes().unwrap(), identity.labels.data_bytes().unwrap());
        assert_eq!(without.any.data_bytes().unwrap(), identity.any.data_bytes().unwrap());
    }
}

/// Light that has moved too far is said so: a white clipped by overexposure, a board too dark to trust; neutral
/// and the goal's lights in range without clipping say nothing.
#[test]
fn light_too_far_gone_is_warned_about() {
    let mut b = bench();
    let balanced = b.plain.clone().with_reference(Some(b.registration_reference()));
    let placed = layout(&b.config, &b.camera, 6, 300);
    let objects: Vec<Object> = placed.iter().map(|p| p.1).collect();
    for (light, says) in [
        (Illuminant::NEUTRAL, None),
        (Illuminant::kelvin(5000.0).with_exposure_ev(-1.0), None),
        (Illuminant::NEUTRAL.with_exposure_ev(1.5), Some("clipped in green")),
        (Illuminant::kelvin(2700.0), Some("clipped in red")),
        (Illuminant::NEUTRAL.with_exposure_ev(-4.5), Some("too dark in green")),
        (Illuminant::kelvin(2700.0).with_exposure_ev(-2.0), Some("too dark in blue")),
    ] {
        b.renderer.set_illuminant(light);
        let image = b.renderer.render(&objects, Some(&b.park), 1).to_mat().unwrap();
        let wb = balanced.white_balance(&image).unwrap().unwrap();
        match says {
            None => assert!(wb.warnings.is_empty(), "{light:?}: {:?}", wb.warnings),
            Some(s) => assert!(wb.warnings.iter().any(|w| w.contains(s)), "{light:?}: {:?}", wb.warnings),
        }
    }
}

/// The simulated cell, registered in neutral light, sorts the default scenario's objects under a warm desk lamp a
/// stop darker (`scenarios/lamp.toml`), by the simulator's account; every photo's report says how it was corrected.
#[test]
fn the_cell_sorts_under_a_warm_dim_lamp() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_sorter"))
        .args(["run", "--json", "--scenario", "scenarios/lamp.toml"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("run sorter");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["status"], "done", "{stderr}");
    assert_eq!(report["violations"], 0);
    let world = report["world"]["objects"].as_array().unwrap();
    assert_eq!(world.len(), 8);
    for o in world {
        assert_eq!(
            o["final"].as_str().unwrap(),
            format!("bin:{}", o["expected_bin"].as_str().unwrap()),
            "{o}\n{stderr}"
        );
    }
    let light = Illuminant::kelvin(2700.0).with_exposure_ev(-1.0).gains_rgb();
    let passes = report["passes"].as_array().unwrap();
    assert!(!passes.is_empty());
    for p in passes {
        let wb = &p["white_balance"];
        assert_eq!(wb["reference"], "registration", "{p}");
        assert_eq!(wb["applied"], true, "{p}");
        for (c, truth) in light.iter().enumerate() {
            let gain = wb["gains_rgb"][c].as_f64().unwrap();
            assert!(
                (gain * truth - 1.0).abs() < 0.06,
                "pass {}: channel {c} gain {gain} for a light of {truth}",
                p["pass"]
            );
        }
        assert!((wb["exposure_ev"].as_f64().unwrap() + 1.0).abs() < 0.1, "{p}");
    }
}

/// The white reference is kept in extrinsics.yml exactly; a file without it (an older registration) loads with
/// none; a malformed one is refused naming the key.
#[test]
fn the_white_reference_is_stored_with_the_registration() {
    use sorter::vision::storage::{load_extrinsics, save_extrinsics, ExtrinsicsFile};
    let b = bench();
    let dir = common::temp_dir("light");
    let path = dir.join("extrinsics.yml");
    let camera_from_board = b.camera.camera_from_world * b.config.robot_from_board();
    let light = b.registration_reference();
    assert_eq!(light.squares.len(), 55, "every square of the 11 x 5 board is in view");
    let file = ExtrinsicsFile {
        camera_from_board,
        reprojection_error: 0.05,
        board_light: Some(light),
        robot_from_camera: None,
    };
    save_extrinsics(&path, &file).unwrap();
    let back = load_extrinsics(&path).unwrap();
    assert_eq!(back.board_light, file.board_light);
    let text = std::fs::read_to_string(&path).unwrap();
    for key in ["board_white_rgb", "board_black_rgb", "board_squares"] {
        assert!(text.contains(key), "{key} missing from\n{text}");
    }
    // Registered by an older sorter: no reference, photos used as they are.
    save_extrinsics(&path, &ExtrinsicsFile { board_light: None, ..file.clone() }).unwrap();
    assert_eq!(load_extrinsics(&path).unwrap().board_light, None);
    let old = Detector::new(&b.config, b.plain_localizer(), true).with_reference(None);
    let photo = b.renderer.render(&[], Some(&b.park), 3).to_mat().unwrap();
    let wb = old.white_balance(&photo).unwrap().unwrap();
    assert_eq!((wb.gains_rgb, wb.applied), ([1.0; 3], false));
    // A level outside 0..1 is refused, naming the key.
    let bad = text.replace(
        "board_squares: !!opencv-matrix\n   rows: 55\n   cols: 6",
        "board_squares: !!opencv-matrix\n   rows: 66\n   cols: 5",
    );
    std::fs::write(&path, bad).unwrap();
    let err = load_extrinsics(&path).unwrap_err();
    assert!(
        matches!(err, sorter::vision::storage::StorageError::BadValue { key: "board_squares", .. })
            && format!("{err}").contains("`board_squares`"),
        "{err}"
    );
}

/// The photos of `layouts` under the renderer's present light.
fn photos_of(b: &Bench, layouts: &[Vec<(String, Object)>], seed: u64) -> Vec<Mat> {
    let render = |(k, placed): (usize, &Vec<(String, Object)>)| {
        let objects: Vec<Object> = placed.iter().map(|p| p.1).collect();
        b.renderer.render(&objects, Some(&b.park), seed + k as u64).to_mat().unwrap()
    };
    layouts.iter().enumerate().map(render).collect()
}

/// Which placed ball a learned ball is (by the renderer's truth, within 3 mm), and its true colour.
fn truth_of<'a>(b: &Bench, placed: &'a [(String, Object)], board_mm: Option<nalgebra::Point2<f64>>) -> Option<&'a str> {
    let p = b.config.robot_from_board() * Point3::new(board_mm?.x, board_mm?.y, 0.0);
    placed.iter().find(|o| (o.1.center_mm.xy() - p.xy()).norm() < 3.0).map(|o| o.0.as_str())
}

/// Ranges learned from two photos of ten balls in neutral light, the colours named in an order of their own: every
/// ball is put in its true colour, and the learned ranges detect balls on other boards, in neutral and changed light,
/// as well as the shipped ranges do, with no more false detections.
#[test]
fn learned_colours_detect_as_well_as_the_shipped_ones() {
    use sorter::vision::learn::{self, Naming};
    let mut b = bench();
    let reference = b.registration_reference();
    let localizer = b.plain_localizer().unwrap();
    let teach: Vec<_> = (0..2).map(|s| layout(&b.config, &b.camera, 10, 400 + s)).collect();
    let photos = photos_of(&b, &teach, 40);
    let mut names: Vec<String> = b.config.colors.iter().map(|c| c.name.clone()).collect();
    names.reverse();
    let learned =
        learn::learn(&b.config, localizer, Some(reference.clone()), &photos, &names, Naming::AnyOrder).unwrap();
    assert_eq!(learned.blobs.len(), 20, "{:?}", learned.blobs);
    for (k, blob) in learned.blobs.iter().enumerate() {
        assert_eq!(learned.color_of(k), truth_of(&b, &teach[blob.photo], blob.board_mm), "{blob:?}");
    }
    for c in &learned.colors {
        eprintln!(
            "{}: hsv = {:?} (shipped {:?})",
            c.name,
            c.hsv,
            b.config.colors.iter().find(|s| s.name == c.name).unwrap().hsv
        );
    }
    let checks = learned.check(&b.config, localizer, Some(reference.clone()), &photos).unwrap();
    assert!(checks.iter().all(|c| c.right == c.balls && c.other == 0), "{checks:?}");
    let with_learned = Config { colors: learned.colors(&b.config), ..b.config.clone() };
    let shipped = b.plain.clone().with_reference(Some(reference.clone()));
    let taught = Detector::new(&with_learned, b.plain_localizer(), true).with_reference(Some(reference));
    let boards: Vec<_> = (0..4).map(|s| layout(&b.config, &b.camera, 10, 500 + s)).collect();
    for (name, light) in [
        ("neutral", Illuminant::NEUTRAL),
        ("2700 K", Illuminant::kelvin(2700.0)),
        ("fluorescent", Illuminant::fluorescent()),
        ("-1.5 EV", Illuminant::NEUTRAL.with_exposure_ev(-1.5)),
        ("7500 K, +0.5 EV", Illuminant::kelvin(7500.0).with_exposure_ev(0.5)),
    ] {
        b.renderer.set_illuminant(light);
        let (mut by_shipped, mut by_learned) = (Tally::default(), Tally::default());
        for (image, placed) in photos_of(&b, &boards, 60).iter().zip(&boards) {
            by_shipped.add(&shipped.detect(image).unwrap(), placed);
            by_learned.add(&taught.detect(image).unwrap(), placed);
        }
        eprintln!("| {name} | shipped {} | learned {} |", by_shipped.row(), by_learned.row());
        assert!(by_learned.right >= by_shipped.right, "{name}: {by_learned:?} against {by_shipped:?}");
        assert!(by_learned.false_detections <= by_shipped.false_detections, "{name}: {by_learned:?}");
        assert!(by_learned.worst_mm <= 1.5, "{name}: {by_learned:?}");
    }
}

/// By position: one ball of each colour per photo, named in their order along the board's x axis; and colours that
/// cannot be told apart (red balls named red and orange) are refused with the reason.
#[test]
fn colours_are_learned_by_position_and_overlaps_refused() {
    use sorter::vision::learn::{self, Naming};
    let b = bench();
    let reference = b.registration_reference();
    let localizer = b.plain_localizer().unwrap();
    let rb = b.config.robot_from_board();
    let names: Vec<String> = ["green", "red", "yellow", "orange"].map(String::from).into();
    let row = |y: f64| -> Vec<(String, Object)> {
        names
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let at = rb * Point3::new(30.0 + 55.0 * i as f64, y, 0.0);
                let rgb = photos::render_color(n).unwrap().rgb();
                (n.clone(), Object::on_table(Shape::Ball { radius_mm: 10.0 }, rgb, at.x, at.y))
            })
            .collect()
    };
    let rows = vec![row(20.0), row(60.0)];
    let photos = photos_of(&b, &rows, 70);
    let learned =
        learn::learn(&b.config, localizer, Some(reference.clone()), &photos, &names, Naming::ByPosition).unwrap();
    for (k, blob) in learned.blobs.iter().enumerate() {
        assert_eq!(learned.color_of(k), truth_of(&b, &rows[blob.photo], blob.board_mm), "{blob:?}");
    }
    let checks = learned.check(&b.config, localizer, Some(reference.clone()), &photos).unwrap();
    assert!(checks.iter().all(|c| c.right == 4 && c.other == 0), "{checks:?}");
    // Three balls named as four colours by position: refused.
    let short = vec![row(20.0)[..3].to_vec()];
    let e = learn::learn(
        &b.config,
        localizer,
        Some(reference.clone()),
        &photos_of(&b, &short, 80),
        &names,
        Naming::ByPosition,
    )
    .unwrap_err();
    assert!(
        matches!(e, learn::LearnError::Refused(_)) && e.to_string().contains("3 ball(s) found but 4 colours named"),
        "{e}"
    );
    // Only red balls, named red and orange.
    let reds: Vec<(String, Object)> = row(40.0)
        .into_iter()
        .map(|(_, o)| ("red".to_string(), Object { color: photos::render_color("red").unwrap().rgb(), ..o }))
        .collect();
    let two = ["red", "orange"].map(String::from);
    let e = learn::learn(&b.config, localizer, Some(reference), &photos_of(&b, &[reds], 90), &two, Naming::AnyOrder)
        .unwrap_err();
    assert!(matches!(e, learn::LearnError::Refused(_)) && e.to_string().contains("`red` and `orange` overlap"), "{e}");
}

/// `sorter colors learn --write` on rendered photos: the ranges go into a copy of the config with every comment and
/// line kept but the colours' `hsv`; colours that overlap are refused with exit status 2 and the file untouched.
#[test]
fn colors_learn_writes_the_config_keeping_its_comments() {
    use sorter::vision::storage::{save_camera, save_extrinsics, write_png, CameraFile, ExtrinsicsFile};
    let b = bench();
    let dir = common::temp_dir("learn");
    let (calib, extrinsics, config_path) =
        (dir.join("camera.yml"), dir.join("extrinsics.yml"), dir.join("sorter.toml"));
    let intrinsics = b.camera.intrinsics;
    save_camera(&calib, &CameraFile { intrinsics, avg_reprojection_error: 0.05, per_view_errors: Vec::new() }).unwrap();
    let file = ExtrinsicsFile {
        camera_from_board: b.camera.camera_from_world * b.config.robot_from_board(),
        reprojection_error: 0.05,
        board_light: Some(b.registration_reference()),
        robot_from_camera: None,
    };
    save_extrinsics(&extrinsics, &file).unwrap();
    let original = std::fs::read_to_string("config/sorter.toml").unwrap();
    std::fs::write(&config_path, &original).unwrap();
    let teach: Vec<_> = (0..2).map(|s| layout(&b.config, &b.camera, 10, 600 + s)).collect();
    let mut photos = Vec::new();
    for (k, image) in photos_of(&b, &teach, 20).iter().enumerate() {
        let path = dir.join(format!("teach_{k}.png"));
        write_png(&path, image).unwrap();
        photos.push(path.to_str().unwrap().to_string());
    }
    let run = |extra: &[&str]| {
        let mut args = vec!["--config", config_path.to_str().unwrap(), "colors", "learn"];
        args.extend(photos.iter().map(String::as_str));
        args.extend(["--calib", calib.to_str().unwrap(), "--extrinsics", extrinsics.to_str().unwrap()]);
        args.extend(extra);
        std::process::Command::new(env!("CARGO_BIN_EXE_sorter")).args(&args).output().unwrap()
    };
    let out = run(&["--write", "--masks", dir.join("masks").to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        stdout.contains("10/10 ball(s) detected with the learned ranges, 10 with their colour, 0 other"),
        "{stdout}"
    );
    let written = std::fs::read_to_string(&config_path).unwrap();
    let (before, after): (Vec<&str>, Vec<&str>) = (original.lines().collect(), written.lines().collect());
    assert_eq!(before.len(), after.len(), "{written}");
    let mut changed = 0;
    for (a, w) in before.iter().zip(&after) {
        if a != w {
            assert!(a.starts_with("hsv = ") && w.starts_with("hsv = "), "{a} became {w}");
            changed += 1;
        }
    }
    assert_eq!(changed, 4, "every colour's ranges learned");
    let learned = Config::load(&config_path).unwrap();
    assert!(learned.colors.iter().zip(&b.config.colors).all(|(l, s)| l.name == s.name && l.hsv != s.hsv));
    for c in &learned.colors {
        assert!(dir.join("masks").join(format!("teach_0_mask_{}.png", c.name)).exists());
    }
    // By position with ten balls in a photo for four colours, and a colour not configured: refused, nothing written.
    let out = run(&["--colors", "red,green,yellow,orange", "--by-position", "--write"]);
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("10 ball(s) found but 4 colours named"));
    let out = run(&["--colors", "red,purple"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("`purple` is not a configured colour"));
    assert_eq!(std::fs::read_to_string(&config_path).unwrap(), written);
}
