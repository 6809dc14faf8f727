//! Colour masks from the config's HSV ranges, and the HSV spread of a region to help set those ranges.

use super::white_balance::ChannelMap;
use super::{Result, VisionError};
use crate::config::ColorConfig;
use opencv::core::{self, Mat, Rect, Scalar};
use opencv::imgproc;
use opencv::prelude::*;

/// OpenCV's 8-bit BGR to HSV (H 0..179), bit for bit: the same fixed-point tables as `cvtColor`'s `COLOR_BGR2HSV`,
/// so that ranges measured with OpenCV tools mean the same here.
#[derive(Clone, Debug)]
pub struct HsvTable {
    sdiv: [i32; 256],
    hdiv: [i32; 256],
}

const HSV_SHIFT: i32 = 12;

impl Default for HsvTable {
    fn default() -> Self {
        let mut t = HsvTable { sdiv: [0; 256], hdiv: [0; 256] };
        for i in 1..256 {
            t.sdiv[i] = ((255 << HSV_SHIFT) as f64 / i as f64).round() as i32;
            t.hdiv[i] = ((180 << HSV_SHIFT) as f64 / (6.0 * i as f64)).round() as i32;
        }
        t
    }
}

impl HsvTable {
    /// Saturation and value of a BGR pixel, without the hue (cheap: most of a board is unsaturated).
    #[inline]
    pub fn sv(&self, [b, g, r]: [u8; 3]) -> (u8, u8) {
        let v = b.max(g).max(r);
        let diff = i32::from(v - b.min(g).min(r));
        let s = (diff * self.sdiv[usize::from(v)] + (1 << (HSV_SHIFT - 1))) >> HSV_SHIFT;
        (s as u8, v)
    }

    /// Hue of a BGR pixel (0..179).
    #[inline]
    pub fn h(&self, [b, g, r]: [u8; 3]) -> u8 {
        let (b, g, r) = (i32::from(b), i32::from(g), i32::from(r));
        let v = b.max(g).max(r);
        let diff = v - b.min(g).min(r);
        let h = if v == r {
            g - b
        } else if v == g {
            b - r + 2 * diff
        } else {
            r - g + 4 * diff
        };
        let h = (h * self.hdiv[diff as usize] + (1 << (HSV_SHIFT - 1))) >> HSV_SHIFT;
        (if h < 0 { h + 180 } else { h }) as u8
    }
}

/// The configured colours as pixel classes: for each, its HSV ranges.
#[derive(Clone, Debug)]
pub struct Classifier {
    table: HsvTable,
    /// Per colour, its ranges as [h_lo, s_lo, v_lo, h_hi, s_hi, v_hi].
    ranges: Vec<Vec<[u8; 6]>>,
    /// No range admits a pixel below these.
    min_s: u8,
    min_v: u8,
}

impl Classifier {
    /// The classes of the config's colours (ranges were checked to be within 0..179 / 0..255 on load).
    pub fn new(colors: &[ColorConfig]) -> Classifier {
        let ranges: Vec<Vec<[u8; 6]>> =
            colors.iter().map(|c| c.hsv.iter().map(|r| r.map(|x| x.clamp(0, 255) as u8)).collect()).collect();
        let all = || ranges.iter().flatten();
        Classifier {
            table: HsvTable::default(),
            min_s: all().map(|r| r[1]).min().unwrap_or(255),
            min_v: all().map(|r| r[2]).min().unwrap_or(255),
            ranges,
        }
    }

    /// The first colour (index + 1) whose ranges hold a BGR pixel, or 0.
    #[inline]
    pub fn classify(&self, px: [u8; 3]) -> u8 {
        let (s, v) = self.table.sv(px);
        if s < self.min_s || v < self.min_v {
            return 0;
        }
        let h = self.table.h(px);
        let inside =
            |r: &[u8; 6]| (r[0]..=r[3]).contains(&h) && (r[1]..=r[4]).contains(&s) && (r[2]..=r[5]).contains(&v);
        self.ranges.iter().position(|rs| rs.iter().any(inside)).map_or(0, |k| k as u8 + 1)
    }
}

/// The masks of one photo inside a region of interest.
pub struct Masks {
    /// Where in the photo the masks lie.
    pub roi: Rect,
    /// `CV_8U`, ROI-sized: per pixel the index + 1 of the first configured colour whose ranges hold it, or 0.
    pub labels: Mat,
    /// Any colour, opened to drop specks and closed to fill small gaps, limited to the region.
    pub any: Mat,
}

/// The masks of `bgr` inside `roi`, keeping only pixels where `region` (ROI-sized, if given) is set; with `map`,
/// each pixel is first brought to the reference's light (three table look-ups in the same pass).
pub fn masks(
    bgr: &Mat,
    classifier: &Classifier,
    roi: Rect,
    region: Option<&Mat>,
    map: Option<&ChannelMap>,
) -> Result<Masks> {
    let mut labels = Mat::zeros(roi.height, roi.width, core::CV_8U)?.to_mat()?;
    let mut union = Mat::zeros(roi.height, roi.width, core::CV_8U)?.to_mat()?;
    match map {
        None => label(bgr, classifier, roi, region, &mut labels, &mut union, |px| px)?,
        Some(m) => label(bgr, classifier, roi, region, &mut labels, &mut union, |px| m.apply(px))?,
    }
    let kernel =
        imgproc::get_structuring_element(imgproc::MORPH_ELLIPSE, core::Size::new(3, 3), core::Point::new(-1, -1))?;
    let border = imgproc::morphology_default_border_value()?;
    let anchor = core::Point::new(-1, -1);
    let mut opened = Mat::default();
    imgproc::morphology_ex(
        &union,
        &mut opened,
        imgproc::MORPH_OPEN,
        &kernel,
        anchor,
        1,
        core::BORDER_CONSTANT,
        border,
    )?;
    let mut any = Mat::default();
    imgproc::morphology_ex(&opened, &mut any, imgproc::MORPH_CLOSE, &kernel, anchor, 1, core::BORDER_CONSTANT, border)?;
    Ok(Masks { roi, labels, any })
}

/// Classifies the pixels of `roi` (where `region` is set) after `light` into `labels`, and marks `union` where any
/// colour holds. Generic over `light` so that the uncorrected pass stays as fast as it was.
fn label(
    bgr: &Mat,
    classifier: &Classifier,
    roi: Rect,
    region: Option<&Mat>,
    labels: &mut Mat,
    union: &mut Mat,
    light: impl Fn([u8; 3]) -> [u8; 3],
) -> Result<()> {
    let (x0, w) = (roi.x as usize, roi.width as usize);
    for y in 0..roi.height {
        let src = &bgr.at_row::<core::Vec3b>(roi.y + y)?[x0..x0 + w];
        let keep = match region {
            Some(m) => Some(m.at_row::<u8>(y)?),
            None => None,
        };
        let out = labels.at_row_mut::<u8>(y)?;
        let set = union.at_row_mut::<u8>(y)?;
        for (x, px) in src.iter().enumerate() {
            if keep.is_none_or(|k| k[x] != 0) {
                out[x] = classifier.classify(light(px.0));
                set[x] = if out[x] != 0 { 255 } else { 0 };
            }
        }
    }
    Ok(())
}

/// The full-photo mask (255 where set) of colour `index`, for writing out while tuning ranges.
pub fn full_mask(masks: &Masks, index: usize, width: i32, height: i32) -> Result<Mat> {
    let mut full = Mat::zeros(height, width, core::CV_8U)?.to_mat()?;
    let mut dst = Mat::roi_mut(&mut full, masks.roi)?;
    let mut one = Mat::default();
    core::compare(&masks.labels, &Scalar::all(index as f64 + 1.0), &mut one, core::CMP_EQ)?;
    one.copy_to(&mut dst)?;
    Ok(full)
}

/// Percentiles of H, S and V over a region (OpenCV's scale).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HsvSpread {
    pub pixels: usize,
    /// [p5, p50, p95] of H, S, V.
    pub h: [u8; 3],
    pub s: [u8; 3],
    pub v: [u8; 3],
    /// Whether the hues straddle 0/179 (a red): then `h[0]` (p5) is above `h[2]` (p95), going round through 0.
    pub wraps: bool,
}

impl HsvSpread {
    /// A config `hsv` entry covering the middle 90% of the region with some room, split in two if it wraps.
    pub fn suggested_ranges(&self) -> Vec<[i64; 6]> {
        let widen = |lo: u8, hi: u8, by: i64, max: i64| ((i64::from(lo) - by).max(0), (i64::from(hi) + by).min(max));
        let (s_lo, s_hi) = widen(self.s[0], self.s[2], 30, 255);
        let (v_lo, v_hi) = widen(self.v[0], self.v[2], 40, 255);
        let (h_lo, h_hi) = (i64::from(self.h[0]) - 3, i64::from(self.h[2]) + 3);
        if self.wraps {
            return vec![[0, s_lo, v_lo, h_hi, s_hi, v_hi], [h_lo, s_lo, v_lo, 179, s_hi, v_hi]];
        }
        vec![[h_lo.max(0), s_lo, v_lo, h_hi.min(179), s_hi, v_hi]]
    }
}

/// The HSV spread of `rect` in `bgr`, brought to the reference's light by `map` if given.
pub fn hsv_spread(bgr: &Mat, rect: Rect, map: Option<&ChannelMap>) -> Result<HsvSpread> {
    let size = bgr.size()?;
    let inside = rect.x >= 0 && rect.y >= 0 && rect.width > 0 && rect.height > 0;
    let (right, bottom) = (i64::from(rect.x) + i64::from(rect.width), i64::from(rect.y) + i64::from(rect.height));
    if !inside || right > i64::from(size.width) || bottom > i64::from(size.height) {
        return Err(VisionError::Region {
            rect: (rect.x, rect.y, rect.width, rect.height),
            photo: (size.width, size.height),
        });
    }
    let table = HsvTable::default();
    let (mut hs, mut ss, mut vs) = (Vec::new(), Vec::new(), Vec::new());
    for y in rect.y..rect.y + rect.height {
        for px in &bgr.at_row::<core::Vec3b>(y)?[rect.x as usize..(rect.x + rect.width) as usize] {
            let px = map.map_or(px.0, |m| m.apply(px.0));
            let (s, v) = table.sv(px);
            hs.push(table.h(px));
            ss.push(s);
            vs.push(v);
        }
    }
    for v in [&mut hs, &mut ss, &mut vs] {
        v.sort_unstable();
    }
    let pct = |v: &[u8]| [v[v.len() * 5 / 100], v[v.len() / 2], v[(v.len() * 95 / 100).min(v.len() - 1)]];
    let h = hs;
    // Hues on both sides of 0/179: measure them shifted by 90 so the spread is contiguous.
    let straddles = pct(&h)[2] - pct(&h)[0] > 90;
    let h = if straddles {
        let mut shifted: Vec<u8> = h.iter().map(|&x| ((u16::from(x) + 90) % 180) as u8).collect();
        shifted.sort_unstable();
        pct(&shifted).map(|x| ((u16::from(x) + 90) % 180) as u8)
    } else {
        pct(&h)
    };
    let wraps = h[0] > h[2];
    Ok(HsvSpread { pixels: (rect.width * rect.height) as usize, h, s: pct(&ss), v: pct(&vs), wraps })
}
