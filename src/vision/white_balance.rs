//! Colours that hold under another light, with the board as the white reference.
//!
//! Every photo the cell uses shows the board, whose white and black squares are known once the camera is registered.
//! Their colour in the registration photo is stored with the registration (the reference); in each later photo they
//! are measured again (a few pixels of each square's inner part, robust to objects lying on some squares and to
//! clipped pixels), and the photo is mapped back to the reference's light: per channel an affine map in linear light
//! that takes this photo's black and white to the reference's (a gain, plus the black level). The map is folded into
//! the colour classification as three 256-entry tables, so the configured HSV ranges keep meaning the colours they
//! meant when the camera was registered.

use super::board::Pattern;
use super::{Result, VisionError};
use crate::projection::{Camera, Intrinsics};
use nalgebra::{Isometry3, Point3};
use opencv::core::{self, Mat};
use opencv::prelude::*;
use serde::Serialize;

/// sRGB's decoding: an encoded level (0..1) to linear light. Webcams deliver sRGB-encoded pixels.
pub fn srgb_to_linear(v: f64) -> f64 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

/// sRGB's encoding: linear light to an encoded level (0..1 for 0..1).
pub fn linear_to_srgb(l: f64) -> f64 {
    if l <= 0.003_130_8 {
        12.92 * l
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    }
}

/// One square of the board as a photo shows it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SquareLight {
    /// (a, b): the square from board x = a * square to (a + 1) * square, y likewise; (-1, -1) is a corner square.
    pub square: [i32; 2],
    /// Whether it is one of the white squares (the brighter colour of square in the photo).
    pub white: bool,
    /// Its inner part's level in linear light (0..1), R, G, B; 1 where it was clipped (the level is unknown).
    pub rgb: [f64; 3],
}

/// The light on the board as one photo shows it: every square in view.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct BoardLight {
    pub squares: Vec<SquareLight>,
}

impl BoardLight {
    /// The median level of the white (or black) squares, per channel (R, G, B; linear light).
    pub fn median_rgb(&self, white: bool) -> [f64; 3] {
        std::array::from_fn(|c| {
            let mut v: Vec<f64> = self.squares.iter().filter(|s| s.white == white).map(|s| s.rgb[c]).collect();
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(0.0)
        })
    }

    /// Whether any channel of the white squares is clipped in most of them.
    pub fn white_clipped(&self) -> [bool; 3] {
        std::array::from_fn(|c| {
            let white: Vec<&SquareLight> = self.squares.iter().filter(|s| s.white).collect();
            white.iter().filter(|s| s.rgb[c] >= 1.0).count() * 2 > white.len()
        })
    }
}

/// One photo's board: every square's light, and per square and channel the level's uncertainty (relative).
#[derive(Clone, Debug, PartialEq)]
pub struct BoardMeasurement {
    pub light: BoardLight,
    rel_sigma: Vec<[f64; 3]>,
}

/// Pixels at or above this 8-bit level may be clipped: their true level is unknown.
const CLIP_LEVEL: u8 = 250;
/// Samples per square side: a grid of SIDE x SIDE points over the square's inner part...
const SIDE: usize = 4;
/// ...from this fraction of the square to one minus it (away from its edges, blurred and anti-aliased).
const INNER_FROM: f64 = 0.2;
/// At least this many squares of each colour must be seen to measure the board, or compared to measure a gain.
const MIN_SQUARES: usize = 4;
/// A square is marked clipped when its upper middle sample is, so its level may be a little below the clipping
/// level (relative, linear light).
const CLIP_SLACK: f64 = 0.03;

/// One square of the board as a registered camera sees it.
#[derive(Clone, Debug, PartialEq)]
struct Square {
    square: [i32; 2],
    /// Byte offsets of the sampled pixels in the photo's BGR data.
    offsets: Vec<usize>,
}

/// Where a registered camera sees the inner parts of the board's squares: the pixels sampled in each square.
#[derive(Clone, Debug, PartialEq)]
pub struct BoardSampler {
    width: i32,
    height: i32,
    squares: Vec<Square>,
}

impl BoardSampler {
    /// The sampled pixels of every square of `pattern` (its squares reach one square beyond the inner corners) seen
    /// by a camera at `camera_from_board`; points outside the photo are left out.
    pub fn new(intrinsics: &Intrinsics, camera_from_board: &Isometry3<f64>, pattern: &Pattern) -> BoardSampler {
        let camera = Camera { intrinsics: *intrinsics, camera_from_world: *camera_from_board };
        let (w, h) = (intrinsics.width as i32, intrinsics.height as i32);
        let s = pattern.square_mm;
        let step = (1.0 - 2.0 * INNER_FROM) / (SIDE - 1) as f64;
        let mut squares = Vec::new();
        for b in -1..pattern.rows as i32 {
            for a in -1..pattern.cols as i32 {
                let mut offsets = Vec::with_capacity(SIDE * SIDE);
                for j in 0..SIDE {
                    for i in 0..SIDE {
                        let x = (f64::from(a) + INNER_FROM + step * i as f64) * s;
                        let y = (f64::from(b) + INNER_FROM + step * j as f64) * s;
                        let Ok(px) = camera.project_world(&Point3::new(x, y, 0.0)) else { continue };
                        let (u, v) = (px.x.round(), px.y.round());
                        if u >= 0.0 && v >= 0.0 && u < f64::from(w) && v < f64::from(h) {
                            offsets.push(3 * (v as usize * w as usize + u as usize));
                        }
                    }
                }
                if offsets.len() * 2 > SIDE * SIDE {
                    squares.push(Square { square: [a, b], offsets });
                }
            }
        }
        BoardSampler { width: w, height: h, squares }
    }

    /// The board's light in an 8-bit BGR photo of the size the sampler was made for; None if too few squares are in
    /// view. The white squares are whichever colour of square is brighter, so either way of printing works.
    ///
    /// Each square gives per channel the mean of its middle samples (robust to an object covering part of it) and
    /// how uncertain that is; a channel whose upper middle sample is clipped is marked clipped.
    pub fn measure(&self, bgr: &Mat) -> Result<Option<BoardMeasurement>> {
        let size = bgr.size()?;
        if bgr.typ() != core::CV_8UC3 {
            return Err(VisionError::NotColour);
        }
        if (size.width, size.height) != (self.width, self.height) {
            return Err(VisionError::SizeMismatch {
                photo: (size.width as u32, size.height as u32),
                calibration: (self.width as u32, self.height as u32),
            });
        }
        let data = super::photo::pixel_bytes(bgr)?;
        let decode = decode_table();
        let mut light = BoardLight { squares: Vec::with_capacity(self.squares.len()) };
        let mut rel_sigma = Vec::with_capacity(self.squares.len());
        let mut channel = [0u8; SIDE * SIDE];
        for sq in &self.squares {
            let n = sq.offsets.len();
            let (mut rgb, mut sigma) = ([0.0; 3], [0.0; 3]);
            for (c, bgr_index) in [2usize, 1, 0].into_iter().enumerate() {
                for (k, &o) in sq.offsets.iter().enumerate() {
                    channel[k] = data[o + bgr_index];
                }
                let v = &mut channel[..n];
                v.sort_unstable();
                let (q1, q3) = (n / 4, n - 1 - n / 4);
                let middle = &v[q1..=q3];
                let level = middle.iter().map(|&x| decode[usize::from(x)]).sum::<f64>() / middle.len() as f64;
                // The interquartile range of a normal sample is 1.35 sigma; the mean of the middle half of n
                // samples is about 1.2 / sqrt(n) sigma from the truth.
                let spread = (decode[usize::from(v[q3])] - decode[usize::from(v[q1])]).max(decode[1]) / 1.35;
                sigma[c] = 1.2 * spread / (n as f64).sqrt() / level.max(decode[1]);
                rgb[c] = if v[q3] >= CLIP_LEVEL { 1.0 } else { level };
            }
            light.squares.push(SquareLight { square: sq.square, white: false, rgb });
            rel_sigma.push(sigma);
        }
        let brightness = |even: bool| {
            let mut b: Vec<f64> =
                light.squares.iter().filter(|s| is_even(s.square) == even).map(|s| luminance(&s.rgb)).collect();
            b.sort_by(f64::total_cmp);
            (b.len(), b.get(b.len() / 2).copied().unwrap_or(0.0))
        };
        let ((n_even, even), (n_odd, odd)) = (brightness(true), brightness(false));
        if n_even.min(n_odd) < MIN_SQUARES {
            return Ok(None);
        }
        for s in &mut light.squares {
            s.white = is_even(s.square) == (even > odd);
        }
        Ok(Some(BoardMeasurement { light, rel_sigma }))
    }
}

/// Whether square (a, b) has a + b even.
fn is_even([a, b]: [i32; 2]) -> bool {
    (a + b).rem_euclid(2) == 0
}

/// The board's light in a photo of a camera registered at `camera_from_board` (as registering stores it); None if too
/// little of the board is in view.
pub fn board_light_of(
    bgr: &Mat,
    intrinsics: &Intrinsics,
    camera_from_board: &Isometry3<f64>,
    pattern: &Pattern,
) -> Result<Option<BoardLight>> {
    Ok(BoardSampler::new(intrinsics, camera_from_board, pattern).measure(bgr)?.map(|m| m.light))
}

/// What registering should say about the reference it stores: channels whose white is clipped in the registration
/// photo cannot be corrected from the white later.
pub fn reference_warnings(light: &BoardLight) -> Vec<String> {
    (0..3)
        .filter(|&c| light.white_clipped()[c])
        .map(|c| {
            format!(
                "the board's white is clipped in {} in this photo: later photos are corrected in {0} from the black \
                 squares only; lower the exposure or the light and register again",
                CHANNELS[c]
            )
        })
        .collect()
}

/// The typical ratio among `ratios` (each with its relative uncertainty), at least `at_least`: groups are the ratios
/// within a window of a few uncertainties (MIN_WINDOW..MAX_WINDOW) of each other; the largest group is taken, or with
/// `brightest`, the brightest group at least half as large. Shadows and objects move squares away from what the
/// light alone did, but not together, so those squares form the largest group; on white squares shadows only
/// darken, so the brightest large group is theirs. The result is the mean of the ratios around the group's centre.
/// None without MIN_SQUARES ratios or a group of MIN_GROUP.
fn typical_ratio(ratios: &mut [(f64, f64)], brightest: bool, at_least: f64) -> Option<f64> {
    if ratios.len() < MIN_SQUARES {
        return None;
    }
    let mut sigmas: Vec<f64> = ratios.iter().map(|r| r.1).collect();
    sigmas.sort_by(f64::total_cmp);
    // Squares partly covered spread widely: the uncertainty of the cleanest quarter sets the window.
    let half = (WINDOW_SIGMAS * sigmas[sigmas.len() / 4]).clamp(MIN_WINDOW, MAX_WINDOW);
    ratios.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = ratios.len();
    let mut groups = Vec::with_capacity(n);
    let mut j = 0;
    for i in 0..n {
        j = j.max(i);
        while j + 1 < n && ratios[j + 1].0 <= ratios[i].0 * (1.0 + 2.0 * half) {
            j += 1;
        }
        groups.push((i, j));
    }
    let mean = |from: usize, to: usize| ratios[from..=to].iter().map(|r| r.0).sum::<f64>() / (to + 1 - from) as f64;
    let largest = groups.iter().map(|&(i, j)| j + 1 - i).max().unwrap_or(0);
    let needed = if brightest { largest.div_ceil(2) } else { largest }.max(MIN_GROUP);
    let &(i, j) = groups.iter().rev().find(|&&(i, j)| j + 1 - i >= needed && mean(i, j) >= at_least)?;
    let centre = mean(i, j);
    let near: Vec<f64> = ratios.iter().map(|r| r.0).filter(|r| (r / centre - 1.0).abs() <= half).collect();
    Some(near.iter().sum::<f64>() / near.len() as f64)
}

/// The smallest group of squares that can tell the light.
const MIN_GROUP: usize = 3;
/// A group of ratios spans this many times the squares' typical uncertainty on either side of its centre...
const WINDOW_SIGMAS: f64 = 2.5;
/// ...and at least this, at most that (relative).
const MIN_WINDOW: f64 = 0.015;
const MAX_WINDOW: f64 = 0.2;

/// Rec. 709 luminance of linear R, G, B.
fn luminance(rgb: &[f64; 3]) -> f64 {
    0.2126 * rgb[0] + 0.7152 * rgb[1] + 0.0722 * rgb[2]
}

/// Linear light of every 8-bit sRGB level.
fn decode_table() -> &'static [f64; 256] {
    static TABLE: std::sync::OnceLock<[f64; 256]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| std::array::from_fn(|i| srgb_to_linear(i as f64 / 255.0)))
}

/// A correction within this of the identity (gain, and offset in linear light) is no correction: measuring the
/// same light twice differs by noise, and neutral light must classify exactly as without any correction.
const DEAD_BAND_GAIN: f64 = 0.02;
const DEAD_BAND_OFFSET: f64 = 0.002;
/// A channel that needs more gain than this (4 stops) is too dark to trust: its noise and quantization are amplified
/// as much. A judgement: a webcam's noise in the dark is worse than the simulator's, which finds every ball up to
/// 5 stops darker.
pub const MAX_TRUSTED_GAIN: f64 = 16.0;
/// Black squares darker than this (linear; about 3 of 255 encoded) are lost in the sensor's floor.
const MIN_BLACK: f64 = 0.001;

/// How a photo is brought back to the registration photo's light.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WhiteBalance {
    /// Per channel (R, G, B): the gain in linear light that maps this photo's board to the reference's.
    pub gains_rgb: [f64; 3],
    /// Per channel: what is added after the gain (linear light), so black maps to the reference's black.
    pub offsets_rgb: [f64; 3],
    /// This photo's exposure against the reference's (stops; negative is darker).
    pub exposure_ev: f64,
    /// The median white and black squares of this photo (linear light, R, G, B).
    pub white_rgb: [f64; 3],
    pub black_rgb: [f64; 3],
    /// What the photo is brought back to.
    pub reference: Reference,
    /// Whether the photo is corrected at all (not within the noise of the identity).
    pub applied: bool,
    /// Why the colours of this photo cannot be trusted (clipping, too dark); empty if they can.
    pub warnings: Vec<String>,
}

/// What a photo is brought back to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Reference {
    /// The board's light stored with the registration.
    #[serde(rename = "registration")]
    Stored,
    /// No stored light (a registration made before it was stored): the photo is used as it is.
    Neutral,
}

const CHANNELS: [&str; 3] = ["red", "green", "blue"];

impl WhiteBalance {
    /// The correction that brings a photo whose board measured `m` to the `reference` light (none: the photo's own,
    /// so nothing changes). Per channel, the typical ratio of each white square to the same square in the reference
    /// and likewise of the black squares give this photo's white and black in the reference's terms; the map is the
    /// affine one in linear light through both. Where the white is clipped, a gain through zero from the black.
    pub fn new(m: &BoardMeasurement, reference: Option<&BoardLight>) -> WhiteBalance {
        let (white_rgb, black_rgb) = (m.light.median_rgb(true), m.light.median_rgb(false));
        let mut wb = WhiteBalance {
            gains_rgb: [1.0; 3],
            offsets_rgb: [0.0; 3],
            exposure_ev: 0.0,
            white_rgb,
            black_rgb,
            reference: if reference.is_some() { Reference::Stored } else { Reference::Neutral },
            applied: false,
            warnings: Vec::new(),
        };
        let Some(reference) = reference else {
            for c in (0..3).filter(|&c| m.light.white_clipped()[c]) {
                wb.warnings.push(clipped_warning(c));
            }
            return wb;
        };
        let (ref_white, ref_black) = (mean_rgb(reference, true), mean_rgb(reference, false));
        for c in 0..3 {
            let (mut white, mut black, mut clipped) = (Vec::new(), Vec::new(), Vec::new());
            for (s, sigma) in m.light.squares.iter().zip(&m.rel_sigma) {
                let Some(r) = reference.squares.iter().find(|r| r.square == s.square && r.white == s.white) else {
                    continue;
                };
                if r.rgb[c] >= 1.0 || r.rgb[c] <= 0.0 {
                    continue;
                }
                if s.rgb[c] >= 1.0 {
                    // Clipped here: the light is at least what brings this square to the clipping level.
                    if s.white {
                        clipped.push(decode_table()[usize::from(CLIP_LEVEL)] / r.rgb[c]);
                    }
                } else {
                    let ratio = (s.rgb[c] / r.rgb[c], sigma[c] * std::f64::consts::SQRT_2);
                    if s.white {
                        white.push(ratio)
                    } else {
                        black.push(ratio)
                    }
                }
            }
            // The white squares left unclipped are the dimmer ones and the shadowed ones: the light is no less than
            // the clipped squares say (from the dimmest of them, give or take the noise around the clipping level).
            clipped.sort_by(|a, b| b.total_cmp(a));
            let at_least = clipped.get(clipped.len() / 10).map_or(0.0, |b| b * (1.0 - CLIP_SLACK));
            let white_ratio = typical_ratio(&mut white, true, at_least);
            let black_ratio = typical_ratio(&mut black, false, 0.0).filter(|_| ref_black[c] > MIN_BLACK);
            match (white_ratio, black_ratio) {
                (Some(w), k) => {
                    let (w, k) = (w * ref_white[c], k.unwrap_or(w) * ref_black[c]);
                    if w - k > 1e-4 {
                        wb.gains_rgb[c] = (ref_white[c] - ref_black[c]) / (w - k);
                        wb.offsets_rgb[c] = ref_black[c] - wb.gains_rgb[c] * k;
                    }
                }
                (None, Some(k)) => wb.gains_rgb[c] = 1.0 / k,
                (None, None) => {}
            }
            if white_ratio.is_none() && !clipped.is_empty() {
                wb.warnings.push(clipped_warning(c));
            }
            if wb.gains_rgb[c] > MAX_TRUSTED_GAIN {
                wb.warnings.push(format!(
                    "the board is too dark in {} (it needs {:.1}x the light): colours cannot be trusted",
                    CHANNELS[c], wb.gains_rgb[c]
                ));
            }
        }
        if black_rgb.iter().all(|&x| x <= MIN_BLACK) && ref_black.iter().any(|&x| x > MIN_BLACK) {
            wb.warnings.push("the board's black squares are lost in the sensor's floor: the photo is too dark".into());
        }
        let weight = [0.2126, 0.7152, 0.0722];
        let span = |g: [f64; 3]| -> f64 { (0..3).map(|c| weight[c] * (ref_white[c] - ref_black[c]) / g[c]).sum() };
        let (here, there) = (span(wb.gains_rgb), span([1.0; 3]));
        wb.exposure_ev = if here > 0.0 && there > 0.0 { (here / there).log2() } else { 0.0 };
        wb.applied = (0..3)
            .any(|c| (wb.gains_rgb[c] - 1.0).abs() > DEAD_BAND_GAIN || wb.offsets_rgb[c].abs() > DEAD_BAND_OFFSET);
        if wb.gains_rgb.iter().any(|&g| g > MAX_TRUSTED_GAIN) {
            // Gains that large come from a board mostly covered or in the dark: amplifying by them would invent
            // colours, so the photo is classified as it is (and the warning says why).
            wb.applied = false;
        }
        wb
    }

    /// The per-channel tables that apply the correction to 8-bit pixels; None when it is not applied.
    pub fn map(&self) -> Option<ChannelMap> {
        self.applied.then(|| ChannelMap::affine(self.gains_rgb, self.offsets_rgb))
    }
}

fn clipped_warning(c: usize) -> String {
    format!(
        "the board's white is clipped in {}: overexposed, or the light is strongly {0}; that channel's gain comes from \
         the black squares and bright colours cannot be trusted",
        CHANNELS[c]
    )
}

/// The mean level of a reference's white (or black) squares that are not clipped, per channel.
fn mean_rgb(light: &BoardLight, white: bool) -> [f64; 3] {
    std::array::from_fn(|c| {
        let v: Vec<f64> =
            light.squares.iter().filter(|s| s.white == white && s.rgb[c] < 1.0).map(|s| s.rgb[c]).collect();
        if v.is_empty() {
            1.0
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    })
}

/// Three 256-entry tables, one per channel, that map an 8-bit BGR pixel to the reference's light.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChannelMap {
    /// In B, G, R order, as the pixels are stored.
    tables: [[u8; 256]; 3],
}

impl ChannelMap {
    /// The tables of `out = gain * in + offset` per channel (R, G, B) in linear light, sRGB-encoded both sides.
    pub fn affine(gains_rgb: [f64; 3], offsets_rgb: [f64; 3]) -> ChannelMap {
        let decode = decode_table();
        let table = |c: usize| -> [u8; 256] {
            std::array::from_fn(|i| {
                let l = (gains_rgb[c] * decode[i] + offsets_rgb[c]).clamp(0.0, 1.0);
                (linear_to_srgb(l) * 255.0).round() as u8
            })
        };
        ChannelMap { tables: [table(2), table(1), table(0)] }
    }

    /// The identity: every level maps to itself.
    pub fn identity() -> ChannelMap {
        let same: [u8; 256] = std::array::from_fn(|i| i as u8);
        ChannelMap { tables: [same; 3] }
    }

    /// A BGR pixel in the reference's light.
    #[inline]
    pub fn apply(&self, [b, g, r]: [u8; 3]) -> [u8; 3] {
        [self.tables[0][usize::from(b)], self.tables[1][usize::from(g)], self.tables[2][usize::from(r)]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_round_trips_every_level() {
        for i in 0..=255u8 {
            let back = (linear_to_srgb(srgb_to_linear(f64::from(i) / 255.0)) * 255.0).round() as u8;
            assert_eq!(back, i);
        }
        assert_eq!(ChannelMap::affine([1.0; 3], [0.0; 3]), ChannelMap::identity());
    }

    #[test]
    fn the_typical_ratio_is_the_brightest_large_group() {
        // Twelve squares only the light changed (0.5 +- noise), eight darkened by shadows by assorted amounts, three
        // under objects.
        let mut v: Vec<(f64, f64)> = (0..12).map(|i| (0.5 + 0.001 * f64::from(i % 3), 0.004)).collect();
        v.extend((0..8).map(|i| (0.3 + 0.02 * f64::from(i), 0.004)));
        v.extend([(0.9, 0.004), (1.3, 0.004), (0.1, 0.004)]);
        let t = typical_ratio(&mut v, false, 0.0).unwrap();
        assert!((t - 0.501).abs() < 1e-3, "{t}");
        assert_eq!(typical_ratio(&mut [(1.0, 0.0); 3], false, 0.0), None);
    }

    /// A board of 12 white and 12 black squares with a lamp's gradient across it.
    fn board(gain: [f64; 3], shadowed: &[usize]) -> BoardMeasurement {
        let squares = (0..24)
            .map(|i| {
                let white = i % 2 == 0;
                let gradient = 0.85 + 0.3 * i as f64 / 24.0;
                let shade = if shadowed.contains(&i) { 0.7 } else { 1.0 };
                let level = if white { 0.7 } else { 0.01 };
                SquareLight {
                    square: [i as i32, 0],
                    white,
                    rgb: std::array::from_fn(|c| (level * gradient * shade * gain[c]).min(1.0)),
                }
            })
            .collect();
        BoardMeasurement { light: BoardLight { squares }, rel_sigma: vec![[0.003; 3]; 24] }
    }

    #[test]
    fn a_darker_warmer_photo_is_mapped_back_despite_shadows() {
        let reference = board([1.0; 3], &[]).light;
        let light = [1.4, 0.8, 0.25].map(|g| g * 0.5);
        let wb = WhiteBalance::new(&board(light, &[0, 3, 4, 8, 9, 14]), Some(&reference));
        for ((gain, offset), l) in wb.gains_rgb.iter().zip(wb.offsets_rgb).zip(light) {
            assert!((gain - 1.0 / l).abs() < 1e-9, "{wb:?}");
            assert!(offset.abs() < 1e-9, "{wb:?}");
        }
        let y = 0.2126 * 0.7 + 0.7152 * 0.4 + 0.0722 * 0.125f64;
        assert!((wb.exposure_ev - y.log2()).abs() < 1e-3, "{wb:?}");
        assert!(wb.applied && wb.warnings.is_empty(), "{wb:?}");
        // Without a reference nothing changes.
        let own = WhiteBalance::new(&board(light, &[]), None);
        assert_eq!((own.gains_rgb, own.applied, own.exposure_ev), ([1.0; 3], false, 0.0));
        // The same light again is no correction.
        assert!(!WhiteBalance::new(&board([1.0; 3], &[2, 5]), Some(&reference)).applied);
    }

    #[test]
    fn a_clipped_white_falls_back_on_the_black_and_says_so() {
        let reference = board([1.0; 3], &[]).light;
        let wb = WhiteBalance::new(&board([2.0, 1.0, 1.0], &[]), Some(&reference));
        assert!((wb.gains_rgb[0] - 0.5).abs() < 1e-9, "{wb:?}");
        assert!(wb.warnings.iter().any(|w| w.contains("clipped in red")), "{wb:?}");
        // Blue at a twentieth of the reference needs over 4 stops of gain.
        let dark = WhiteBalance::new(&board([1.0, 1.0, 0.05], &[]), Some(&reference));
        assert!(dark.warnings.iter().any(|w| w.contains("too dark in blue")), "{dark:?}");
    }
}
