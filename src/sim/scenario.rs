//! Scenarios for the simulated cell (TOML, docs/architecture.md): objects on the board with their colour, kind and
//! board position, optionally appearing later or pushed along a path; optionally the board lying elsewhere than the
//! config says; and the light the camera sees them under.

use super::render::Illuminant;
use crate::config::{Config, ConfigError};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;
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
}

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
    pub board_mm: [f64; 2],
    /// Placed on the board this long after the start (s).
    #[serde(default)]
    pub appear_after_s: f64,
    /// Pushed along this polyline (board frame, mm, starting at `board_mm`)...
    #[serde(default)]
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

/// The scenarios' cube: 20 mm.
pub const CUBE_MM: f64 = 20.0;

impl ScenarioObject {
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

impl Scenario {
    /// Where the board truly is in the simulated cell: the config's pose, moved by `board_error` if any.
    pub fn robot_from_board(&self, config: &Config) -> Isometry3<f64> {
        let configured = config.robot_from_board();
        self.board_error.map_or(configured, |e| e.apply(&configured))
    }

    /// Reads and checks a scenario against the config: every colour must be configured, numbers finite, times
    /// and speeds not negative. Errors name the file, the key and the reason.
    pub fn load(path: &Path, config: &Config) -> Result<Scenario, ConfigError> {
        let err = |key: String, reason: String| ConfigError { file: path.to_owned(), key, reason };
        let text = std::fs::read_to_string(path).map_err(|e| err(String::new(), format!("cannot read: {e}")))?;
        let scenario: Scenario = serde_path_to_error::deserialize(toml::Deserializer::new(&text)).map_err(|e| {
            let key = e.path().to_string();
            err(if key == "." { String::new() } else { key }, e.into_inner().message().to_owned())
        })?;
        if let Some((key, why)) = scenario.light.problem() {
            return Err(err(format!("light.{key}"), why));
        }
        if let Some(e) = &scenario.board_error {
            e.check().map_err(|(key, reason)| err(key, reason))?;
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
        }
        Ok(scenario)
    }
}
