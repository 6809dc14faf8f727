//! What the renderer draws: the board, the objects and their colours, the bins, the arm, and how surfaces are lit.

use super::geometry::Solid;
use crate::kinematics::{Joints, Kinematics};
use crate::solids::fingers::{fingers, FINGER_BACK_MM, FINGER_THICKNESS_MM};
use crate::solids::Shape;
use crate::vision::board::Pattern;
use nalgebra::{Matrix4, Point2, Point3, Vector3};

/// An 8-bit sRGB colour (albedo of a surface as the camera sees it under unit light).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rgb(pub [u8; 3]);

impl Rgb {
    pub(super) fn to_f32(self) -> [f32; 3] {
        self.0.map(f32::from)
    }
}

/// The object colours of the cell. Their RGB values are chosen so that lit, shaded and noisy pixels stay inside the
/// HSV ranges of `config/sorter.toml` (checked by `tests/render.rs` with OpenCV's conversion).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NamedColor {
    Red,
    Orange,
    Yellow,
    Green,
    Blue,
}

impl NamedColor {
    /// Every named colour.
    pub const ALL: [NamedColor; 5] =
        [NamedColor::Red, NamedColor::Orange, NamedColor::Yellow, NamedColor::Green, NamedColor::Blue];

    /// The config's name for the colour ("red", ...).
    pub fn name(self) -> &'static str {
        match self {
            NamedColor::Red => "red",
            NamedColor::Orange => "orange",
            NamedColor::Yellow => "yellow",
            NamedColor::Green => "green",
            NamedColor::Blue => "blue",
        }
    }

    /// The colour of a config name, if it is one of these.
    pub fn from_name(name: &str) -> Option<NamedColor> {
        NamedColor::ALL.into_iter().find(|c| c.name() == name)
    }

    /// The albedo: hue and saturation stay put under shading, and even the darkest lit side keeps V above the
    /// configured minimum.
    pub fn rgb(self) -> Rgb {
        Rgb(match self {
            NamedColor::Red => [225, 32, 28],
            NamedColor::Orange => [240, 120, 22],
            NamedColor::Yellow => [228, 212, 32],
            NamedColor::Green => [42, 178, 72],
            NamedColor::Blue => [32, 76, 210],
        })
    }
}

/// A checkerboard: OpenCV's inner-corner counts (columns along board x, rows along board y), the square size, and a
/// plain white border around the squares.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Board {
    pub inner_corners: [u32; 2],
    pub square_mm: f64,
    /// Width of the white margin around the outermost squares, in squares (at least 1 for reliable detection).
    pub border_squares: f64,
}

impl Board {
    /// The report's board: 10 x 4 inner corners (11 x 5 squares) of 25 mm, one square of white border.
    pub const DEFAULT_CELL: Board = Board { inner_corners: [10, 4], square_mm: 25.0, border_squares: 1.0 };

    /// The pattern a detector looks for.
    pub fn pattern(&self) -> Pattern {
        let [cols, rows] = self.inner_corners;
        Pattern { cols, rows, square_mm: self.square_mm }
    }

    /// The inner corners in the board frame in OpenCV's object-point order: (i s, j s, 0), i fastest.
    pub fn object_points(&self) -> Vec<Point3<f64>> {
        self.pattern().object_points()
    }

    /// The board's outline (white border included) in the board frame: min and max corners in x and y.
    pub fn outline(&self) -> (Point2<f64>, Point2<f64>) {
        self.pattern().outline_mm(self.border_squares)
    }

    /// The centre of the board in the board frame.
    pub fn center(&self) -> Point3<f64> {
        let (lo, hi) = self.outline();
        Point3::new((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0, 0.0)
    }

    /// The albedo at board point (x, y), or None outside the board. Squares (a, b) with a + b even are black, so
    /// the four corner squares of an odd-by-odd pattern are all black.
    pub(super) fn albedo(&self, x: f64, y: f64) -> Option<[f32; 3]> {
        let (lo, hi) = self.outline();
        if x < lo.x || y < lo.y || x > hi.x || y > hi.y {
            return None;
        }
        let (a, b) = ((x / self.square_mm).floor() as i64, (y / self.square_mm).floor() as i64);
        let [cols, rows] = self.inner_corners.map(i64::from);
        let on_squares = (-1..cols).contains(&a) && (-1..rows).contains(&b);
        Some(if on_squares && (a + b).rem_euclid(2) == 0 { BOARD_BLACK } else { BOARD_WHITE })
    }
}

const BOARD_BLACK: [f32; 3] = [26.0, 26.0, 28.0];
const BOARD_WHITE: [f32; 3] = [226.0, 226.0, 221.0];

/// An object: shape, colour and the position of its centre in the robot frame (mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Object {
    pub shape: Shape,
    pub color: Rgb,
    pub center_mm: Point3<f64>,
}

impl Object {
    /// An object resting on the table at robot-frame (x, y).
    pub fn on_table(shape: Shape, color: Rgb, x_mm: f64, y_mm: f64) -> Object {
        Object { shape, color, center_mm: Point3::new(x_mm, y_mm, shape.half_height_mm()) }
    }

    /// The solid drawn for the object.
    pub(super) fn solid(&self) -> Solid {
        let c = self.center_mm;
        match self.shape {
            Shape::Ball { radius_mm } => Solid::Sphere { center: c, radius: radius_mm },
            Shape::Cube { size_mm, yaw_rad } => {
                let rot = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_rad);
                Solid::Box { center: c, axes: *rot.matrix(), half: Vector3::repeat(size_mm / 2.0) }
            }
            Shape::Cylinder { diameter_mm, height_mm } => {
                Solid::Cylinder { center: c, axis: Vector3::z(), half_len: height_mm / 2.0, radius: diameter_mm / 2.0 }
            }
        }
    }

    /// The radius of the sphere that stands in for the object when darkening the table around it.
    pub(super) fn occluder_radius(&self) -> f64 {
        match self.shape {
            Shape::Ball { radius_mm } => radius_mm,
            Shape::Cube { size_mm, .. } => size_mm / 2.0,
            Shape::Cylinder { diameter_mm, height_mm } => (diameter_mm / 2.0).max(height_mm / 2.0),
        }
    }
}

/// A bin: an open cylindrical cup standing on the table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bin {
    /// Centre of the cup's floor in the robot frame (x, y; mm).
    pub center_mm: Point2<f64>,
    pub radius_mm: f64,
    pub height_mm: f64,
}

impl Bin {
    /// A 40 mm-radius cup under a drop point, its rim 10 mm below it.
    pub fn under_drop_point(drop_mm: &Point3<f64>) -> Bin {
        Bin { center_mm: drop_mm.xy(), radius_mm: 40.0, height_mm: (drop_mm.z - 10.0).max(5.0) }
    }
}

/// The arm's state as drawn: joint angles and how far apart the gripper fingers are (mm, inner faces).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmState {
    pub joints: Joints,
    pub gripper_opening_mm: f64,
}

/// Half the side of the arm's base on the table (mm): a square around the robot frame's origin.
pub const BASE_HALF_MM: f64 = 28.0;

/// Surfaces of the arm.
const SERVO: [f32; 3] = [44.0, 44.0, 48.0];
const LINK: [f32; 3] = [196.0, 198.0, 202.0];
const FINGER: [f32; 3] = [70.0, 70.0, 74.0];

/// The arm as solids with their albedo: base, turret, links and joint servos along the DH frames, the hand and two
/// fingers `gripper_opening_mm` apart along the pitch axis.
pub(super) fn arm_solids(kin: &Kinematics, arm: &ArmState) -> Vec<(Solid, [f32; 3])> {
    let f = kin.frames(&arm.joints);
    let origin = |m: &Matrix4<f64>| Point3::from(m.fixed_view::<3, 1>(0, 3).into_owned());
    let axis = |m: &Matrix4<f64>, c: usize| m.fixed_view::<3, 1>(0, c).into_owned();
    let o: Vec<Point3<f64>> = f.iter().map(origin).collect();
    let pitch_axis = axis(&f[2], 2);
    let (hand_x, tool) = (axis(&f[5], 0), o[5]);
    let palm = tool - hand_x * FINGER_BACK_MM;
    let joint = |p: Point3<f64>| Solid::Cylinder { center: p, axis: pitch_axis, half_len: 17.0, radius: 14.0 };
    let link = |a, b, half| Solid::segment_box(a, b, pitch_axis, half, 0.0);
    let mut solids = vec![
        (
            Solid::Box {
                center: o[1] * 0.5,
                axes: nalgebra::Matrix3::identity(),
                half: Vector3::new(BASE_HALF_MM, BASE_HALF_MM, o[1].z / 2.0),
            },
            SERVO,
        ),
        (Solid::segment_box(o[1], o[2], axis(&f[2], 0), [14.0, 17.0], 0.0), SERVO),
        (joint(o[2]), SERVO),
        (link(o[2], o[3], [10.0, 12.0]), LINK),
        (joint(o[3]), SERVO),
        (link(o[3], o[4], [10.0, 12.0]), LINK),
        (joint(o[4]), SERVO),
        (link(o[4], palm, [14.0, 16.0]), SERVO),
        (link(palm - hand_x * 3.0, palm, [arm.gripper_opening_mm / 2.0 + FINGER_THICKNESS_MM, 12.0]), FINGER),
    ];
    for finger in fingers(tool, hand_x, pitch_axis, arm.gripper_opening_mm) {
        solids.push((Solid::Box { center: finger.center, axes: finger.axes, half: finger.half }, FINGER));
    }
    solids
}

/// The light: ambient plus Lambert from one direction, scaled by a smooth spatial variation and an overall
/// brightness (a dim or a bright room).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Light {
    /// Unit vector towards the light, in the scene's frame.
    pub toward: Vector3<f64>,
    /// 1 for the default lamp.
    pub brightness: f32,
}

const AMBIENT: f32 = 0.46;
const DIFFUSE: f32 = 0.58;

impl Light {
    /// Lit colour of a surface with albedo `albedo` and unit normal `n`, with illumination factor `gain`.
    pub fn shade(&self, albedo: [f32; 3], n: &Vector3<f64>, gain: f32) -> [f32; 3] {
        let lambert = n.dot(&self.toward).max(0.0) as f32;
        let k = (AMBIENT + DIFFUSE * lambert) * gain * self.brightness;
        albedo.map(|a| a * k)
    }
}

/// A smooth illumination gradient over a plane (a lamp off to one side): about +-8 % across the cell.
pub(super) fn illumination(x_mm: f64, y_mm: f64) -> f32 {
    (1.0 + 0.07 * ((x_mm - 150.0) / 200.0) - 0.05 * (y_mm / 200.0)).clamp(0.88, 1.12) as f32
}

/// Smooth value noise in [0, 1] on a unit lattice: a hash per lattice point, smoothstep-interpolated.
fn value_noise(x: f64, y: f64) -> f32 {
    let (xi, yi) = (x.floor(), y.floor());
    let (fx, fy) = ((x - xi) as f32, (y - yi) as f32);
    let hash = |i: f64, j: f64| {
        let h = (i as i64 as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
            ^ (j as i64 as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
        let h = (h ^ (h >> 29)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        ((h >> 40) as f32) / (1u64 << 24) as f32
    };
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let top = hash(xi, yi) * (1.0 - sx) + hash(xi + 1.0, yi) * sx;
    let bottom = hash(xi, yi + 1.0) * (1.0 - sx) + hash(xi + 1.0, yi + 1.0) * sx;
    top * (1.0 - sy) + bottom * sy
}

const TABLE: [f32; 3] = [170.0, 160.0, 144.0];
/// The bins' plastic.
pub(super) const BIN_ALBEDO: [f32; 3] = [88.0, 90.0, 96.0];

/// The table's albedo at (x, y): a grey-beige with a faint mottle (8 mm) and grain (1.5 mm).
pub(super) fn table_albedo(x: f64, y: f64) -> [f32; 3] {
    let k = 0.95 + 0.06 * value_noise(x / 8.0, y / 8.0) + 0.03 * value_noise(x / 1.5 + 100.0, y / 1.5);
    TABLE.map(|c| c * k)
}
