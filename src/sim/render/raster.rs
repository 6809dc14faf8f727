//! The pixel side of rendering: 8-bit BGR images, the per-subsample viewing rays of a camera, sensor noise and the
//! two-thread row-band loop every pass runs on.

use crate::projection::Intrinsics;
use nalgebra::{Point2, Rotation3};
use opencv::core::{Mat, Scalar, CV_8UC3};
use opencv::prelude::*;
use rand::rngs::SmallRng;
use rand::{Rng, RngCore, SeedableRng};
use std::path::Path;

/// An 8-bit BGR image, rows top to bottom, as OpenCV stores a `CV_8UC3` Mat.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    /// width * height * 3 bytes, B, G, R per pixel.
    pub bgr: Vec<u8>,
}

impl Image {
    /// The B, G, R bytes of pixel (x, y).
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = 3 * (y as usize * self.width as usize + x as usize);
        [self.bgr[i], self.bgr[i + 1], self.bgr[i + 2]]
    }

    /// A copy as an OpenCV `CV_8UC3` Mat, for detection and for writing.
    pub fn to_mat(&self) -> opencv::Result<Mat> {
        let mut mat =
            Mat::new_rows_cols_with_default(self.height as i32, self.width as i32, CV_8UC3, Scalar::all(0.0))?;
        mat.data_bytes_mut()?.copy_from_slice(&self.bgr);
        Ok(mat)
    }

    /// Write the image as a PNG file.
    pub fn write_png(&self, path: &Path) -> anyhow::Result<()> {
        crate::vision::storage::write_png(path, &self.to_mat()?)
    }
}

/// Subsamples per pixel.
pub(super) const SAMPLES: usize = 4;

/// Rotated-grid subsample offsets from the pixel centre (pixels): four samples whose x and y positions are all
/// distinct, so near-horizontal and near-vertical edges get four coverage levels.
const SAMPLE_OFFSETS: [[f64; 2]; SAMPLES] = [[0.125, -0.375], [0.375, 0.125], [-0.125, 0.375], [-0.375, -0.125]];

/// A unit ray direction, or NaN where the pixel has no ray (outside the distortion model's valid region).
pub(super) type Dir = [f32; 3];

/// The SAMPLES viewing rays of every pixel (row-major, samples innermost), unprojected exactly through the camera
/// model and turned by `frame_from_camera` into the frame the scene is described in.
pub(super) fn sample_rays(intrinsics: &Intrinsics, frame_from_camera: &Rotation3<f64>) -> Vec<Dir> {
    let w = intrinsics.width as usize;
    let mut rays = vec![[0.0f32; 3]; w * intrinsics.height as usize * SAMPLES];
    par_rows(&mut rays, w * SAMPLES, |y, row| {
        for (i, ray) in row.iter_mut().enumerate() {
            let [dx, dy] = SAMPLE_OFFSETS[i % SAMPLES];
            let pixel = Point2::new((i / SAMPLES) as f64 + dx, y as f64 + dy);
            *ray = match intrinsics.unproject(pixel) {
                Ok(d) => (frame_from_camera * d.into_inner()).map(|v| v as f32).into(),
                Err(_) => [f32::NAN; 3],
            };
        }
    });
    rays
}

/// Run `f(row_index, row)` over the rows of `data` (rows of `row_len` items) in two bands on two threads.
pub(super) fn par_rows<T: Send>(data: &mut [T], row_len: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    par_bands(data, row_len, 2, f);
}

/// [`par_rows`] on `bands` threads.
pub(super) fn par_bands<T: Send>(data: &mut [T], row_len: usize, bands: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let rows = data.len() / row_len;
    let band_rows = rows.div_ceil(bands.max(1)).max(1);
    std::thread::scope(|s| {
        for (band, chunk) in data.chunks_mut(band_rows * row_len).enumerate() {
            let f = &f;
            s.spawn(move || {
                for (i, row) in chunk.chunks_mut(row_len).enumerate() {
                    f(band * band_rows + i, row);
                }
            });
        }
    });
}

/// Gaussian sensor noise: a table of standard normal samples indexed by random 16-bit numbers, so that a frame's
/// noise costs one fast random number per pixel. Deterministic for a seed, independent of the thread split.
#[derive(Clone)]
pub(super) struct Noise {
    sigma: f32,
    table: Vec<f32>,
}

impl Noise {
    pub fn new(sigma: f32) -> Noise {
        let mut rng = SmallRng::seed_from_u64(0x5eed_0f6a_55e5);
        // Box-Muller from a fixed stream: the table is the same in every run.
        let table = (0..1 << 16)
            .map(|_| {
                let u1: f32 = 1.0 - rng.gen::<f32>();
                let u2: f32 = rng.gen();
                (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
            })
            .collect();
        Noise { sigma, table }
    }

    /// The random stream of row `y` of a frame with noise seed `seed`.
    pub fn row_rng(seed: u64, y: usize) -> SmallRng {
        SmallRng::seed_from_u64(seed ^ (y as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15))
    }

    /// Add noise to an RGB value (0..255 scale) and write it as B, G, R bytes into `out`.
    pub fn write_bgr(&self, rng: &mut SmallRng, rgb: [f32; 3], out: &mut [u8]) {
        let r = rng.next_u64();
        for (c, o) in out.iter_mut().take(3).enumerate() {
            let n = self.table[(r >> (16 * c)) as usize & 0xffff] * self.sigma;
            // Round half up; the cast saturates below 0 and above 255 (and is much cheaper than f32::round).
            *o = (rgb[2 - c] + n + 0.5) as u8;
        }
    }
}
