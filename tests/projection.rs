//! The camera model against OpenCV: projection agrees with `projectPoints` and `fisheye::projectPoints` to 1e-6 px
//! on random points, unprojection inverts projection to 1e-9, and a pixel's ray meets a plane at the right point.

use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector2, Vector3};
use opencv::calib3d;
use opencv::core::{Mat, Point2d, Point3d, Vector};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use sorter::projection::{Camera, Distortion, Intrinsics, Plane, ProjectionError};

fn intrinsics(distortion: Distortion) -> Intrinsics {
    Intrinsics { fx: 910.5, fy: 905.25, cx: 645.3, cy: 357.8, width: 1280, height: 720, distortion }
}

const PINHOLE: Distortion = Distortion::Pinhole { k1: -0.28, k2: 0.09, p1: 0.0012, p2: -0.0007, k3: -0.011 };
const FISHEYE: Distortion = Distortion::Fisheye { k1: 0.08, k2: -0.02, k3: 0.004, k4: -0.0005 };

/// Random camera-frame points inside a cone of half-angle `max_angle_deg` around the optical axis.
fn points(n: usize, max_angle_deg: f64, seed: u64) -> Vec<Point3<f64>> {
    let mut rng = SmallRng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let theta = rng.gen_range(0.0..max_angle_deg).to_radians();
            let phi = rng.gen_range(0.0..std::f64::consts::TAU);
            let depth = rng.gen_range(50.0..3000.0);
            Point3::new(theta.tan() * phi.cos() * depth, theta.tan() * phi.sin() * depth, depth)
        })
        .collect()
}

/// Project `n` random points within `max_angle_deg` of the axis with ours and with OpenCV's `project` (given the
/// points, a zero rotation and translation vector, K and the distortion vector) and return the largest difference
/// (px).
fn max_difference_from_opencv(
    distortion: Distortion,
    max_angle_deg: f64,
    project: impl Fn(&Vector<Point3d>, &Vector<f64>, &Mat, &Vector<f64>, &mut Vector<Point2d>) -> opencv::Result<()>,
) -> f64 {
    let k = intrinsics(distortion);
    let pts = points(5000, max_angle_deg, 1);
    let object: Vector<Point3d> = pts.iter().map(|p| Point3d::new(p.x, p.y, p.z)).collect();
    let mut theirs = Vector::<Point2d>::new();
    let zero = Vector::<f64>::from_slice(&[0.0, 0.0, 0.0]);
    let dist = Vector::<f64>::from_slice(&distortion.coefficients());
    project(&object, &zero, &Mat::from_slice_2d(&k.camera_matrix()).unwrap(), &dist, &mut theirs).unwrap();
    let err = pts
        .iter()
        .zip(&theirs)
        .map(|(p, q)| {
            let px = k.project(p).unwrap();
            (px.x - q.x).hypot(px.y - q.y)
        })
        .fold(0.0, f64::max);
    println!("{distortion:?}: max |ours - OpenCV| = {err:.2e} px over {} points", pts.len());
    err
}

#[test]
fn pinhole_projection_matches_opencv_project_points() {
    let err = max_difference_from_opencv(PINHOLE, 40.0, |pts, zero, k, dist, out| {
        calib3d::project_points_def(pts, zero, zero, k, dist, out)
    });
    assert!(err < 1e-6, "{err} px");
}

#[test]
fn fisheye_projection_matches_opencv_fisheye_project_points() {
    let err = max_difference_from_opencv(FISHEYE, 80.0, |pts, zero, k, dist, out| {
        calib3d::fisheye_project_points_vec_def(pts, out, zero, zero, k, dist)
    });
    assert!(err < 1e-6, "{err} px");
}

#[test]
fn unproject_inverts_project_for_both_models() {
    for (distortion, max_angle) in [(PINHOLE, 40.0), (FISHEYE, 80.0), (Distortion::NONE, 60.0)] {
        let k = intrinsics(distortion);
        let mut worst = 0f64;
        for p in points(5000, max_angle, 3) {
            let ray = k.unproject(k.project(&p).unwrap()).unwrap();
            // atan2 of cross and dot: acos would lose precision near zero.
            worst = worst.max(ray.cross(&p.coords).norm().atan2(ray.dot(&p.coords)));
        }
        println!("{distortion:?}: worst ray error {worst:.2e} rad");
        assert!(worst < 1e-9, "{distortion:?}: {worst} rad");
    }
}

#[test]
fn undistort_inverts_distort_and_refuses_the_folded_region() {
    let k = intrinsics(PINHOLE);
    let p = Vector2::new(0.31, -0.22);
    assert!((k.undistort(k.distort(p)).unwrap() - p).norm() < 1e-12);
    // The radial map r (1 + k1 r^2 + k2 r^4 + k3 r^6) peaks at about 1.2 (r = 1.95): nothing distorts beyond it.
    let far = Vector2::new(1.3, 0.9);
    assert!(matches!(
        k.undistort(far),
        Err(ProjectionError::OutsideValidRegion { .. } | ProjectionError::NoConvergence { .. })
    ));
    let fisheye = intrinsics(Distortion::Fisheye { k1: -0.3, k2: 0.0, k3: 0.0, k4: 0.0 });
    // theta (1 - 0.3 theta^2) peaks at 0.70 (theta = 1.05): larger distorted radii have no ray.
    assert!(matches!(fisheye.undistort_ray(Vector2::new(0.8, 0.0)), Err(ProjectionError::OutsideValidRegion { .. })));
    assert!(fisheye.undistort_ray(Vector2::new(0.65, 0.0)).is_ok());
    assert!(matches!(k.project(&Point3::new(1.0, 2.0, -5.0)), Err(ProjectionError::BehindCamera { .. })));
}

#[test]
fn pixel_rays_meet_planes_at_the_projected_points() {
    let mut rng = SmallRng::seed_from_u64(4);
    let k = intrinsics(PINHOLE);
    let camera = Camera::look_at(k, &Point3::new(113.0, 282.0, 180.0), &Point3::new(150.0, 30.0, 0.0), &Vector3::z());
    let board = Isometry3::from_parts(
        Translation3::new(113.0, -83.0, 0.0),
        UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, std::f64::consts::FRAC_PI_2),
    );
    let mut worst = 0f64;
    for _ in 0..2000 {
        // Points on the ball-centre plane z = 10 of the robot frame, and on a plane of a tilted frame.
        let robot = Point3::new(rng.gen_range(60.0..240.0), rng.gen_range(-130.0..190.0), 10.0);
        let px = camera.project_world(&robot).unwrap();
        let found = camera.intersect_plane(px, &Plane::z_equals(&Isometry3::identity(), 10.0)).unwrap();
        worst = worst.max((found - robot).norm());
        let local = Point3::new(rng.gen_range(-25.0..250.0), rng.gen_range(-25.0..100.0), -4.0);
        let world = board * local;
        let found = camera.intersect_plane(camera.project_world(&world).unwrap(), &Plane::z_equals(&board, -4.0));
        worst = worst.max((found.unwrap() - world).norm());
    }
    println!("plane intersection: worst error {worst:.2e} mm");
    assert!(worst < 1e-6, "{worst} mm");
    // A ray looking up never meets the table.
    let up = camera.project_world(&Point3::new(150.0, 30.0, 200.0)).unwrap();
    let table = Plane::z_equals(&Isometry3::identity(), 0.0);
    assert_eq!(camera.intersect_plane(up, &table), Err(ProjectionError::MissesPlane));
    assert!(camera.intersect_plane(Point2::new(640.0, 700.0), &table).is_ok());
}

#[test]
fn undistortion_finds_the_physical_solution_or_none_near_a_fold() {
    // Pinhole with a fold at r = 1 (distorted radius peaks at 0.6, then rises again past r = 1.29): a distorted
    // radius of 0.62 has no physical solution, only one past the fold.
    let folded = intrinsics(Distortion::Pinhole { k1: -0.5, k2: 0.1, p1: 0.0, p2: 0.0, k3: 0.0 });
    assert!(matches!(folded.undistort(Vector2::new(0.62, 0.0)), Err(ProjectionError::OutsideValidRegion { .. })));
    let inside = folded.distort(Vector2::new(0.7, 0.0));
    assert!((folded.undistort(inside).unwrap() - Vector2::new(0.7, 0.0)).norm() < 1e-9);
    // A fisheye whose theta_d folds at 1.429 rad: angles short of it unproject exactly, wherever Newton would start.
    let fisheye = intrinsics(Distortion::Fisheye { k1: 0.1107, k2: 0.0215, k3: -0.0003, k4: -0.0135 });
    for theta in [0.2f64, 0.9, 1.2414, 1.30, 1.40] {
        let ray = Vector3::new(theta.sin(), 0.0, theta.cos());
        let got = fisheye.undistort_ray(fisheye.distort(Vector2::new(ray.x / ray.z, 0.0))).unwrap();
        assert!((got.into_inner() - ray).norm() < 1e-9, "theta {theta}: {got:?}");
    }
}
