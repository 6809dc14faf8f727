//! Camera geometry: intrinsics with OpenCV's pinhole (5-coefficient) and fisheye distortion models, projection of
//! camera-frame points to pixels, exact (iterative) unprojection of pixels to viewing rays, camera poses and the
//! intersection of a pixel's ray with a plane.
//!
//! Pure math, no I/O. Lengths are millimetres, angles radians. The camera frame is OpenCV's: z forward, x right,
//! y down; pixel (0, 0) is the centre of the top-left pixel. The formulas are exactly those of OpenCV's
//! `projectPoints` and `fisheye::projectPoints` (with zero skew), so calibrations from either side agree.

use nalgebra::{Isometry3, Matrix2, Point2, Point3, Unit, Vector2, Vector3};
use std::fmt;

/// Lens distortion, applied to normalised coordinates (x/z, y/z).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Distortion {
    /// OpenCV's default model (distortion vector k1, k2, p1, p2, k3): radial 1 + k1 r^2 + k2 r^4 + k3 r^6 plus
    /// tangential terms.
    Pinhole { k1: f64, k2: f64, p1: f64, p2: f64, k3: f64 },
    /// OpenCV's fisheye model: theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8), where theta
    /// is the angle between the ray and the optical axis.
    Fisheye { k1: f64, k2: f64, k3: f64, k4: f64 },
}

impl Distortion {
    /// No distortion at all (a pinhole model with zero coefficients).
    pub const NONE: Distortion = Distortion::Pinhole { k1: 0.0, k2: 0.0, p1: 0.0, p2: 0.0, k3: 0.0 };

    /// The coefficients in OpenCV's order: [k1, k2, p1, p2, k3] or [k1, k2, k3, k4].
    pub fn coefficients(&self) -> Vec<f64> {
        match *self {
            Distortion::Pinhole { k1, k2, p1, p2, k3 } => vec![k1, k2, p1, p2, k3],
            Distortion::Fisheye { k1, k2, k3, k4 } => vec![k1, k2, k3, k4],
        }
    }
}

/// Why a point cannot be projected or a pixel unprojected.
#[derive(Clone, Debug, PartialEq)]
pub enum ProjectionError {
    /// The point is not in front of the camera (z <= 0 in the camera frame).
    BehindCamera { z_mm: f64 },
    /// The distorted coordinates lie where the distortion model folds over or is undefined (beyond the radius where
    /// the distortion stops being monotonic, or at 90 degrees or more off-axis for the fisheye).
    OutsideValidRegion { normalized: [f64; 2] },
    /// Newton's iteration did not reach the tolerance.
    NoConvergence { normalized: [f64; 2], residual: f64 },
    /// The viewing ray is parallel to the plane or meets it behind the camera.
    MissesPlane,
}

impl fmt::Display for ProjectionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ProjectionError::BehindCamera { z_mm } => {
                write!(f, "point is not in front of the camera: z = {z_mm:.3} mm <= 0")
            }
            ProjectionError::OutsideValidRegion { normalized: [x, y] } => write!(
                f,
                "distorted coordinates ({x:.4}, {y:.4}) are outside the region where the distortion model is invertible"
            ),
            ProjectionError::NoConvergence { normalized: [x, y], residual } => write!(
                f,
                "undistorting ({x:.4}, {y:.4}) did not converge: residual {residual:.3e} > {UNDISTORT_TOLERANCE:e}"
            ),
            ProjectionError::MissesPlane => {
                write!(f, "the viewing ray is parallel to the plane or meets it behind the camera")
            }
        }
    }
}

impl std::error::Error for ProjectionError {}

/// Residual (in normalised coordinates) that undistortion must reach.
pub const UNDISTORT_TOLERANCE: f64 = 1e-12;
const MAX_NEWTON_ITERATIONS: usize = 60;

/// Camera intrinsics: focal lengths and principal point (pixels), image size and distortion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
    pub distortion: Distortion,
}

impl Intrinsics {
    /// The 3x3 camera matrix K, row-major, as OpenCV stores it.
    pub fn camera_matrix(&self) -> [[f64; 3]; 3] {
        [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]
    }

    /// Distorted normalised coordinates of the undistorted normalised point `p` = (x/z, y/z).
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        match self.distortion {
            Distortion::Pinhole { k1, k2, p1, p2, k3 } => pinhole_distort([k1, k2, p1, p2, k3], p).0,
            Distortion::Fisheye { .. } => {
                let r = p.norm();
                if r < 1e-300 {
                    return p;
                }
                p * (self.fisheye_theta_d(r.atan()).0 / r)
            }
        }
    }

    /// The fisheye's theta_d(theta) and its derivative.
    fn fisheye_theta_d(&self, theta: f64) -> (f64, f64) {
        let Distortion::Fisheye { k1, k2, k3, k4 } = self.distortion else {
            unreachable!("fisheye_theta_d is only called for the fisheye model")
        };
        let t2 = theta * theta;
        let poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)));
        let dpoly = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)));
        (theta * poly, dpoly)
    }

    /// Undistort distorted normalised coordinates `d` by Newton's method to a residual below
    /// [`UNDISTORT_TOLERANCE`], refusing points outside the region where the model is one-to-one. For the pinhole
    /// model the result is (x/z, y/z); for the fisheye it is returned as the unit viewing ray, which also covers rays
    /// at or beyond 90 degrees off-axis where x/z does not exist.
    pub fn undistort_ray(&self, d: Vector2<f64>) -> Result<Unit<Vector3<f64>>, ProjectionError> {
        let normalized = [d.x, d.y];
        match self.distortion {
            Distortion::Pinhole { k1, k2, p1, p2, k3 } => {
                let p = undistort_pinhole([k1, k2, p1, p2, k3], d)?;
                Ok(Unit::new_normalize(Vector3::new(p.x, p.y, 1.0)))
            }
            Distortion::Fisheye { .. } => {
                let target = d.norm();
                if target < 1e-300 {
                    return Ok(Vector3::z_axis());
                }
                // theta_d rises from 0 up to its fold (or 90 degrees): bisection there finds the one physical
                // solution, wherever Newton would start badly.
                let limit = first_fold(|t| self.fisheye_theta_d(t).1, std::f64::consts::FRAC_PI_2);
                if target >= self.fisheye_theta_d(limit).0 {
                    return Err(ProjectionError::OutsideValidRegion { normalized });
                }
                let (mut lo, mut hi) = (0.0, limit);
                while hi - lo > 1e-15 {
                    let mid = 0.5 * (lo + hi);
                    if self.fisheye_theta_d(mid).0 < target {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                let theta = 0.5 * (lo + hi);
                let (s, c) = theta.sin_cos();
                let dir = d / target * s;
                Ok(Unit::new_unchecked(Vector3::new(dir.x, dir.y, c)))
            }
        }
    }

    /// Undistorted normalised coordinates (x/z, y/z) of distorted ones (either model); see [`Self::undistort_ray`].
    pub fn undistort(&self, d: Vector2<f64>) -> Result<Vector2<f64>, ProjectionError> {
        let ray = self.undistort_ray(d)?;
        Ok(Vector2::new(ray.x / ray.z, ray.y / ray.z))
    }

    /// The pixel of distorted normalised coordinates.
    pub fn pixel_of_normalized(&self, d: Vector2<f64>) -> Point2<f64> {
        Point2::new(self.fx * d.x + self.cx, self.fy * d.y + self.cy)
    }

    /// Distorted normalised coordinates of a pixel.
    pub fn normalized_of_pixel(&self, pixel: Point2<f64>) -> Vector2<f64> {
        Vector2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy)
    }

    /// The pixel where a camera-frame point (mm) appears, exactly as OpenCV projects it.
    pub fn project(&self, p: &Point3<f64>) -> Result<Point2<f64>, ProjectionError> {
        if p.z <= 0.0 {
            return Err(ProjectionError::BehindCamera { z_mm: p.z });
        }
        Ok(self.pixel_of_normalized(self.distort(Vector2::new(p.x / p.z, p.y / p.z))))
    }

    /// The unit viewing ray (camera frame) of a pixel: the exact inverse of [`Self::project`].
    pub fn unproject(&self, pixel: Point2<f64>) -> Result<Unit<Vector3<f64>>, ProjectionError> {
        self.undistort_ray(self.normalized_of_pixel(pixel))
    }
}

/// A ray: origin and unit direction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin: Point3<f64>,
    pub direction: Unit<Vector3<f64>>,
}

impl Ray {
    /// The point at distance `t` along the ray.
    pub fn at(&self, t: f64) -> Point3<f64> {
        self.origin + self.direction.into_inner() * t
    }
}

/// A plane through `point` with unit `normal`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    pub point: Point3<f64>,
    pub normal: Unit<Vector3<f64>>,
}

impl Plane {
    /// The plane z = `h` of a frame, expressed in the world frame through `world_from_frame` (for the table's
    /// ball-centre plane in the robot frame pass the identity and the ball radius).
    pub fn z_equals(world_from_frame: &Isometry3<f64>, h: f64) -> Plane {
        Plane {
            point: world_from_frame * Point3::new(0.0, 0.0, h),
            normal: Unit::new_unchecked(world_from_frame.rotation * Vector3::z()),
        }
    }

    /// Distance along `ray` to the plane, if it meets it in front of the ray's origin.
    pub fn intersect(&self, ray: &Ray) -> Option<f64> {
        let denom = self.normal.dot(&ray.direction);
        if denom.abs() < 1e-12 {
            return None;
        }
        let t = self.normal.dot(&(self.point - ray.origin)) / denom;
        (t > 0.0).then_some(t)
    }
}

/// A posed camera: intrinsics and the transform from world to camera coordinates (mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub camera_from_world: Isometry3<f64>,
}

impl Camera {
    /// A camera at `eye` (world frame) looking at `target`, with the image's "up" as close to `up` as possible.
    pub fn look_at(intrinsics: Intrinsics, eye: &Point3<f64>, target: &Point3<f64>, up: &Vector3<f64>) -> Camera {
        // OpenCV's camera: z forward, y down, x = y cross z to the right.
        let z = (target - eye).normalize();
        let x = (-up).cross(&z).normalize();
        let y = z.cross(&x);
        let rotation = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
        let world_from_camera = Isometry3::from_parts(eye.coords.into(), rotation.into());
        Camera { intrinsics, camera_from_world: world_from_camera.inverse() }
    }

    /// The camera centre in the world frame.
    pub fn center(&self) -> Point3<f64> {
        self.camera_from_world.inverse_transform_point(&Point3::origin())
    }

    /// The exact pixel of a world-frame point (the ground truth for tests and rendered frames).
    pub fn project_world(&self, p: &Point3<f64>) -> Result<Point2<f64>, ProjectionError> {
        self.intrinsics.project(&(self.camera_from_world * p))
    }

    /// The viewing ray of a pixel in the world frame.
    pub fn ray(&self, pixel: Point2<f64>) -> Result<Ray, ProjectionError> {
        let dir = self.intrinsics.unproject(pixel)?;
        let world_dir = self.camera_from_world.inverse_transform_unit_vector(&dir);
        Ok(Ray { origin: self.center(), direction: world_dir })
    }

    /// The world point where a pixel's ray meets `plane`: how a ball's pixel becomes its position on the table.
    pub fn intersect_plane(&self, pixel: Point2<f64>, plane: &Plane) -> Result<Point3<f64>, ProjectionError> {
        let ray = self.ray(pixel)?;
        plane.intersect(&ray).map(|t| ray.at(t)).ok_or(ProjectionError::MissesPlane)
    }
}

/// OpenCV's 5-coefficient distortion of `p` and its Jacobian.
fn pinhole_distort([k1, k2, p1, p2, k3]: [f64; 5], p: Vector2<f64>) -> (Vector2<f64>, Matrix2<f64>) {
    let (x, y) = (p.x, p.y);
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    let dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2); // d radial / d r2
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    let cross = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y;
    let j = Matrix2::new(
        radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x,
        cross,
        cross,
        radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x,
    );
    (Vector2::new(xd, yd), j)
}

/// The first x in (0, max] where `slope(x)` (positive at 0) stops being positive, or `max`: the edge of the region
/// where a radial distortion is monotonic. Sampled geometrically, then bisected.
fn first_fold(slope: impl Fn(f64) -> f64, max: f64) -> f64 {
    let mut prev = 0.0;
    let mut x = 1e-3 * max;
    while prev < max {
        let x_here = x.min(max);
        if slope(x_here) <= 0.0 {
            let (mut lo, mut hi) = (prev, x_here);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if slope(mid) > 0.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            return lo;
        }
        prev = x_here;
        x *= 1.25;
    }
    max
}

/// Whether the pinhole's radial map r (1 + k1 r^2 + k2 r^4 + k3 r^6) rises all the way from 0 to radius sqrt(`r2`)
/// (and `r2` is below 100^2, the model's sane reach): its slope, a cubic g(s) = 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3 in
/// s = r^2 with g(0) = 1, stays positive on [0, r2] exactly when it does at r2 and at its turning points inside.
/// Closed form, as every unprojection asks it (the renderer does several million).
fn radial_increasing_to(k1: f64, k2: f64, k3: f64, r2: f64) -> bool {
    let g = |s: f64| 1.0 + s * (3.0 * k1 + s * (5.0 * k2 + s * 7.0 * k3));
    // g'(s) = 3 k1 + 10 k2 s + 21 k3 s^2.
    let turning: [Option<f64>; 2] = if k3 == 0.0 {
        [(k2 != 0.0).then(|| -3.0 * k1 / (10.0 * k2)), None]
    } else {
        let disc = 100.0 * k2 * k2 - 252.0 * k1 * k3;
        if disc < 0.0 {
            [None, None]
        } else {
            let root = disc.sqrt();
            [Some((-10.0 * k2 + root) / (42.0 * k3)), Some((-10.0 * k2 - root) / (42.0 * k3))]
        }
    };
    r2 < 1e4 && g(r2) > 0.0 && turning.iter().flatten().all(|&s| !(s > 0.0 && s < r2) || g(s) > 0.0)
}

/// Newton inversion of the pinhole distortion, refusing solutions where the map folds over.
fn undistort_pinhole(k: [f64; 5], d: Vector2<f64>) -> Result<Vector2<f64>, ProjectionError> {
    let normalized = [d.x, d.y];
    let mut p = d;
    let mut residual = f64::INFINITY;
    for _ in 0..MAX_NEWTON_ITERATIONS {
        let (f, j) = pinhole_distort(k, p);
        let e = f - d;
        residual = e.norm();
        if residual < UNDISTORT_TOLERANCE {
            // Converged, but only a solution inside the radius where the radial map r (1 + k1 r^2 + ...) folds
            // over, where it is locally one-to-one and orientation-preserving, is the physical one.
            let [k1, k2, _, _, k3] = k;
            let r2 = p.norm_squared();
            let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
            if j.determinant() <= 0.0 || j.trace() <= 0.0 || radial <= 0.0 || !radial_increasing_to(k1, k2, k3, r2) {
                return Err(ProjectionError::OutsideValidRegion { normalized });
            }
            return Ok(p);
        }
        let Some(inv) = j.try_inverse() else {
            return Err(ProjectionError::OutsideValidRegion { normalized });
        };
        let step = inv * e;
        // Damp steps that would jump far: outside the valid region Newton wanders off rather than converging.
        let limit = 0.5 * (1.0 + p.norm());
        p -= if step.norm() > limit { step * (limit / step.norm()) } else { step };
        if !p.iter().all(|v| v.is_finite()) {
            return Err(ProjectionError::OutsideValidRegion { normalized });
        }
    }
    Err(ProjectionError::NoConvergence { normalized, residual })
}

#[cfg(test)]
mod tests {
    use super::radial_increasing_to;
    use rand::{Rng, SeedableRng};

    /// The closed-form check agrees with a dense scan of the slope (every 0.0005 of radius up to 4) for random
    /// lenses, mild and folding, including narrow dips that a coarse geometric scan steps over.
    #[test]
    fn the_closed_form_rise_check_matches_a_dense_scan_of_the_slope() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(3);
        let (mut folded, mut checked) = (0, 0);
        for _ in 0..2000 {
            let [k1, k2, k3]: [f64; 3] = [rng.gen_range(-1.0..0.5), rng.gen_range(-0.5..0.5), rng.gen_range(-0.2..0.2)];
            let slope = |r: f64| 1.0 + r * r * (3.0 * k1 + r * r * (5.0 * k2 + r * r * 7.0 * k3));
            let fold = (1..=8000).map(|i| f64::from(i) * 0.0005).find(|&r| slope(r) <= 0.0).unwrap_or(f64::INFINITY);
            folded += usize::from(fold.is_finite());
            for r in [0.05, 0.3, 0.6, 0.9, 1.2, 1.6, 2.5, 3.9] {
                // Away from the fold itself, where the scan's step and the closed form may disagree.
                if (r - fold).abs() > 0.001 {
                    assert_eq!(
                        radial_increasing_to(k1, k2, k3, r * r),
                        r < fold,
                        "k {k1} {k2} {k3}, r {r}, fold {fold}"
                    );
                    checked += 1;
                }
            }
        }
        assert!(folded > 500 && checked > 15000, "{folded} folded lenses, {checked} checks");
    }
}
