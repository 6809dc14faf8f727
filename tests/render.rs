//! The renderer against OpenCV: rendered boards are found with sub-pixel accurate corners, rendered balls have the
//! configured colours (and nothing else does), frames are deterministic, the arm occludes.

use nalgebra::{Isometry3, Point2, Point3, Vector3};
use opencv::core::{Mat, Point2f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{calib3d, imgproc};
use sorter::config::Config;
use sorter::kinematics::{Joints, Kinematics, Pose};
use sorter::projection::{Distortion, Intrinsics};
use sorter::sim::photos;
use sorter::sim::render::{
    calibration_poses, default_cell_camera, ArmState, Board, BoardViewRenderer, CellRenderer, CellScene, Image,
    NamedColor, Object,
};
use sorter::solids::Shape;
use std::path::PathBuf;

/// The cell of config/sorter.toml: robot_from_board, the board, the bins, and each colour's HSV ranges.
struct Cell {
    scene: CellScene,
    ranges: Vec<(String, Vec<[u8; 6]>)>,
    ball_radius_mm: f64,
}

fn cell() -> Cell {
    let config = Config::load(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/sorter.toml")).unwrap();
    let ranges =
        config.colors.iter().map(|c| (c.name.clone(), c.hsv.iter().map(|r| r.map(|v| v as u8)).collect())).collect();
    Cell { scene: photos::cell_scene(&config), ranges, ball_radius_mm: config.objects.ball_radius_mm }
}

fn in_range(hsv: [u8; 3], ranges: &[[u8; 6]]) -> bool {
    ranges.iter().any(|r| (0..3).all(|c| hsv[c] >= r[c] && hsv[c] <= r[c + 3]))
}

fn out_dir() -> PathBuf {
    let dir = std::env::temp_dir().join("sorter-render-test");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn gray(image: &Image) -> Mat {
    let mut g = Mat::default();
    imgproc::cvt_color(&image.to_mat().unwrap(), &mut g, imgproc::COLOR_BGR2GRAY, 0).unwrap();
    g
}

fn to_hsv(image: &Image) -> Mat {
    let mut h = Mat::default();
    imgproc::cvt_color(&image.to_mat().unwrap(), &mut h, imgproc::COLOR_BGR2HSV, 0).unwrap();
    h
}

fn hsv_at(hsv: &Mat, x: u32, y: u32) -> [u8; 3] {
    hsv.at_2d::<opencv::core::Vec3b>(y as i32, x as i32).unwrap().0
}

/// RMS distance (px) from each detected corner to its nearest ground-truth corner, checking that the nearest
/// corners are all different (a one-to-one match, whichever of the symmetric orientations was reported).
fn rms_to_truth(found: &Vector<Point2f>, truth: &[Point2<f64>]) -> f64 {
    assert_eq!(found.len(), truth.len(), "corner count");
    let mut used = vec![false; truth.len()];
    let sum: f64 = found
        .iter()
        .map(|f| {
            let (i, d2) = truth
                .iter()
                .map(|t| (t.x - f.x as f64).powi(2) + (t.y - f.y as f64).powi(2))
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            assert!(!used[i], "two detections match ground-truth corner {i}");
            used[i] = true;
            d2
        })
        .sum();
    (sum / found.len() as f64).sqrt()
}

/// Both OpenCV detectors on one image: (RMS of findChessboardCornersSB, RMS of findChessboardCorners +
/// cornerSubPix), in pixels.
fn corner_errors(image: &Image, board: &Board, truth: &[Point2<f64>]) -> (f64, f64) {
    let g = gray(image);
    let size = Size::new(board.inner_corners[0] as i32, board.inner_corners[1] as i32);
    let mut sb = Vector::<Point2f>::new();
    let flags = calib3d::CALIB_CB_EXHAUSTIVE | calib3d::CALIB_CB_ACCURACY;
    assert!(calib3d::find_chessboard_corners_sb(&g, size, &mut sb, flags).unwrap(), "findChessboardCornersSB failed");
    let mut classic = Vector::<Point2f>::new();
    let flags = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_NORMALIZE_IMAGE;
    assert!(calib3d::find_chessboard_corners(&g, size, &mut classic, flags).unwrap(), "findChessboardCorners failed");
    let criteria = TermCriteria::new(opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS, 100, 1e-4);
    imgproc::corner_sub_pix(&g, &mut classic, Size::new(7, 7), Size::new(-1, -1), criteria.unwrap()).unwrap();
    (rms_to_truth(&sb, truth), rms_to_truth(&classic, truth))
}

/// A reachable pose over the board (pitch 90, grasp point 60 mm up), and the gripper open.
fn arm_over_board(cell: &Cell, board_xy: [f64; 2]) -> ArmState {
    let p = cell.scene.robot_from_board * Point3::new(board_xy[0], board_xy[1], 0.0);
    let kin = Kinematics::default();
    let joints = kin.ik(&Pose::new(p.x, p.y, 60.0, 90.0), &Joints::default()).unwrap();
    ArmState { joints, gripper_opening_mm: 30.0 }
}

/// Balls of every named colour at board-frame positions, resting on the board.
fn balls(cell: &Cell, at: &[[f64; 2]]) -> Vec<Object> {
    at.iter()
        .zip(NamedColor::ALL.iter().cycle())
        .map(|(xy, c)| {
            let p = cell.scene.robot_from_board * Point3::new(xy[0], xy[1], 0.0);
            Object::on_table(Shape::Ball { radius_mm: cell.ball_radius_mm }, c.rgb(), p.x, p.y)
        })
        .collect()
}

#[test]
fn default_cell_board_corners_are_found_to_a_tenth_of_a_pixel() {
    let cell = cell();
    let camera = default_cell_camera(&cell.scene.robot_from_board, 1280, 720);
    let renderer = CellRenderer::new(camera, cell.scene.clone());
    let truth: Vec<Point2<f64>> = cell
        .scene
        .board
        .object_points()
        .iter()
        .map(|p| renderer.pixel_of(&(cell.scene.robot_from_board * p)).unwrap())
        .collect();
    // The empty cell: nothing hides the pattern.
    let image = renderer.render(&[], None, 1);
    let (sb, classic) = corner_errors(&image, &cell.scene.board, &truth);
    println!("default cell: SB RMS {sb:.4} px, classic + cornerSubPix RMS {classic:.4} px");
    assert!(sb < 0.15 && classic < 0.15, "SB {sb} px, classic {classic} px");

    let mut objects = balls(&cell, &[[12.5, 12.5], [87.5, 37.5], [162.5, 62.5], [212.5, 12.5], [37.5, 62.5]]);
    let cube_at = cell.scene.robot_from_board * Point3::new(137.5, -12.5, 0.0);
    objects.push(Object::on_table(Shape::cube(0.4), NamedColor::Blue.rgb(), cube_at.x, cube_at.y));
    let cyl_at = cell.scene.robot_from_board * Point3::new(62.5, 87.5, 0.0);
    objects.push(Object::on_table(Shape::CYLINDER, NamedColor::Orange.rgb(), cyl_at.x, cyl_at.y));
    let arm = arm_over_board(&cell, [112.5, 12.5]);
    renderer.render(&objects, Some(&arm), 1).write_png(&out_dir().join("default_cell.png")).unwrap();
}

#[test]
fn calibration_views_give_accurate_corners_for_pinhole_and_fisheye() {
    let board = Board::DEFAULT_CELL;
    let pinhole = default_cell_camera(&Isometry3::identity(), 1280, 720).intrinsics;
    let fisheye = Intrinsics {
        fx: 640.0,
        fy: 640.0,
        cx: 643.0,
        cy: 357.0,
        distortion: Distortion::Fisheye { k1: 0.05, k2: -0.01, k3: 0.002, k4: 0.0 },
        ..pinhole
    };
    for (name, intrinsics) in [("pinhole", pinhole), ("fisheye", fisheye)] {
        let renderer = BoardViewRenderer::new(intrinsics, board);
        let poses = calibration_poses(&intrinsics, &board, 5, 7).unwrap();
        for (k, pose) in poses.iter().enumerate() {
            let image = renderer.render(pose, k as u64);
            if k == 0 {
                image.write_png(&out_dir().join(format!("calibration_{name}.png"))).unwrap();
            }
            let truth: Vec<Point2<f64>> =
                board.object_points().iter().map(|p| intrinsics.project(&(pose * p)).unwrap()).collect();
            let (sb, classic) = corner_errors(&image, &board, &truth);
            println!("{name} view {k}: SB RMS {sb:.4} px, classic + cornerSubPix RMS {classic:.4} px");
            assert!(sb < 0.15 && classic < 0.15, "{name} view {k}: SB {sb} px, classic {classic} px");
        }
    }
}

#[test]
fn calibration_poses_are_varied_in_view_and_deterministic() {
    let board = Board::DEFAULT_CELL;
    let intrinsics = default_cell_camera(&Isometry3::identity(), 1280, 720).intrinsics;
    let poses = calibration_poses(&intrinsics, &board, 18, 3).unwrap();
    assert_eq!(poses, calibration_poses(&intrinsics, &board, 18, 3).unwrap());
    assert_ne!(poses, calibration_poses(&intrinsics, &board, 18, 4).unwrap());
    let (w, h) = (f64::from(intrinsics.width), f64::from(intrinsics.height));
    let (lo, hi) = board.outline();
    let mut regions = [false; 9];
    let (mut max_tilt_x, mut max_tilt_y) = (0f64, 0f64);
    for pose in &poses {
        let corners: Vec<Point2<f64>> = [(lo.x, lo.y), (hi.x, lo.y), (hi.x, hi.y), (lo.x, hi.y)]
            .iter()
            .map(|&(x, y)| intrinsics.project(&(pose * Point3::new(x, y, 0.0))).unwrap())
            .collect();
        assert!(corners.iter().all(|c| c.x >= 0.0 && c.y >= 0.0 && c.x < w && c.y < h), "board leaves the image");
        let c = intrinsics.project(&(pose * board.center())).unwrap();
        regions[(c.y / h * 3.0) as usize * 3 + (c.x / w * 3.0) as usize] = true;
        let n = pose.rotation * Vector3::z();
        max_tilt_x = max_tilt_x.max(n.y.atan2(n.z).abs().to_degrees());
        max_tilt_y = max_tilt_y.max(n.x.atan2(n.z).abs().to_degrees());
    }
    assert!(regions.iter().all(|&r| r), "board centres cover every ninth of the image: {regions:?}");
    println!("{} poses: tilts up to {max_tilt_x:.0} deg about x, {max_tilt_y:.0} deg about y", poses.len());
    assert!(max_tilt_x > 30.0 && max_tilt_y > 30.0, "tilts up to {max_tilt_x:.0} and {max_tilt_y:.0} deg");
}

#[test]
fn balls_have_their_configured_colours_and_nothing_else_does() {
    let cell = cell();
    let camera = default_cell_camera(&cell.scene.robot_from_board, 1280, 720);
    let renderer = CellRenderer::new(camera, cell.scene.clone());
    let at = [[12.5, 12.5], [87.5, 37.5], [162.5, 62.5], [212.5, 12.5], [37.5, 62.5], [-12.5, 87.5], [237.5, 87.5]];
    let objects = balls(&cell, &at);
    let arm = arm_over_board(&cell, [137.5, -30.0]);
    let image = renderer.render(&objects, Some(&arm), 5);
    let hsv = to_hsv(&image);
    for ball in &objects {
        let color = NamedColor::ALL.into_iter().find(|c| c.rgb() == ball.color).unwrap();
        // The silhouette: pixels whose centre ray meets the ball.
        let c = renderer.pixel_of(&ball.center_mm).unwrap();
        let (mut pixels, mut own, mut other) = (0, 0, 0);
        let (mut sum, mut hue) = ([0f64; 3], [0f64; 2]);
        for y in (c.y as u32 - 60)..(c.y as u32 + 60) {
            for x in (c.x as u32 - 60)..(c.x as u32 + 60) {
                let ray = camera.ray(Point2::new(x as f64, y as f64)).unwrap();
                let to_center = ball.center_mm - ray.origin;
                let miss = (to_center - ray.direction.into_inner() * to_center.dot(&ray.direction)).norm();
                if miss >= cell.ball_radius_mm {
                    continue;
                }
                let v = hsv_at(&hsv, x, y);
                pixels += 1;
                (0..3).for_each(|i| sum[i] += f64::from(v[i]));
                let angle = f64::from(v[0]).to_radians() * 2.0;
                hue = [hue[0] + angle.sin(), hue[1] + angle.cos()];
                for (name, ranges) in &cell.ranges {
                    if in_range(v, ranges) {
                        if name == color.name() {
                            own += 1;
                        } else {
                            other += 1;
                        }
                    }
                }
            }
        }
        let mean = sum.map(|s| s / f64::from(pixels));
        // Hue is circular (red straddles 0 = 180): average it as an angle.
        let mean_hue = (hue[0].atan2(hue[1]).to_degrees() / 2.0).rem_euclid(180.0);
        let own_frac = f64::from(own) / f64::from(pixels);
        let other_frac = f64::from(other) / f64::from(pixels);
        println!(
            "{}: {pixels} px, mean HSV ({:.0}, {:.0}, {:.0}), {:.1} % in own range, {:.2} % in others'",
            color.name(),
            mean_hue,
            mean[1],
            mean[2],
            100.0 * own_frac,
            100.0 * other_frac
        );
        assert!(pixels > 100, "{} ball covers only {pixels} px", color.name());
        let configured = cell.ranges.iter().any(|(n, _)| n == color.name());
        assert!(!configured || own_frac >= 0.9, "{}: {own_frac}", color.name());
        assert!(other_frac <= 0.01, "{}: {other_frac} in other colours' ranges", color.name());
    }
    // Without objects (arm in view) no pixel of table, board, bins or arm is in any colour's range.
    let empty = to_hsv(&renderer.render(&[], Some(&arm), 6));
    let coloured = (0..720)
        .flat_map(|y| (0..1280).map(move |x| (x, y)))
        .filter(|&(x, y)| cell.ranges.iter().any(|(_, r)| in_range(hsv_at(&empty, x, y), r)))
        .count();
    assert_eq!(coloured, 0, "pixels of the empty cell inside some colour range");
}

#[test]
fn frames_are_deterministic_per_seed_and_noise_differs_between_seeds() {
    let cell = cell();
    let renderer = CellRenderer::new(default_cell_camera(&cell.scene.robot_from_board, 640, 480), cell.scene.clone());
    let objects = balls(&cell, &[[50.0, 25.0], [150.0, 50.0]]);
    let arm = arm_over_board(&cell, [100.0, 0.0]);
    let a = renderer.render(&objects, Some(&arm), 11);
    assert_eq!(a, renderer.render(&objects, Some(&arm), 11));
    let b = renderer.render(&objects, Some(&arm), 12);
    let diffs: Vec<i32> = a.bgr.iter().zip(&b.bgr).map(|(&x, &y)| i32::from(x) - i32::from(y)).collect();
    let changed = diffs.iter().filter(|&&d| d != 0).count() as f64 / diffs.len() as f64;
    let rms = (diffs.iter().map(|&d| f64::from(d * d)).sum::<f64>() / diffs.len() as f64).sqrt();
    // Two independent N(0, 2^2) samples differ by sqrt(2) * 2 levels RMS (less where values clip at 0 or 255).
    assert!(changed > 0.6 && (2.2..3.2).contains(&rms), "changed {changed}, RMS difference {rms}");
}

#[test]
fn the_arm_hides_what_is_behind_it() {
    let cell = cell();
    let camera = default_cell_camera(&cell.scene.robot_from_board, 1280, 720);
    let renderer = CellRenderer::new(camera, cell.scene.clone());
    let ball = balls(&cell, &[[112.5, 12.5]]);
    let count_red = |image: &Image| {
        let hsv = to_hsv(image);
        let ranges = &cell.ranges.iter().find(|(n, _)| n == "red").unwrap().1;
        (0..720)
            .flat_map(|y| (0..1280).map(move |x| (x, y)))
            .filter(|&(x, y)| in_range(hsv_at(&hsv, x, y), ranges))
            .count()
    };
    let free = count_red(&renderer.render(&ball, None, 2));
    // The gripper closing on the ball: its fingers and hand cover part of it.
    let p = ball[0].center_mm;
    let joints = Kinematics::default().ik(&Pose::new(p.x, p.y, p.z, 90.0), &Joints::default()).unwrap();
    let grasp = ArmState { joints, gripper_opening_mm: 20.0 };
    let grasped = count_red(&renderer.render(&ball, Some(&grasp), 2));
    println!("red pixels: {free} free, {grasped} in the gripper");
    assert!(free > 300 && (grasped as f64) < 0.8 * free as f64, "free {free}, grasped {grasped}");
}
