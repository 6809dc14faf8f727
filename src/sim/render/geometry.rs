//! Ray intersection with the renderer's solids (spheres, oriented boxes, capped cylinders) and the open cups that
//! stand for bins, in f64 and any frame.

use nalgebra::{Matrix3, Point3, Vector3};

/// The nearest intersection in front of a ray's origin: distance along the (unit) ray and outward unit normal.
#[derive(Clone, Copy, Debug)]
pub(super) struct Hit {
    pub t: f64,
    pub normal: Vector3<f64>,
}

/// A closed solid.
#[derive(Clone, Copy, Debug)]
pub(super) enum Solid {
    Sphere {
        center: Point3<f64>,
        radius: f64,
    },
    /// An oriented box: the columns of `axes` are its unit local axes, `half` its half extents along them.
    Box {
        center: Point3<f64>,
        axes: Matrix3<f64>,
        half: Vector3<f64>,
    },
    /// A capped cylinder around the unit `axis` through `center`, extending `half_len` either way.
    Cylinder {
        center: Point3<f64>,
        axis: Vector3<f64>,
        half_len: f64,
        radius: f64,
    },
}

/// Smallest distance counted as "in front of" the origin.
const T_MIN: f64 = 1e-9;

impl Solid {
    /// A box spanning the segment `a`..`b` (extended by `pad` at both ends), with half widths `half_lateral` along
    /// `lateral` (made perpendicular to the segment) and `half_other` along the third axis.
    pub fn segment_box(a: Point3<f64>, b: Point3<f64>, lateral: Vector3<f64>, half: [f64; 2], pad: f64) -> Solid {
        let u = (b - a).normalize();
        let v = (lateral - u * lateral.dot(&u)).normalize();
        let w = u.cross(&v);
        Solid::Box {
            center: nalgebra::center(&a, &b),
            axes: Matrix3::from_columns(&[u, v, w]),
            half: Vector3::new((b - a).norm() / 2.0 + pad, half[0], half[1]),
        }
    }

    /// The nearest hit of the ray `o + t d` (`d` unit) with t > 0.
    pub fn intersect(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<Hit> {
        match *self {
            Solid::Sphere { center, radius } => {
                let oc = o - center;
                let b = oc.dot(d);
                let disc = b * b - (oc.norm_squared() - radius * radius);
                if disc < 0.0 {
                    return None;
                }
                let s = disc.sqrt();
                let t = if -b - s > T_MIN { -b - s } else { -b + s };
                (t > T_MIN).then(|| Hit { t, normal: (o + d * t - center) / radius })
            }
            Solid::Box { center, axes, half } => {
                let lo = axes.tr_mul(&(o - center));
                let ld = axes.tr_mul(d);
                let (mut t_near, mut t_far, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0);
                for i in 0..3 {
                    if ld[i].abs() < 1e-15 {
                        if lo[i].abs() > half[i] {
                            return None;
                        }
                        continue;
                    }
                    let t1 = (-half[i] - lo[i]) / ld[i];
                    let t2 = (half[i] - lo[i]) / ld[i];
                    let (a, b) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
                    if a > t_near {
                        t_near = a;
                        axis = i;
                    }
                    t_far = t_far.min(b);
                }
                (t_near <= t_far && t_near > T_MIN)
                    .then(|| Hit { t: t_near, normal: axes.column(axis) * -ld[axis].signum() })
            }
            Solid::Cylinder { center, axis, half_len, radius } => {
                let oc = o - center;
                let (oa, da) = (oc.dot(&axis), d.dot(&axis));
                let (op, dp) = (oc - axis * oa, d - axis * da);
                let mut best: Option<Hit> = None;
                let mut consider = |t: f64, normal: Vector3<f64>| {
                    if t > T_MIN && !best.is_some_and(|h| h.t <= t) {
                        best = Some(Hit { t, normal });
                    }
                };
                let a = dp.norm_squared();
                if a > 1e-15 {
                    let b = op.dot(&dp);
                    let disc = b * b - a * (op.norm_squared() - radius * radius);
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / a;
                        if (oa + t * da).abs() <= half_len {
                            consider(t, (op + dp * t) / radius);
                        }
                    }
                }
                if da.abs() > 1e-15 {
                    for side in [-1.0, 1.0] {
                        let t = (side * half_len - oa) / da;
                        if (op + dp * t).norm_squared() <= radius * radius {
                            consider(t, axis * side);
                        }
                    }
                }
                best
            }
        }
    }

    /// An axis-aligned box (min, max corners) containing the solid.
    pub fn bounds(&self) -> (Point3<f64>, Point3<f64>) {
        let extent = match *self {
            Solid::Sphere { radius, .. } => Vector3::repeat(radius),
            Solid::Box { axes, half, .. } => axes.abs() * half,
            Solid::Cylinder { axis, half_len, radius, .. } => {
                axis.abs() * half_len + axis.map(|a| (1.0 - a * a).max(0.0).sqrt()) * radius
            }
        };
        let c = self.center();
        (c - extent, c + extent)
    }

    /// An oriented box that contains the solid: its centre, unit axes (columns) and half extents along them. Much
    /// tighter than [`Solid::bounds`] for a long solid lying diagonally (an arm's link).
    pub fn oriented_bounds(&self) -> (Point3<f64>, Matrix3<f64>, Vector3<f64>) {
        match *self {
            Solid::Sphere { center, radius } => (center, Matrix3::identity(), Vector3::repeat(radius)),
            Solid::Box { center, axes, half } => (center, axes, half),
            Solid::Cylinder { center, axis, half_len, radius } => {
                let u = axis.cross(&if axis.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() }).normalize();
                let v = axis.cross(&u);
                (center, Matrix3::from_columns(&[u, v, axis]), Vector3::new(radius, radius, half_len))
            }
        }
    }

    /// The radius of a sphere around [`Solid::center`] that contains the solid.
    pub fn bounding_radius(&self) -> f64 {
        match *self {
            Solid::Sphere { radius, .. } => radius,
            Solid::Box { half, .. } => half.norm(),
            Solid::Cylinder { half_len, radius, .. } => half_len.hypot(radius),
        }
    }

    /// The solid's centre.
    pub fn center(&self) -> Point3<f64> {
        match *self {
            Solid::Sphere { center, .. } | Solid::Box { center, .. } | Solid::Cylinder { center, .. } => center,
        }
    }
}

/// An open cylindrical cup standing on the table (z = 0) around the vertical axis through (x, y): the walls seen
/// from outside or, over the rim, from inside. Its floor is the table itself.
pub(super) fn cup_wall(o: &Point3<f64>, d: &Vector3<f64>, x: f64, y: f64, radius: f64, height: f64) -> Option<Hit> {
    let (ox, oy) = (o.x - x, o.y - y);
    let a = d.x * d.x + d.y * d.y;
    if a < 1e-15 {
        return None;
    }
    let b = ox * d.x + oy * d.y;
    let disc = b * b - a * (ox * ox + oy * oy - radius * radius);
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    [((-b - s) / a, 1.0), ((-b + s) / a, -1.0)].into_iter().find_map(|(t, outward)| {
        let z = o.z + t * d.z;
        (t > T_MIN && (0.0..=height).contains(&z))
            .then(|| Hit { t, normal: Vector3::new(ox + t * d.x, oy + t * d.y, 0.0) * (outward / radius) })
    })
}
