//! Hand-held-board photos for calibration: the board alone at any pose in front of a plain wall, and a generator of
//! varied poses that keep the whole board in view.

use super::cell_view::mean;
use super::raster::{par_rows, sample_rays, Image, Noise, SAMPLES};
use super::scene::{Board, Light};
use super::NOISE_SIGMA;
use crate::projection::Intrinsics;
use nalgebra::{Isometry3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

/// The wall behind the board.
const WALL: [f32; 3] = [112.0, 116.0, 120.0];

/// Renders the board held at arbitrary poses in front of one camera (rays are unprojected once).
pub struct BoardViewRenderer {
    intrinsics: Intrinsics,
    board: Board,
    rays: Vec<super::raster::Dir>,
    noise: Noise,
    light: Light,
}

impl BoardViewRenderer {
    /// A renderer for `board` photographed through `intrinsics`.
    pub fn new(intrinsics: Intrinsics, board: Board) -> BoardViewRenderer {
        BoardViewRenderer {
            rays: sample_rays(&intrinsics, &Rotation3::identity()),
            intrinsics,
            board,
            noise: Noise::new(NOISE_SIGMA),
            // Towards a lamp above and to the left of the camera (camera frame).
            light: Light { toward: Vector3::new(-0.3, -0.6, -1.0).normalize(), brightness: 1.0 },
        }
    }

    /// The photo of the board at `camera_from_board`; `seed` picks the sensor noise.
    pub fn render(&self, camera_from_board: &Isometry3<f64>, seed: u64) -> Image {
        let (w, h) = (self.intrinsics.width as usize, self.intrinsics.height as usize);
        let board_from_camera = camera_from_board.inverse();
        let o = board_from_camera.translation.vector;
        // The board's face looks towards -z of its frame; light and normal in the board frame.
        let light = Light { toward: board_from_camera.rotation * self.light.toward, ..self.light };
        let normal = -Vector3::z();
        let mut bgr = vec![0u8; w * h * 3];
        par_rows(&mut bgr, w * 3, |y, row| {
            let mut rng = Noise::row_rng(seed, y);
            let wall = WALL.map(|c| c * (1.05 - 0.1 * y as f32 / h as f32));
            for (x, out) in row.chunks_exact_mut(3).enumerate() {
                let rgb = mean((0..SAMPLES).map(|s| {
                    let d = self.rays[(y * w + x) * SAMPLES + s].map(f64::from);
                    if d[0].is_nan() {
                        return [0.0; 3];
                    }
                    let d = board_from_camera.rotation * Vector3::from(d);
                    let t = -o.z / d.z;
                    let p = o + d * t;
                    match self.board.albedo(p.x, p.y).filter(|_| t > 0.0) {
                        Some(albedo) => light.shade(albedo, &normal, 1.0 + 0.0004 * (p.x - p.y) as f32),
                        None => wall,
                    }
                }));
                self.noise.write_bgr(&mut rng, rgb, out);
            }
        });
        Image { width: w as u32, height: h as u32, bgr }
    }
}

/// The largest ratio of the far end's distance from the camera to the near end's in a calibration pose.
const MAX_DEPTH_RATIO: f64 = 1.8;

/// `n` varied hand-held poses of `board` for calibrating `intrinsics`, deterministic for `seed`: tilts up to 45
/// degrees about both board axes (the board facing the camera within 55 degrees, the far end at most 1.8 times as far
/// as the near end) and up to 25 degrees in plane, the whole board (border included) inside the image
/// and covering 20-70 % of it, and board centres spread over a 3 x 3 grid of image regions in turn so that
/// corners and edges of the image are covered. Fails if no such pose can be found for some region.
pub fn calibration_poses(
    intrinsics: &Intrinsics,
    board: &Board,
    n: usize,
    seed: u64,
) -> anyhow::Result<Vec<Isometry3<f64>>> {
    let mut rng = SmallRng::seed_from_u64(seed);
    let (w, h) = (f64::from(intrinsics.width), f64::from(intrinsics.height));
    let (lo, hi) = board.outline();
    let board_area = (hi.x - lo.x) * (hi.y - lo.y);
    let outline = [(lo.x, lo.y), (hi.x, lo.y), (hi.x, hi.y), (lo.x, hi.y)];
    let center = board.center();
    (0..n)
        .map(|k| {
            let (cell_x, cell_y) = ((k % 3) as f64, (k / 3 % 3) as f64);
            for _ in 0..100_000 {
                let fill: f64 = rng.gen_range(0.2..0.7);
                let tilt = 50f64.to_radians();
                let rotation = UnitQuaternion::from_euler_angles(
                    rng.gen_range(-tilt..tilt),
                    rng.gen_range(-tilt..tilt),
                    rng.gen_range(-25f64..25.0).to_radians(),
                );
                let pixel = Point2::new((cell_x + rng.gen::<f64>()) * w / 3.0, (cell_y + rng.gen::<f64>()) * h / 3.0);
                let Ok(ray) = intrinsics.unproject(pixel) else { continue };
                // Fronto-parallel, the board would cover `fill` of the image at this depth.
                let depth = (intrinsics.fx * intrinsics.fy * board_area / (fill * w * h)).sqrt();
                let target = ray.into_inner() * (depth / ray.z);
                let pose = Isometry3::from_parts(Translation3::from(target - rotation * center.coords), rotation);
                let in_camera: Vec<Point3<f64>> = outline.iter().map(|&(x, y)| pose * Point3::new(x, y, 0.0)).collect();
                // Not so close and steep that one end looks twice the size of the other (as a held board never does,
                // and where the detectors lose accuracy).
                let depths = in_camera.iter().map(|p| p.coords.norm());
                let (near, far) = depths.fold((f64::INFINITY, 0f64), |(n, f), d| (n.min(d), f.max(d)));
                if far > MAX_DEPTH_RATIO * near {
                    continue;
                }
                let corners: Option<Vec<Point2<f64>>> = in_camera.iter().map(|p| intrinsics.project(p).ok()).collect();
                let Some(corners) = corners else { continue };
                let margin = 0.02 * w;
                let inside =
                    corners.iter().all(|c| c.x > margin && c.y > margin && c.x < w - margin && c.y < h - margin);
                let area = (0..4)
                    .map(|i| {
                        let (a, b) = (corners[i], corners[(i + 1) % 4]);
                        a.x * b.y - b.x * a.y
                    })
                    .sum::<f64>()
                    .abs()
                    / 2.0;
                // The board's face (towards its -z) must look at the camera, not edge-on.
                let facing = (rotation * Vector3::z()).dot(&target.normalize());
                if inside && (0.2..=0.7).contains(&(area / (w * h))) && facing > 0.57 {
                    return Ok(pose);
                }
            }
            anyhow::bail!("no calibration pose found for image region {k} (cell {cell_x}, {cell_y}) of {n}")
        })
        .collect()
}
