//! Measuring where the board is with the arm itself, so that no ruler is needed.
//!
//! Hand-eye calibration ([`calibrate`]): the camera is fixed and sees the arm, so the arm holds a marker it knows
//! (a ball of a configured colour closed in the gripper) and shows it to the camera in a planned set of poses
//! ([`poses`]); each photo's marker centre (the silhouette cone's axis, [`crate::vision::localize::sphere_sight`])
//! and each pose's forward kinematics give the camera's pose in the robot frame ([`solve`]), and with the camera's
//! registration to the board, the board's: robot_from_board = robot_from_camera x camera_from_board.
//!
//! Touch-off ([`touch_off`]), for a cell where the camera cannot see the gripper well: with torque off, a person
//! guides the fingertips to the board's corners and the joints are read at each; a rigid fit gives the board's pose.
//!
//! The person at the cell is an [`Operator`]: a terminal on a real cell ([`Terminal`]), the simulator's own hands in
//! the simulated cell.

pub mod poses;
pub mod solve;

use crate::arm::Arm;
use crate::camera::FrameSource;
use crate::cell::plan::Planner;
use crate::cell::tuning::{AGREE_DEG, AGREE_MM};
use crate::config::{Config, RigidConfig};
use crate::dynamixel::Transport;
use crate::files;
use crate::kinematics::{Joints, Pose};
use crate::projection::{Camera, Intrinsics};
use crate::trajectory::Setpoint;
use crate::vision::board::Pattern;
use crate::vision::detect::{board_rectangle_mm, Detector};
use crate::vision::localize::sphere_sight;
use crate::vision::registration;
use crate::vision::storage::{self, ExtrinsicsFile};
use anyhow::{Context, Result};
use indicatif::ProgressBar;
use nalgebra::{Isometry3, Matrix4, Point2, Point3, Vector3};
use opencv::imgproc;
use serde::Serialize;
use solve::{Limits, Sighting};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// A measurement that cannot be made or cannot be trusted, with the reason in words: the marker, the cell or the
/// operator's answer must change, not the program (exit status 2).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refused(pub String);

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Refused {}

/// The person at the cell: told what happens, asked to confirm, and the hands that place the marker or guide the
/// limp arm.
pub trait Operator {
    /// One line for the person (progress, instructions).
    fn say(&mut self, line: &str);
    /// How far a long unattended stretch has come: `done` of `of` steps (the marker's poses). Nothing by default.
    fn progress(&mut self, _done: usize, _of: usize) {}
    /// Asks to go on; false stops.
    fn confirm(&mut self, question: &str) -> Result<bool>;
    /// Puts the marker between the open fingers and says when it is there.
    fn offer_marker(&mut self, color: &str) -> Result<()>;
    /// Takes the marker back from the fingers before they open.
    fn take_marker(&mut self) -> Result<()>;
    /// Guides the limp arm's fingertips to a board corner (`name`, at `board_mm` in the board frame) and says when
    /// they touch it; false skips the corner.
    fn touch(&mut self, name: &str, board_mm: Point3<f64>) -> Result<bool>;
}

/// The operator at a terminal: lines on stderr, answers on stdin, and a progress bar with the time left while the
/// arm shows the marker (drawn only when stderr is a terminal).
#[derive(Default)]
pub struct Terminal {
    bar: Option<ProgressBar>,
}

impl Terminal {
    fn answer(&mut self, prompt: &str) -> Result<String> {
        eprint!("{prompt} ");
        let mut line = String::new();
        let read = std::io::stdin().lock().read_line(&mut line).context("reading the answer from the terminal")?;
        if read == 0 {
            return Err(Refused(format!("no answer to \"{prompt}\": standard input is closed")).into());
        }
        Ok(line.trim().to_lowercase())
    }
}

impl Operator for Terminal {
    fn say(&mut self, line: &str) {
        match &self.bar {
            Some(bar) => bar.println(line),
            None => eprintln!("{line}"),
        }
    }

    fn progress(&mut self, done: usize, of: usize) {
        let bar = self.bar.get_or_insert_with(|| crate::progress::bar("marker poses", of));
        bar.set_position(done as u64);
        if done >= of {
            bar.finish_and_clear();
            self.bar = None;
        }
    }

    fn confirm(&mut self, question: &str) -> Result<bool> {
        Ok(matches!(self.answer(&format!("{question} [y/N]"))?.as_str(), "y" | "yes"))
    }

    fn offer_marker(&mut self, color: &str) -> Result<()> {
        self.answer(&format!("Put the {color} marker ball between the open fingers, hold it there and press Enter:"))?;
        Ok(())
    }

    fn take_marker(&mut self) -> Result<()> {
        self.answer("Hold the marker ball: the gripper opens when you press Enter:")?;
        Ok(())
    }

    fn touch(&mut self, name: &str, board_mm: Point3<f64>) -> Result<bool> {
        let a = self.answer(&format!(
            "Guide the fingertips onto {name} (board ({:.0}, {:.0}) mm) and press Enter (s to skip it):",
            board_mm.x, board_mm.y
        ))?;
        Ok(a != "s")
    }
}

/// Mean and largest of a residual.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Stats {
    pub mean: f64,
    pub max: f64,
}

impl Stats {
    fn of(values: impl Iterator<Item = f64> + Clone) -> Stats {
        let n = values.clone().count().max(1) as f64;
        Stats { mean: values.clone().sum::<f64>() / n, max: values.fold(0.0, f64::max) }
    }
}

/// One pose of the marker, or one touched corner.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PoseRecord {
    pub pose: usize,
    pub joints_deg: [f64; 4],
    /// The grasp point (marker poses) or the fingertips (touch-off), robot frame (mm).
    pub robot_mm: [f64; 3],
    /// Marker poses: the hand's pitch, and where the marker's centre was seen (px), if it was.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pitch_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub marker_px: Option<[f64; 2]>,
    /// Touch-off: the corner's name and its board coordinates (mm).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub corner: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub board_mm: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub residual_px: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub residual_mm: Option<f64>,
    /// Set aside as an outlier, or not seen: why.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// What was measured (`sorter handeye --json`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct HandEye {
    /// "marker" (hand-eye calibration) or "touch" (touch-off).
    pub method: &'static str,
    pub robot_from_board: RigidConfig,
    /// The camera's centre in the robot frame (mm); touch-off knows it only through a registration.
    pub camera_in_robot_mm: Option<[f64; 3]>,
    pub residuals_mm: Stats,
    /// Marker poses only.
    pub residuals_px: Option<Stats>,
    pub poses: Vec<PoseRecord>,
    /// The marker's centre in the tool frame (x along the hand), as fitted (mm).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub marker_offset_mm: Option<[f64; 3]>,
    /// The fit's predicted one-sigma uncertainty of the board's pose (mm, deg).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub board_sigma_mm: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub board_sigma_deg: Option<f64>,
    /// The registration used: "photo" (made now, the arm parked) or "file" (the stored one), and its error (px).
    pub registration: Option<String>,
    pub registration_px: Option<f64>,
    /// Time the arm spent showing the marker or being guided (s), and the whole command (s).
    pub arm_time_s: f64,
    pub elapsed_s: f64,
    /// The results as transforms, for writing them.
    #[serde(skip)]
    pub board: Isometry3<f64>,
    #[serde(skip)]
    pub extrinsics: Option<ExtrinsicsFile>,
}

/// Stores a measurement: the board's pose into the config file `config_path` (its comments and layout kept) and,
/// if the camera's pose is known, the registration with `robot_from_camera` into `camera.extrinsics`; each file
/// written atomically, and nothing written unless both are ready. The files written.
pub fn write(config_path: &Path, config: &Config, measured: &HandEye) -> Result<Vec<PathBuf>> {
    let text = files::read_text(config_path)?;
    let updated = Config::with_board_pose(&text, config_path, &measured.board)?;
    let mut written = Vec::new();
    if let Some(e) = &measured.extrinsics {
        storage::save_extrinsics(&config.camera.extrinsics, e)?;
        written.push(config.camera.extrinsics.clone());
    }
    storage::write_file_atomically(config_path, updated.as_bytes())?;
    written.push(config_path.to_path_buf());
    Ok(written)
}

/// The gripper may take this long to close on the marker or open (s).
const GRIP_S: f64 = 1.0;
/// The arm counts as at rest within this of its goal (rad: two encoder counts), waiting at most `SETTLE_S`.
const SETTLE_RAD: f64 = 2.0 * std::f64::consts::TAU / 4096.0;
const SETTLE_S: f64 = 1.0;
/// The marker is searched this many expected radii, plus a margin for a first guess off by the board's error (px),
/// around where it is expected.
const WINDOW_RADII: f64 = 3.0;
const WINDOW_MARGIN_PX: f64 = 90.0;
/// A ball whose size puts it farther or nearer than this ratio of the expected distance is another ball.
const DISTANCE_RATIO: (f64, f64) = (0.75, 1.33);
/// Every setpoint of a move with the marker keeps the grasp point this high above the table (mm); a move that would
/// not goes by way of a point this much higher than where it starts.
const MARKER_CLEARANCE_MM: f64 = 40.0;
const VIA_RISE_MM: f64 = 80.0;
/// Poses shown with the marker never seen before the calibration gives up (a wrong colour range, no ball held).
const GIVE_UP_UNSEEN: usize = 4;
/// The solver's limits besides the config's residuals: sightings needed, outliers, the marker's offset, and how
/// uncertain the board may be left (one sigma, at a detection noise of at least `NOISE_PX`).
const MIN_SIGHTINGS: usize = 10;
const MAX_OFFSET_MM: f64 = 12.0;
const NOISE_PX: f64 = 0.25;
const BOARD_SIGMA_MM: f64 = 0.4;
const BOARD_SIGMA_DEG: f64 = 0.06;
const OFFSET_SIGMA_MM: f64 = 0.5;

/// What hand-eye calibration starts from.
pub struct Setup<'a> {
    pub config: &'a Config,
    pub intrinsics: Intrinsics,
    /// The registration stored in `camera.extrinsics`, used when the parked photo does not show the whole board.
    pub stored: Option<ExtrinsicsFile>,
    /// Marker poses (the config's `handeye.poses` unless given).
    pub poses: usize,
    pub stop: &'a AtomicBool,
}

/// A checked joint move to `to` (nothing is sent if any setpoint breaks a limit); with the marker held, one that
/// keeps it at least `MARKER_CLEARANCE_MM` above the table, by way of a point above where it starts, or the park
/// pose, if the direct move would dip lower. The time it took (s).
fn go<T: Transport>(arm: &mut Arm<T>, planner: &Planner, to: Joints, holding: bool, stop: &AtomicBool) -> Result<f64> {
    let plan = |here| -> Result<Vec<Vec<Setpoint>>> {
        if holding {
            clear_path(planner, here, to)
        } else {
            Ok(vec![planner.joint_move(here, to).map_err(|e| Refused(format!("a planned move is refused: {e}")))?])
        }
    };
    Ok(arm.go(to, plan, stop)?.iter().map(|r| r.duration_s).sum())
}

/// The lowest the grasp point goes along setpoints (mm).
fn lowest_mm(planner: &Planner, setpoints: &[Setpoint]) -> f64 {
    setpoints.iter().map(|s| planner.grasp_point(&s.joints).z).fold(f64::INFINITY, f64::min)
}

/// Checked moves from `from` to `to` that keep the marker `MARKER_CLEARANCE_MM` above the table: direct, or by way
/// of points `VIA_RISE_MM` above where it ends or starts, or of the park pose.
fn clear_path(planner: &Planner, from: Joints, to: Joints) -> Result<Vec<Vec<Setpoint>>> {
    let kin = planner.kinematics();
    let above = |q: Joints| {
        let p = kin.fk(&q);
        kin.ik(&Pose { position_mm: p.position_mm + Vector3::z() * VIA_RISE_MM, ..p }, &q).ok()
    };
    let (over_from, over_to) = (above(from), above(to));
    let routes: [Vec<Option<Joints>>; 4] =
        [vec![], vec![over_to], vec![over_from, over_to], vec![Some(planner.park()), over_to]];
    let mut lowest = f64::NAN;
    for route in routes {
        let Some(vias) = route.into_iter().collect::<Option<Vec<Joints>>>() else { continue };
        let stops: Vec<Joints> = std::iter::once(from).chain(vias).chain(std::iter::once(to)).collect();
        let Ok(legs) = stops.windows(2).map(|w| planner.joint_move(w[0], w[1])).collect::<Result<Vec<_>, _>>() else {
            continue;
        };
        let low = legs.iter().map(|l| lowest_mm(planner, l)).fold(f64::INFINITY, f64::min);
        if low >= MARKER_CLEARANCE_MM {
            return Ok(legs);
        }
        lowest = lowest.max(low);
    }
    Err(Refused(format!(
        "no checked move to the next pose keeps the marker {MARKER_CLEARANCE_MM} mm above the table (the best dips to \
         {lowest:.0} mm)"
    ))
    .into())
}

fn pattern(config: &Config) -> Pattern {
    let [cols, rows] = config.board.inner_corners;
    Pattern { cols, rows, square_mm: config.board.square_mm }
}

/// The camera's registration to the board: the stored one if the photo now (the arm parked) agrees with it within
/// the start-up check's tolerances (it was made on the empty board; objects on the board now hide and shade some of
/// its corners), else the one from the photo (the camera or the board has moved), else, if the board is not in full
/// view, the stored one. Its source.
fn registration(
    setup: &Setup<'_>,
    photo: &opencv::core::Mat,
    log: &mut dyn Operator,
) -> Result<(ExtrinsicsFile, &'static str)> {
    let config = setup.config;
    let mut gray = opencv::core::Mat::default();
    imgproc::cvt_color(photo, &mut gray, imgproc::COLOR_BGR2GRAY, 0)?;
    let hint = Point3::from(config.camera.position_hint_mm);
    let fresh = registration::register(&gray, &setup.intrinsics, &pattern(config), &config.robot_from_board(), &hint);
    let stored = setup.stored.as_ref().map(|e| ExtrinsicsFile { robot_from_camera: None, ..e.clone() });
    match (fresh, stored) {
        (Ok(reg), stored) => {
            // The white reference stays the registration's: it was measured on the empty board.
            let now = ExtrinsicsFile {
                camera_from_board: reg.camera_from_board,
                reprojection_error: reg.rms_px,
                board_light: stored.as_ref().and_then(|e| e.board_light.clone()),
                robot_from_camera: None,
            };
            if let Some(stored) = stored {
                let d = stored.camera_from_board.inverse() * now.camera_from_board;
                let (mm, deg) = (d.translation.vector.norm(), d.rotation.angle().to_degrees());
                if mm <= AGREE_MM && deg <= AGREE_DEG {
                    log.say(&format!(
                        "the stored registration agrees with the photo ({mm:.1} mm, {deg:.2} deg): using it"
                    ));
                    return Ok((stored, "file"));
                }
                log.say(&format!(
                    "the photo differs from the stored registration by {mm:.1} mm and {deg:.2} deg: using the photo's"
                ));
            }
            Ok((now, "photo"))
        }
        (Err(e), Some(stored)) => {
            log.say(&format!("note: the board is not fully in view ({e:#}): using the stored registration"));
            Ok((stored, "file"))
        }
        (Err(e), None) => Err(Refused(format!(
            "the board is not visible to register the camera ({e:#}), and there is no stored registration ({})",
            config.camera.extrinsics.display()
        ))
        .into()),
    }
}

/// Hand-eye calibration on `arm` and `camera`, with `operator` placing the marker: park and register, take the
/// marker, show it in the planned poses (a progress line each), solve, give the marker back, park. A result that
/// cannot be trusted is [`Refused`] saying why, and so is a marker never seen or a pose that cannot be
/// reached.
pub fn calibrate<T: Transport>(
    arm: &mut Arm<T>,
    camera: &mut dyn FrameSource,
    setup: &Setup<'_>,
    operator: &mut dyn Operator,
) -> Result<HandEye> {
    let started = Instant::now();
    let config = setup.config;
    let planner = Planner::new(config);
    let color = config.marker_color().to_string();
    arm.prepare()?;
    arm.grip(true, Duration::from_secs_f64(GRIP_S), setup.stop)?;
    go(arm, &planner, planner.park(), false, setup.stop)?;
    let photo = camera.grab().with_context(|| format!("photographing with {}", camera.describe()))?;
    let (registered, source) = registration(setup, &photo, operator)?;
    // The first guess of the camera: the registration with the config's board pose.
    let guess = Camera {
        intrinsics: setup.intrinsics,
        camera_from_world: registered.camera_from_board * config.robot_from_board().inverse(),
    };
    let (board_min_mm, board_max_mm) = board_rectangle_mm(config, 0.0);
    let scene = poses::Scene {
        kinematics: config.kinematics(),
        camera: guess,
        board_min_mm,
        board_max_mm,
        marker_radius_mm: config.objects.ball_radius_mm,
    };
    let park = planner.park();
    let planned = poses::spread(&poses::candidates(&scene, &park), setup.poses, &park);
    if planned.len() < setup.poses {
        return Err(Refused(format!(
            "only {} poses found where the camera can see the marker between the fingers ({} asked for): is the \
             camera where the registration says, and does it see the space above the board?",
            planned.len(),
            setup.poses
        ))
        .into());
    }
    operator.offer_marker(&color)?;
    let (closed_at, settled) = arm.grip(false, Duration::from_secs_f64(GRIP_S), setup.stop)?;
    let current = arm.read_state()?.gripper_current_ma;
    if !arm.spec().holds(closed_at, settled, current, config.cell.holding_margin_deg) {
        operator.take_marker()?;
        arm.grip(true, Duration::from_secs_f64(GRIP_S), setup.stop)?;
        return Err(Refused(format!(
            "the gripper closed on nothing (at {closed_at:.1} deg, {current:.0} mA): put the {color} ball between the \
             fingers"
        ))
        .into());
    }
    operator.say(&format!("holding the {color} marker; showing it to the camera in {} poses", planned.len()));
    let shown = show(arm, camera, setup, &planner, &planned, &color, operator);
    // Whatever happened, the marker goes back to the person and the arm to its park.
    let arm_time_s = shown.as_ref().map_or(0.0, |s| s.1);
    let back = operator
        .take_marker()
        .and_then(|()| arm.grip(true, Duration::from_secs_f64(GRIP_S), setup.stop).map_err(Into::into))
        .and_then(|_| go(arm, &planner, park, false, setup.stop));
    let (mut records, _, sightings) = shown?;
    back?;
    let limits = Limits {
        min_sightings: MIN_SIGHTINGS,
        mean_px: config.handeye.max_residual_px / 2.0,
        max_px: config.handeye.max_residual_px,
        mean_mm: config.handeye.max_residual_mm / 2.0,
        max_mm: config.handeye.max_residual_mm,
        outlier_px: 2.0 * config.handeye.max_residual_px,
        max_offset_mm: MAX_OFFSET_MM,
        noise_px: NOISE_PX,
        board_sigma_mm: BOARD_SIGMA_MM,
        board_sigma_deg: BOARD_SIGMA_DEG,
        offset_sigma_mm: OFFSET_SIGMA_MM,
    };
    let seen: Vec<Sighting> = sightings.iter().map(|(_, s)| *s).collect();
    let solution = solve::solve(&setup.intrinsics, &seen, &registered.camera_from_board, &limits)
        .map_err(|r| Refused(format!("hand-eye calibration refused: {r}")))?;
    for ((k, _), r) in sightings.iter().zip(&solution.residuals) {
        let record = &mut records[*k];
        (record.residual_px, record.residual_mm) = (Some(r.px), Some(r.mm));
        if r.outlier {
            record.note = Some(format!("set aside as an outlier ({:.1} px from the fit)", r.px));
        }
    }
    let used = || solution.residuals.iter().filter(|r| !r.outlier);
    let robot_from_camera = solution.camera_from_robot.inverse();
    let centre = robot_from_camera * Point3::origin();
    Ok(HandEye {
        method: "marker",
        robot_from_board: (&solution.robot_from_board).into(),
        camera_in_robot_mm: Some(centre.coords.into()),
        residuals_mm: Stats::of(used().map(|r| r.mm)),
        residuals_px: Some(Stats::of(used().map(|r| r.px))),
        poses: records,
        marker_offset_mm: Some(solution.offset_mm.into()),
        board_sigma_mm: Some(solution.uncertainty.board_mm),
        board_sigma_deg: Some(solution.uncertainty.board_deg),
        registration: Some(source.into()),
        registration_px: Some(registered.reprojection_error),
        arm_time_s,
        elapsed_s: started.elapsed().as_secs_f64(),
        board: solution.robot_from_board,
        extrinsics: Some(ExtrinsicsFile { robot_from_camera: Some(robot_from_camera), ..registered }),
    })
}

/// What showing the marker gave: a record per pose, the arm's time (s), and the sightings with their pose index.
type Shown = (Vec<PoseRecord>, f64, Vec<(usize, Sighting)>);

/// Moves the held marker through `planned`, photographing it at rest in each.
fn show<T: Transport>(
    arm: &mut Arm<T>,
    camera: &mut dyn FrameSource,
    setup: &Setup<'_>,
    planner: &Planner,
    planned: &[poses::MarkerPose],
    color: &str,
    operator: &mut dyn Operator,
) -> Result<Shown> {
    let config = setup.config;
    let kin = config.kinematics();
    let detector = Detector::new(config, None, false);
    let t0 = Instant::now();
    let (mut records, mut sightings) = (Vec::new(), Vec::new());
    for (k, pose) in planned.iter().enumerate() {
        operator.progress(k, planned.len());
        go(arm, planner, pose.joints, true, setup.stop)
            .with_context(|| format!("pose {} of {}", k + 1, planned.len()))?;
        arm.settle(&pose.joints, SETTLE_RAD, Duration::from_secs_f64(SETTLE_S))?;
        let photo = camera.grab().with_context(|| format!("photographing with {}", camera.describe()))?;
        let joints = arm.read_state()?.joints;
        let tool = kin.tool_transform(&joints);
        let robot_from_tool = isometry(&tool);
        let grasp = robot_from_tool * Point3::origin();
        let mut record = PoseRecord {
            pose: k + 1,
            joints_deg: joints.to_deg(),
            robot_mm: grasp.coords.into(),
            pitch_deg: Some(pose.pitch_deg),
            ..PoseRecord::default()
        };
        match find_marker(&detector, &photo, color, pose, &setup.intrinsics, config.objects.ball_radius_mm)? {
            Ok(pixel) => {
                operator.say(&format!(
                    "pose {}/{}: hand at ({:.0}, {:.0}, {:.0}) mm, pitch {:.0}: marker at ({:.1}, {:.1}) px",
                    k + 1,
                    planned.len(),
                    grasp.x,
                    grasp.y,
                    grasp.z,
                    pose.pitch_deg,
                    pixel.x,
                    pixel.y
                ));
                record.marker_px = Some([pixel.x, pixel.y]);
                sightings.push((k, Sighting { robot_from_tool, pixel }));
            }
            Err(why) => {
                operator.say(&format!("pose {}/{}: marker not seen: {why}", k + 1, planned.len()));
                record.note = Some(format!("not seen: {why}"));
            }
        }
        records.push(record);
        // Not once in the first poses: the colour's range or the ball is wrong, and the rest would not show it either.
        if sightings.is_empty() && (records.len() == GIVE_UP_UNSEEN || records.len() == planned.len()) {
            return Err(Refused(format!(
                "the {color} marker was not seen in any of the first {} photos: check marker_color's HSV range and \
                 that the ball is between the fingers",
                records.len()
            ))
            .into());
        }
    }
    operator.progress(planned.len(), planned.len());
    Ok((records, t0.elapsed().as_secs_f64(), sightings))
}

/// The pixel of the marker's centre in `photo`, searched around where `pose` expects it; or why it is not there.
fn find_marker(
    detector: &Detector,
    photo: &opencv::core::Mat,
    color: &str,
    pose: &poses::MarkerPose,
    intrinsics: &Intrinsics,
    radius_mm: f64,
) -> Result<Result<Point2<f64>, String>> {
    let r = pose.expected_radius_px;
    let window = WINDOW_RADII * r + WINDOW_MARGIN_PX;
    let found = detector.spheres(photo, color, Some((pose.expected_px, window)), (0.7 * r, 1.4 * r))?;
    let mut why = format!(
        "no {color} circle of about {r:.0} px within {window:.0} px of ({:.0}, {:.0})",
        pose.expected_px.x, pose.expected_px.y
    );
    for sphere in found {
        let Ok((axis, sin_a)) = sphere_sight(intrinsics, &sphere.edge_px) else { continue };
        let distance = radius_mm / sin_a.max(1e-9);
        let expected = radius_mm / (r / (0.5 * (intrinsics.fx + intrinsics.fy))).atan().sin();
        let ratio = distance / expected;
        if !(DISTANCE_RATIO.0..=DISTANCE_RATIO.1).contains(&ratio) {
            why = format!("the {color} circle found is {ratio:.2} times as far as the marker should be: another ball");
            continue;
        }
        let pixel = intrinsics.project(&Point3::from(axis.into_inner())).map_err(|e| anyhow::anyhow!("{e}"))?;
        return Ok(Ok(pixel));
    }
    Ok(Err(why))
}

/// A 4x4 rigid transform as an isometry.
fn isometry(m: &Matrix4<f64>) -> Isometry3<f64> {
    let r = nalgebra::Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    Isometry3::from_parts(Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]).into(), r.into())
}

/// The board corners touched off: the four outermost inner corners (where squares meet, so a fingertip finds
/// them), named for the person.
pub fn corners(pattern: &Pattern) -> Vec<(String, Point3<f64>)> {
    let (x, y) = (f64::from(pattern.cols - 1) * pattern.square_mm, f64::from(pattern.rows - 1) * pattern.square_mm);
    [
        ("the origin corner", 0.0, 0.0),
        ("the corner along x", x, 0.0),
        ("the far corner", x, y),
        ("the corner along y", 0.0, y),
    ]
    .into_iter()
    .map(|(name, bx, by)| (name.to_string(), Point3::new(bx, by, 0.0)))
    .collect()
}

/// Touch-off on `arm`: asks first, turns torque off (the arm hangs limp), has the person guide the fingertips to
/// the board's corners and reads the joints at each, turns torque back on where the arm is, parks, and fits the
/// board's pose. With a registration (`stored`), the camera's pose follows from it.
pub fn touch_off<T: Transport>(
    arm: &mut Arm<T>,
    config: &Config,
    stored: Option<&ExtrinsicsFile>,
    operator: &mut dyn Operator,
    stop: &AtomicBool,
) -> Result<HandEye> {
    let started = Instant::now();
    let planner = Planner::new(config);
    let kin = config.kinematics();
    arm.prepare()?;
    arm.grip(false, Duration::from_secs_f64(GRIP_S), stop)?;
    if !operator.confirm("Torque goes off now: the arm will hang limp and may drop. Hold it, then go on?")? {
        return Err(Refused("touch-off stopped before torque went off".into()).into());
    }
    arm.torque(false)?;
    let t0 = Instant::now();
    let mut records = Vec::new();
    let (mut board_points, mut robot_points) = (Vec::new(), Vec::new());
    let touched = (|| -> Result<()> {
        for (k, (name, corner)) in corners(&pattern(config)).into_iter().enumerate() {
            if !operator.touch(&name, corner)? {
                operator.say(&format!("corner {}: {name} skipped", k + 1));
                continue;
            }
            let joints = arm.read_state()?.joints;
            let tool = kin.tool_transform(&joints);
            let tip = isometry(&tool) * Point3::new(config.handeye.touch_tip_mm, 0.0, 0.0);
            operator.say(&format!("corner {}: {name} at ({:.1}, {:.1}, {:.1}) mm", k + 1, tip.x, tip.y, tip.z));
            records.push(PoseRecord {
                pose: k + 1,
                joints_deg: joints.to_deg(),
                robot_mm: tip.coords.into(),
                corner: Some(name),
                board_mm: Some([corner.x, corner.y]),
                ..PoseRecord::default()
            });
            board_points.push(corner);
            robot_points.push(tip);
        }
        Ok(())
    })();
    let arm_time_s = t0.elapsed().as_secs_f64();
    operator.say("torque comes back on where the arm is");
    arm.hold()?;
    arm.torque(true)?;
    touched?;
    go(arm, &planner, planner.park(), false, stop)?;
    let fit = solve::fit_rigid(&board_points, &robot_points).map_err(|e| Refused(format!("touch-off refused: {e}")))?;
    // The board's z points into the table: a fit with it pointing up had the corners in the wrong places.
    if (fit.robot_from_board.rotation * Vector3::z()).z > 0.0 {
        return Err(Refused(
            "touch-off refused: the corners give a board face down; were they touched in the order named?".into(),
        )
        .into());
    }
    let worst = fit.residuals_mm.iter().copied().fold(0.0, f64::max);
    if worst > config.handeye.touch_max_residual_mm {
        return Err(Refused(format!(
            "touch-off refused: a corner is {worst:.1} mm from the fitted board (at most {} mm): touch them again",
            config.handeye.touch_max_residual_mm
        ))
        .into());
    }
    for (r, e) in records.iter_mut().zip(&fit.residuals_mm) {
        r.residual_mm = Some(*e);
    }
    let extrinsics = stored.map(|e| ExtrinsicsFile {
        robot_from_camera: Some(fit.robot_from_board * e.camera_from_board.inverse()),
        ..e.clone()
    });
    let camera_in_robot_mm =
        extrinsics.as_ref().and_then(|e| e.robot_from_camera).map(|m| (m * Point3::origin()).coords.into());
    Ok(HandEye {
        method: "touch",
        robot_from_board: (&fit.robot_from_board).into(),
        camera_in_robot_mm,
        residuals_mm: Stats::of(fit.residuals_mm.iter().copied()),
        residuals_px: None,
        poses: records,
        marker_offset_mm: None,
        board_sigma_mm: None,
        board_sigma_deg: None,
        registration: stored.map(|_| "file".into()),
        registration_px: stored.map(|e| e.reprojection_error),
        arm_time_s,
        elapsed_s: started.elapsed().as_secs_f64(),
        board: fit.robot_from_board,
        extrinsics,
    })
}
