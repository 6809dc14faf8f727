//! The physical model the planner and the simulator share: the shapes and sizes of the objects the cell handles,
//! and the gripper's fingers as solids with what they do to an object they meet. Pure geometry (robot frame, mm):
//! the planner keeps the fingers clear of objects by it, the simulator moves and draws objects by it.

pub mod fingers;

/// The scenarios' cube: 20 mm.
pub const CUBE_MM: f64 = 20.0;

/// The shape of an object on (or above) the table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    Ball {
        radius_mm: f64,
    },
    /// A cube standing on a face, turned by `yaw_rad` about the vertical.
    Cube {
        size_mm: f64,
        yaw_rad: f64,
    },
    /// An upright cylinder (a marker cap).
    Cylinder {
        diameter_mm: f64,
        height_mm: f64,
    },
}

impl Shape {
    /// The scenarios' cube ([`CUBE_MM`]).
    pub fn cube(yaw_rad: f64) -> Shape {
        Shape::Cube { size_mm: CUBE_MM, yaw_rad }
    }

    /// The scenario's cylinder: a marker cap 16 mm across and 20 mm tall.
    pub const CYLINDER: Shape = Shape::Cylinder { diameter_mm: 16.0, height_mm: 20.0 };

    /// Half the object's height: its centre's height when it rests on the table.
    pub fn half_height_mm(&self) -> f64 {
        match *self {
            Shape::Ball { radius_mm } => radius_mm,
            Shape::Cube { size_mm, .. } => size_mm / 2.0,
            Shape::Cylinder { height_mm, .. } => height_mm / 2.0,
        }
    }
}
