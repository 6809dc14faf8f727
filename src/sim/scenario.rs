//! Scenarios for the simulated cell (TOML, design.md): objects on the board with their colour, kind and board
//! position, optionally appearing later or pushed along a path; and the light the camera sees them under.

use super::render::Illuminant;
use crate::config::{Config, ConfigError};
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
