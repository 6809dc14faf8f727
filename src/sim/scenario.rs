//! Scenarios for the simulated cell (TOML, docs/architecture.md): objects on the board with their colour, kind and
//! board position, optionally appearing later or pushed along a path; optionally the board lying elsewhere than the
//! config says; and the light the camera sees them under.

use super::board;
use super::footprint::Footprint;
use super::render::{Bin, Illuminant, BASE_HALF_MM};
use crate::config::{Config, ConfigError};
use crate::solids::{Shape, CUBE_MM};
use nalgebra::{Isometry3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{de, Deserialize, Deserializer};
use std::path::Path;

/// A scenario: the objects the simulated cell starts with or gets later.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    #[serde(default)]
    pub objects: Vec<ScenarioObject>,
    /// The light the camera sees the cell under (default neutral; the cell registers in neutral light).
    #[serde(default)]
    pub light: Illuminant,
    /// Where the board truly is, against the config's `[board.robot_from_board]`.
    #[serde(default)]
    pub board_error: Option<BoardError>,
    /// How long after a photo is asked for the simulated camera takes its picture of the cell (s; default 0): a
    /// busy machine keeping the camera thread waiting, so that the scene lies anywhere between asking and arrival.
    #[serde(default)]
    pub camera_lag_s: f64,
    /// How quickly a ball rolling on the board slows down by itself (mm/s^2; default
    /// [`DEFAULT_ROLL_DECEL_MM_S2`]): a push's fingers that stop harder leave it rolling on.
    #[serde(default)]
    pub roll_decel_mm_s2: Option<f64>,
}

/// The longest camera lag a scenario may ask for (s).
pub const MAX_CAMERA_LAG_S: f64 = 1.0;

/// A ball rolling on the simulated board slows down by this much (mm/s^2) unless the scenario says otherwise: a
/// little more than the shipped config lets a push's stroke brake (`cell.push_brake_mm_s2`, 185), so that a pushed
/// ball stops with the fingers. A real board and ball may differ either way (README: measuring it).
pub const DEFAULT_ROLL_DECEL_MM_S2: f64 = 300.0;
/// The range a scenario may set it in (mm/s^2): from a hard ball on glass to one on felt.
pub const ROLL_DECEL_RANGE_MM_S2: (f64, f64) = (10.0, 10000.0);

/// How far the real board is from where the config puts it: a point of the configured board at robot position p
/// truly is at o + t + Rz Ry Rx (p - o), o being the configured board origin (rotations about the robot frame's
/// axes through o, x first). The objects, given in board coordinates, lie on the true board; the camera stays
/// where the config's board puts it.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BoardError {
    /// t (mm, robot frame).
    #[serde(default)]
    pub translation_mm: [f64; 3],
    /// Rotations about the robot's x, y and z axes through the board origin (deg), applied in that order.
    #[serde(default)]
    pub rotation_deg: [f64; 3],
}

/// The largest board error the simulator takes, per axis: a board misplaced on the table by centimetres and a few
/// degrees about the vertical, raised by its thickness or tilted by a warped table, not one somewhere else.
const MAX_SHIFT_MM: [f64; 3] = [50.0, 50.0, 10.0];
const MAX_TURN_DEG: [f64; 3] = [5.0, 5.0, 20.0];

impl BoardError {
    /// The true board pose for a configured one.
    pub fn apply(&self, configured: &Isometry3<f64>) -> Isometry3<f64> {
        let [rx, ry, rz] = self.rotation_deg.map(f64::to_radians);
        let turn = UnitQuaternion::from_rotation_matrix(&Rotation3::from_euler_angles(rx, ry, rz));
        let o = configured.translation.vector;
        let moved = Translation3::from(o + Vector3::from(self.translation_mm)) * turn * Translation3::from(-o);
        moved * configured
    }

    /// The first value that is not finite or beyond the simulator's range, as (key, reason).
    fn check(&self) -> Result<(), (String, String)> {
        let rows = [
            ("translation_mm", "mm", self.translation_mm, MAX_SHIFT_MM),
            ("rotation_deg", "deg", self.rotation_deg, MAX_TURN_DEG),
        ];
        for (key, unit, values, max) in rows {
            for (i, (v, m)) in values.iter().zip(max).enumerate() {
                if !v.is_finite() {
                    return Err((format!("board_error.{key}[{i}]"), format!("{v} is not a finite number")));
                }
                if v.abs() > m {
                    return Err((
                        format!("board_error.{key}[{i}]"),
                        format!(
                            "{v} {unit} is beyond +-{m} {unit} (the simulator models a board misplaced on its table, \
                             not one somewhere else)"
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// What an object is.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// A ball of the config's radius.
    #[default]
    Ball,
    /// A 20 mm cube.
    Cube,
    /// A marker cap: 16 mm across, 20 mm tall.
    Cylinder,
}

impl Kind {
    /// The name used in scenarios and reports.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Ball => "ball",
            Kind::Cube => "cube",
            Kind::Cylinder => "cylinder",
        }
    }
}

/// One object of a scenario; positions in the board frame (mm).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScenarioObject {
    pub color: String,
    #[serde(default)]
    pub kind: Kind,
    #[serde(deserialize_with = "point")]
    pub board_mm: [f64; 2],
    /// Placed on the board this long after the start (s).
    #[serde(default)]
    pub appear_after_s: f64,
    /// Pushed along this polyline (board frame, mm, starting at `board_mm`)...
    #[serde(default, deserialize_with = "points")]
    pub path_mm: Vec<[f64; 2]>,
    /// ...at this speed (mm/s)...
    #[serde(default)]
    pub speed_mm_s: f64,
    /// ...starting this long after the start (s).
    #[serde(default)]
    pub move_after_s: f64,
    /// A cube's edge (mm; default `CUBE_MM`).
    #[serde(default)]
    pub size_mm: Option<f64>,
}

/// The latest a scenario's object may appear or start moving (s): an hour.
pub const MAX_TIME_S: f64 = 3600.0;

/// The fastest a scenario's object may be pushed (mm/s): faster than any hand can follow.
pub const MAX_SPEED_MM_S: f64 = 500.0;
/// A board position as written in a scenario: exactly two numbers (an array of another length is refused, not cut
/// short).
struct Position([f64; 2]);

impl<'de> Deserialize<'de> for Position {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = Vec::<f64>::deserialize(d)?;
        let p = <[f64; 2]>::try_from(v.as_slice())
            .map_err(|_| de::Error::invalid_length(v.len(), &"two numbers, [x, y] in mm"))?;
        Ok(Position(p))
    }
}

fn point<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 2], D::Error> {
    Position::deserialize(d).map(|p| p.0)
}

fn points<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<[f64; 2]>, D::Error> {
    Ok(Vec::<Position>::deserialize(d)?.into_iter().map(|p| p.0).collect())
}

impl ScenarioObject {
    /// Its shape, with the config's ball radius; `id`, its index (cubes lie at assorted angles, as dropped ones do).
    pub fn shape(&self, ball_radius_mm: f64, id: usize) -> Shape {
        match self.kind {
            Kind::Ball => Shape::Ball { radius_mm: ball_radius_mm },
            Kind::Cube => Shape::Cube { size_mm: self.size_mm.unwrap_or(CUBE_MM), yaw_rad: 0.35 * id as f64 },
            Kind::Cylinder => Shape::CYLINDER,
        }
    }

    /// Where the object is on the board at time `t_s`, or None before it appears.
    pub fn board_position_at(&self, t_s: f64) -> Option<[f64; 2]> {
        if t_s < self.appear_after_s {
            return None;
        }
        if self.path_mm.len() < 2 || self.speed_mm_s <= 0.0 || t_s <= self.move_after_s {
            return Some(self.board_mm);
        }
        let mut left = (t_s - self.move_after_s) * self.speed_mm_s;
        for seg in self.path_mm.windows(2) {
            let (a, b) = (seg[0], seg[1]);
            let len = (b[0] - a[0]).hypot(b[1] - a[1]);
            if left <= len {
                let f = if len > 0.0 { left / len } else { 0.0 };
                return Some([a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f]);
            }
            left -= len;
        }
        self.path_mm.last().copied()
    }
}

/// The demo scenario, built into the binary (`scenarios/demo.toml`): the simulated cell's objects when no scenario
/// is named, and what `sorter init` writes.
pub const DEMO: &str = include_str!("../../scenarios/demo.toml");

/// How the built-in demo scenario is named in messages.
pub const DEMO_NAME: &str = "the built-in demo scenario";

impl Scenario {
    /// How quickly a rolling ball slows down on this scenario's board (mm/s^2).
    pub fn roll_decel_mm_s2(&self) -> f64 {
        self.roll_decel_mm_s2.unwrap_or(DEFAULT_ROLL_DECEL_MM_S2)
    }

    /// Where the board truly is in the simulated cell: the config's pose, moved by `board_error` if any.
    pub fn robot_from_board(&self, config: &Config) -> Isometry3<f64> {
        let configured = config.robot_from_board();
        self.board_error.map_or(configured, |e| e.apply(&configured))
    }

    /// Reads and checks a scenario against the config: every colour must be configured, numbers finite, times
    /// 0..=[`MAX_TIME_S`] and speeds 0..=[`MAX_SPEED_MM_S`], and every object where one can lie (see
    /// [`Scenario::check_places`]). Errors name the file, the key and the reason; a file larger than
    /// [`crate::files::MAX_TEXT_BYTES`] is refused before it is read.
    pub fn load(path: &Path, config: &Config) -> Result<Scenario, ConfigError> {
        let text = crate::files::read_text(path).map_err(|e| ConfigError::of_file(path, &e))?;
        Scenario::parse(&text, path, config)
    }

    /// The demo scenario built into the binary ([`DEMO`]), checked against the config as [`Scenario::load`] does.
    pub fn demo(config: &Config) -> Result<Scenario, ConfigError> {
        Scenario::parse(DEMO, Path::new(DEMO_NAME), config)
    }

    /// Parses and checks scenario text as [`Scenario::load`] does; `path` only names it in errors.
    pub fn parse(text: &str, path: &Path, config: &Config) -> Result<Scenario, ConfigError> {
        let err = |key: String, reason: String| ConfigError { file: path.to_owned(), key, reason };
        let scenario: Scenario = serde_path_to_error::deserialize(toml::Deserializer::new(text)).map_err(|e| {
            let key = e.path().to_string();
            err(if key == "." { String::new() } else { key }, e.into_inner().message().to_owned())
        })?;
        if let Some((key, why)) = scenario.light.problem() {
            return Err(err(format!("light.{key}"), why));
        }
        if let Some(e) = &scenario.board_error {
            e.check().map_err(|(key, reason)| err(key, reason))?;
        }
        if !(0.0..=MAX_CAMERA_LAG_S).contains(&scenario.camera_lag_s) {
            let lag = scenario.camera_lag_s;
            return Err(err("camera_lag_s".into(), format!("{lag} s is not within 0..={MAX_CAMERA_LAG_S} s")));
        }
        let (lo, hi) = ROLL_DECEL_RANGE_MM_S2;
        if let Some(a) = scenario.roll_decel_mm_s2.filter(|a| !(lo..=hi).contains(a)) {
            return Err(err("roll_decel_mm_s2".into(), format!("{a} mm/s^2 is not within {lo}..={hi} mm/s^2")));
        }
        for (i, o) in scenario.objects.iter().enumerate() {
            if !config.colors.iter().any(|c| c.name == o.color) {
                let known: Vec<&str> = config.colors.iter().map(|c| c.name.as_str()).collect();
                return Err(err(
                    format!("objects[{i}].color"),
                    format!("colour `{}` is not configured (the config has {})", o.color, known.join(", ")),
                ));
            }
            let numbers = o.board_mm.iter().chain(o.path_mm.iter().flatten());
            if numbers.chain([&o.appear_after_s, &o.speed_mm_s, &o.move_after_s]).any(|v| !v.is_finite()) {
                return Err(err(format!("objects[{i}]"), "has a number that is not finite".into()));
            }
            if o.appear_after_s < 0.0 || o.speed_mm_s < 0.0 || o.move_after_s < 0.0 {
                return Err(err(format!("objects[{i}]"), "times and speeds must not be negative".into()));
            }
            for (key, t) in [("appear_after_s", o.appear_after_s), ("move_after_s", o.move_after_s)] {
                if t > MAX_TIME_S {
                    return Err(err(format!("objects[{i}].{key}"), format!("{t} s is more than {MAX_TIME_S} s")));
                }
            }
            if o.speed_mm_s > MAX_SPEED_MM_S {
                let v = o.speed_mm_s;
                return Err(err(
                    format!("objects[{i}].speed_mm_s"),
                    format!("{v} mm/s is more than {MAX_SPEED_MM_S} mm/s"),
                ));
            }
            if o.path_mm.first().is_some_and(|p| (p[0] - o.board_mm[0]).hypot(p[1] - o.board_mm[1]) > 1.0) {
                return Err(err(format!("objects[{i}].path_mm"), "must start at the object's board_mm".into()));
            }
            if o.path_mm.is_empty() && o.speed_mm_s > 0.0 {
                return Err(err(format!("objects[{i}].speed_mm_s"), "a speed needs a path_mm to move along".into()));
            }
            if let Some(size) = o.size_mm {
                if o.kind != Kind::Cube || !(size.is_finite() && (5.0..=80.0).contains(&size)) {
                    return Err(err(
                        format!("objects[{i}].size_mm"),
                        format!("{size}: only a cube has a size, 5..80 mm"),
                    ));
                }
            }
            if !o.path_mm.is_empty() && o.speed_mm_s == 0.0 {
                return Err(err(format!("objects[{i}].speed_mm_s"), "a path needs a speed above 0".into()));
            }
            if o.path_mm.len() == 1 {
                return Err(err(format!("objects[{i}].path_mm"), "a path needs at least two points".into()));
            }
        }
        scenario.check_places(config).map_err(|(key, reason)| err(key, reason))?;
        Ok(scenario)
    }

    /// Where the objects are, as the simulator could not show it otherwise: each lies wholly on the board (its
    /// white border included) at its position and along its path, not under the arm's base, not in a bin, and not
    /// overlapping another object (at their positions, whenever each appears; a pushed one all along its path
    /// against those that are not pushed). The first object that breaks a rule, as (key, reason).
    pub fn check_places(&self, config: &Config) -> Result<(), (String, String)> {
        // The board where it truly lies (moved by `board_error`, if any).
        let robot_from_board = self.robot_from_board(config);
        let (lo, hi) = board(config).outline();
        let on_table = |p: [f64; 2]| (robot_from_board * Point3::new(p[0], p[1], 0.0)).xy();
        let base = Footprint::Square { center: Point2::origin(), half_mm: BASE_HALF_MM, yaw_rad: 0.0 };
        let bins: Vec<(&String, Footprint)> = config
            .bins
            .iter()
            .map(|(name, b)| {
                let bin = Bin::under_drop_point(&Point3::from(b.position_mm));
                (name, Footprint::Disc { center: bin.center_mm, radius_mm: bin.radius_mm })
            })
            .collect();
        let name = |i: usize| {
            let o = &self.objects[i];
            format!("objects[{i}] (a {} {} at [{}, {}] mm)", o.color, o.kind.name(), o.board_mm[0], o.board_mm[1])
        };
        let footprints: Vec<Footprint> = (0..self.objects.len())
            .map(|i| {
                let o = &self.objects[i];
                Footprint::of(&o.shape(config.objects.ball_radius_mm, i), on_table(o.board_mm))
            })
            .collect();
        for (i, o) in self.objects.iter().enumerate() {
            let key = format!("objects[{i}].board_mm");
            // Every place it takes: where it starts, and every millimetre of its path.
            let mut places = vec![(false, o.board_mm)];
            for w in o.path_mm.windows(2) {
                let steps = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]).ceil().max(1.0) as usize;
                places.extend((1..=steps).map(|k| {
                    let f = k as f64 / steps as f64;
                    (true, [w[0][0] + (w[1][0] - w[0][0]) * f, w[0][1] + (w[1][1] - w[0][1]) * f])
                }));
            }
            for (pushed, p) in places {
                let here = footprints[i].at(on_table(p));
                let at = if pushed { format!(" pushed to [{:.1}, {:.1}] mm", p[0], p[1]) } else { String::new() };
                let beyond = here.outside_mm(&robot_from_board, lo, hi);
                if beyond > 1e-6 {
                    return Err((
                        key,
                        format!(
                            "{}{at} lies off the board by {beyond:.1} mm (the board with its white border spans \
                             x {}..{} and y {}..{} mm)",
                            name(i),
                            lo.x,
                            hi.x,
                            lo.y,
                            hi.y
                        ),
                    ));
                }
                if here.overlaps(&base) {
                    let r = on_table(p);
                    return Err((
                        key,
                        format!(
                            "{}{at} lies under the arm's base (at ({:.1}, {:.1}) mm in the robot frame; the base is a \
                             {:.0} mm square around the origin)",
                            name(i),
                            r.x,
                            r.y,
                            2.0 * BASE_HALF_MM
                        ),
                    ));
                }
                if let Some((bin, _)) = bins.iter().find(|(_, b)| here.overlaps(b)) {
                    return Err((key, format!("{}{at} lies in bin `{bin}`", name(i))));
                }
                let others =
                    (0..self.objects.len()).filter(|&j| j != i && (!pushed || self.objects[j].path_mm.is_empty()));
                if let Some(j) = others.into_iter().find(|&j| here.overlaps(&footprints[j])) {
                    return Err((key, format!("{}{at} overlaps {}: objects cannot overlap", name(i), name(j))));
                }
            }
        }
        Ok(())
    }
}
