//! Colour ranges learned from photos of balls on the board, instead of typed: the balls are found as saturated
//! circles (whatever their colour), their pixels brought to the registration's light, grouped into the named colours
//! and each colour given the hue range of its balls with margins that keep every pair of colours apart.

use super::color::HsvTable;
use super::detect::{Detector, Kind};
use super::localize::Localizer;
use super::white_balance::{BoardLight, WhiteBalance};
use super::VisionError;
use crate::config::{ColorConfig, Config};
use nalgebra::{Point2, Point3};
use opencv::core::{Mat, Vec3b};
use opencv::prelude::*;
use std::fmt;

/// What learning returns: its value, or why the photos and names could not teach the colours.
pub type Result<T, E = LearnError> = std::result::Result<T, E>;

/// Why colours could not be learned.
#[derive(Debug)]
pub enum LearnError {
    /// The photos and the colours named do not go together (unknown or repeated names, too few or too many balls,
    /// two colours too alike to tell apart): the reason in words.
    Refused(String),
    /// A photo could not be searched.
    Vision(VisionError),
}

impl fmt::Display for LearnError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LearnError::Refused(why) => f.write_str(why),
            LearnError::Vision(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for LearnError {}

impl From<VisionError> for LearnError {
    fn from(e: VisionError) -> Self {
        LearnError::Vision(e)
    }
}

impl From<opencv::Error> for LearnError {
    fn from(e: opencv::Error) -> Self {
        LearnError::Vision(VisionError::OpenCv(e))
    }
}

/// A ball's pixels are at least this saturated and this bright (OpenCV's 0..255): the board's white and black squares
/// and the shadows on them are not. The learned ranges start no lower.
const MIN_S: u8 = 60;
const MIN_V: u8 = 40;
/// The part of a ball's disc sampled (of its radius): its edge mixes with the board.
const INNER: f64 = 0.6;
/// The share of a colour's pixels at each end of its hue, saturation and value left out as outliers.
const OUTLIERS: f64 = 0.01;
/// Room added beyond a colour's hues (OpenCV hue units, 0..179), at most: less where a neighbouring colour is near.
const HUE_MARGIN: i64 = 6;
/// Room below a colour's saturation and value: balls are darker and paler on their shaded side than in the photos.
const SV_MARGIN: f64 = 0.35;
/// Two colours whose hues come nearer than this (OpenCV hue units) cannot be told apart.
const MIN_HUE_GAP: i64 = 3;

/// One ball found in a learning photo.
#[derive(Clone, Debug)]
pub struct Blob {
    /// Which photo (index into the photos given).
    pub photo: usize,
    pub pixel: Point2<f64>,
    pub radius_px: f64,
    /// On the board (mm, the board's own frame), with a registration.
    pub board_mm: Option<Point2<f64>>,
    /// The median hue, saturation and value of its inner pixels (in the registration's light).
    pub hsv: [u8; 3],
    /// Its inner pixels' HSV.
    samples: Vec<[u8; 3]>,
}

/// One colour learned: its balls and the ranges proposed for it.
#[derive(Clone, Debug)]
pub struct Learned {
    pub name: String,
    /// Indices into [`Learning::blobs`].
    pub blobs: Vec<usize>,
    /// [h_lo, s_lo, v_lo, h_hi, s_hi, v_hi] as in the config (two when the hues go round through 0).
    pub hsv: Vec<[i64; 6]>,
    /// The hues of its balls' pixels, their middle share (1st..99th percentile; lo > hi when round through 0).
    pub core_hue: [i64; 2],
}

/// What was learned from a set of photos.
#[derive(Clone, Debug)]
pub struct Learning {
    pub blobs: Vec<Blob>,
    pub colors: Vec<Learned>,
    /// Per photo, how its light was corrected (None: the board was not measured).
    pub white_balance: Vec<Option<WhiteBalance>>,
}

/// How the balls say which colour they are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Naming {
    /// Every named colour is on the board, in any order and number: the balls are grouped by colour and the groups
    /// matched to the names by the hues of the colours' present ranges.
    AnyOrder,
    /// One ball of each named colour per photo, in the order named along the board's x axis (the ball nearest the
    /// board's origin corner in x first).
    ByPosition,
}

/// The balls in `photos` (BGR, as the camera takes them), found whatever their colour.
pub fn find_blobs(
    config: &Config,
    localizer: Localizer,
    reference: Option<BoardLight>,
    photos: &[Mat],
) -> Result<(Vec<Blob>, Vec<Option<WhiteBalance>>)> {
    let saturated = ColorConfig {
        name: "saturated".into(),
        hsv: vec![[0, MIN_S.into(), MIN_V.into(), 179, 255, 255]],
        ..config.colors[0].clone()
    };
    let any = Config { colors: vec![saturated], ..config.clone() };
    let detector = Detector::new(&any, Some(localizer), true).with_reference(reference);
    let board_from_robot = config.robot_from_board().inverse();
    let table = HsvTable::default();
    let (mut blobs, mut balances) = (Vec::new(), Vec::new());
    for (k, bgr) in photos.iter().enumerate() {
        let frame = detector.detect(bgr)?;
        let map = frame.white_balance.as_ref().and_then(WhiteBalance::map);
        for d in frame.detections.iter().filter(|d| d.kind == Kind::Ball) {
            let r = d.radius_px * INNER;
            let mut samples = Vec::new();
            let (y0, y1) =
                ((d.pixel.y - r).floor().max(0.0) as i32, ((d.pixel.y + r).ceil() as i32).min(bgr.rows() - 1));
            for y in y0..=y1 {
                let row = bgr.at_row::<Vec3b>(y)?;
                let (x0, x1) =
                    ((d.pixel.x - r).floor().max(0.0) as usize, ((d.pixel.x + r).ceil() as usize).min(row.len() - 1));
                for (x, px) in row.iter().enumerate().take(x1 + 1).skip(x0) {
                    if (x as f64 - d.pixel.x).hypot(f64::from(y) - d.pixel.y) > r {
                        continue;
                    }
                    let px = map.as_ref().map_or(px.0, |m| m.apply(px.0));
                    let (s, v) = table.sv(px);
                    if s >= MIN_S && v >= MIN_V {
                        samples.push([table.h(px), s, v]);
                    }
                }
            }
            if samples.len() < 10 {
                continue;
            }
            let board_mm = d.robot_mm.map(|p| (board_from_robot * Point3::new(p.x, p.y, 0.0)).xy());
            let hsv = [circular_median(samples.iter().map(|s| s[0])), median(&samples, 1), median(&samples, 2)];
            blobs.push(Blob { photo: k, pixel: d.pixel, radius_px: d.radius_px, board_mm, hsv, samples });
        }
        balances.push(frame.white_balance);
    }
    Ok((blobs, balances))
}

/// Learns the ranges of the colours `names` (configured colours) from `photos`.
pub fn learn(
    config: &Config,
    localizer: Localizer,
    reference: Option<BoardLight>,
    photos: &[Mat],
    names: &[String],
    naming: Naming,
) -> Result<Learning> {
    let bad = LearnError::Refused;
    let configured: Vec<&ColorConfig> = names
        .iter()
        .map(|n| {
            config.colors.iter().find(|c| &c.name == n).ok_or_else(|| {
                let known: Vec<&str> = config.colors.iter().map(|c| c.name.as_str()).collect();
                bad(format!("`{n}` is not a configured colour (the config has {})", known.join(", ")))
            })
        })
        .collect::<Result<_>>()?;
    if names.iter().enumerate().any(|(i, n)| names[..i].contains(n)) {
        return Err(bad(format!("a colour is named twice in {}", names.join(","))));
    }
    let (blobs, white_balance) = find_blobs(config, localizer, reference, photos)?;
    let groups = match naming {
        Naming::ByPosition => by_position(&blobs, photos.len(), names)?,
        Naming::AnyOrder => {
            if blobs.len() < names.len() {
                return Err(bad(format!(
                    "{} ball(s) found in the photos but {} colours named: each colour needs at least one ball on the \
                     board, apart from the others",
                    blobs.len(),
                    names.len()
                )));
            }
            let clusters = cluster(&blobs, names.len());
            match_names(&blobs, clusters, &configured)
        }
    };
    let mut colors: Vec<Learned> = names
        .iter()
        .zip(groups)
        .map(|(name, members)| {
            let hues: Vec<u8> = members.iter().flat_map(|&b| blobs[b].samples.iter().map(|s| s[0])).collect();
            Learned { name: name.clone(), core_hue: hue_core(&hues), blobs: members, hsv: Vec::new() }
        })
        .collect();
    let margins = hue_margins(&colors)?;
    for (c, (below, above)) in colors.iter_mut().zip(margins) {
        let pixels: Vec<[u8; 3]> = c.blobs.iter().flat_map(|&b| blobs[b].samples.iter().copied()).collect();
        let low = |k: usize| {
            let lo = f64::from(percentile(&pixels, k, OUTLIERS));
            i64::from(if k == 1 { MIN_S } else { MIN_V }).max((lo * (1.0 - SV_MARGIN)).round() as i64)
        };
        let (s_lo, v_lo) = (low(1), low(2));
        let (h_lo, h_hi) = (c.core_hue[0] - below, c.core_hue[1] + above);
        c.hsv = if h_lo > h_hi || h_lo < 0 || h_hi > 179 {
            // Round through 0: as two ranges.
            let (lo, hi) = (h_lo.rem_euclid(180), h_hi.rem_euclid(180));
            vec![[0, s_lo, v_lo, hi, 255, 255], [lo, s_lo, v_lo, 179, 255, 255]]
        } else {
            vec![[h_lo, s_lo, v_lo, h_hi, 255, 255]]
        };
    }
    Ok(Learning { blobs, colors, white_balance })
}

/// How the learned ranges detect the balls they were learned from, in one photo.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Check {
    pub photo: usize,
    /// Balls learned from in this photo, those detected (as balls, within half their radius), and of those the ones
    /// with their colour.
    pub balls: usize,
    pub found: usize,
    pub right: usize,
    /// Detections that are none of the balls.
    pub other: usize,
}

impl Learning {
    /// `config`'s colours with the learned ranges in place of theirs (the others kept).
    pub fn colors(&self, config: &Config) -> Vec<ColorConfig> {
        let mut colors = config.colors.clone();
        for c in &mut colors {
            if let Some(l) = self.colors.iter().find(|l| l.name == c.name) {
                c.hsv = l.hsv.clone();
            }
        }
        colors
    }

    /// The colour learned for a ball (index into `blobs`).
    pub fn color_of(&self, blob: usize) -> Option<&str> {
        self.colors.iter().find(|c| c.blobs.contains(&blob)).map(|c| c.name.as_str())
    }

    /// The detector of `config` with the learned ranges run on the photos learned from, against the balls found.
    pub fn check(
        &self,
        config: &Config,
        localizer: Localizer,
        reference: Option<BoardLight>,
        photos: &[Mat],
    ) -> Result<Vec<Check>> {
        let learned = Config { colors: self.colors(config), ..config.clone() };
        let detector = Detector::new(&learned, Some(localizer), true).with_reference(reference);
        let mut checks = Vec::new();
        for (k, bgr) in photos.iter().enumerate() {
            let frame = detector.detect(bgr)?;
            let mut used = vec![false; frame.detections.len()];
            let mut check = Check { photo: k, balls: 0, found: 0, right: 0, other: 0 };
            for (b, blob) in self.blobs.iter().enumerate().filter(|(_, b)| b.photo == k) {
                check.balls += 1;
                let near = frame
                    .detections
                    .iter()
                    .position(|d| d.kind == Kind::Ball && (d.pixel - blob.pixel).norm() < 0.5 * blob.radius_px);
                if let Some(i) = near {
                    used[i] = true;
                    check.found += 1;
                    check.right += usize::from(Some(frame.detections[i].color.as_str()) == self.color_of(b));
                }
            }
            check.other = used.iter().filter(|u| !**u).count();
            checks.push(check);
        }
        Ok(checks)
    }
}

/// One ball per named colour in each photo, named in order along the board's x axis.
fn by_position(blobs: &[Blob], photos: usize, names: &[String]) -> Result<Vec<Vec<usize>>> {
    let mut groups = vec![Vec::new(); names.len()];
    for photo in 0..photos {
        let mut here: Vec<usize> = (0..blobs.len()).filter(|&b| blobs[b].photo == photo).collect();
        if here.len() != names.len() {
            return Err(LearnError::Refused(format!(
                "photo {}: {} ball(s) found but {} colours named; by position, each photo must show exactly one ball of \
                 each named colour",
                photo + 1,
                here.len(),
                names.len()
            )));
        }
        let x = |b: usize| blobs[b].board_mm.map_or(blobs[b].pixel.x, |p| p.x);
        here.sort_by(|&a, &b| x(a).total_cmp(&x(b)));
        for (g, b) in groups.iter_mut().zip(here) {
            g.push(b);
        }
    }
    Ok(groups)
}

/// Hue distance on OpenCV's circle of 180.
fn hue_distance(a: u8, b: u8) -> i64 {
    let d = (i64::from(a) - i64::from(b)).rem_euclid(180);
    d.min(180 - d)
}

/// How unlike two balls' colours are: hue first, then saturation and value (which shading moves more).
fn unlike(a: &Blob, b: &Blob) -> f64 {
    let ds = (f64::from(a.hsv[1]) - f64::from(b.hsv[1])).abs();
    let dv = (f64::from(a.hsv[2]) - f64::from(b.hsv[2])).abs();
    hue_distance(a.hsv[0], b.hsv[0]) as f64 + ds / 8.0 + dv / 16.0
}

/// The balls grouped into `k` colours: agglomerative, the two groups whose farthest members are nearest merged first.
fn cluster(blobs: &[Blob], k: usize) -> Vec<Vec<usize>> {
    let mut groups: Vec<Vec<usize>> = (0..blobs.len()).map(|b| vec![b]).collect();
    let apart = |a: &[usize], b: &[usize]| {
        a.iter().flat_map(|&i| b.iter().map(move |&j| unlike(&blobs[i], &blobs[j]))).fold(0.0, f64::max)
    };
    while groups.len() > k {
        let mut best = (f64::INFINITY, 0, 1);
        for i in 0..groups.len() {
            for j in i + 1..groups.len() {
                let d = apart(&groups[i], &groups[j]);
                if d < best.0 {
                    best = (d, i, j);
                }
            }
        }
        let merged = groups.swap_remove(best.2);
        groups[best.1].extend(merged);
    }
    groups
}

/// The groups in the order of `colors`: the assignment whose groups' hues are nearest, in total, the middle hues of
/// the colours' present ranges.
fn match_names(blobs: &[Blob], groups: Vec<Vec<usize>>, colors: &[&ColorConfig]) -> Vec<Vec<usize>> {
    let hue_of_group: Vec<u8> = groups.iter().map(|g| circular_median(g.iter().map(|&b| blobs[b].hsv[0]))).collect();
    let hue_of_color: Vec<u8> = colors
        .iter()
        .map(|c| circular_median(c.hsv.iter().flat_map(|r| (r[0].clamp(0, 179)..=r[3].clamp(0, 179)).map(|h| h as u8))))
        .collect();
    // Small (a handful of colours): every assignment is tried.
    let mut best: (i64, Vec<usize>) = (i64::MAX, Vec::new());
    permutations(groups.len(), &mut Vec::new(), &mut |order: &[usize]| {
        let cost = order.iter().enumerate().map(|(c, &g)| hue_distance(hue_of_group[g], hue_of_color[c])).sum();
        if cost < best.0 {
            best = (cost, order.to_vec());
        }
    });
    let mut groups: Vec<Option<Vec<usize>>> = groups.into_iter().map(Some).collect();
    best.1.iter().map(|&g| groups[g].take().unwrap_or_default()).collect()
}

/// Calls `f` with every ordering of 0..n.
fn permutations(n: usize, prefix: &mut Vec<usize>, f: &mut dyn FnMut(&[usize])) {
    if prefix.len() == n {
        return f(prefix);
    }
    for i in 0..n {
        if !prefix.contains(&i) {
            prefix.push(i);
            permutations(n, prefix, f);
            prefix.pop();
        }
    }
}

/// The middle share of hues going round the circle: [lo, hi] with lo > hi when it passes through 0.
fn hue_core(hues: &[u8]) -> [i64; 2] {
    let centre = i64::from(circular_median(hues.iter().copied()));
    // Shifted so that the centre is at 90, the spread does not pass through 0.
    let mut shifted: Vec<i64> = hues.iter().map(|&h| (i64::from(h) - centre + 90).rem_euclid(180)).collect();
    shifted.sort_unstable();
    let at = |q: f64| shifted[((shifted.len() - 1) as f64 * q).round() as usize];
    let back = |h: i64| (h + centre - 90).rem_euclid(180);
    [back(at(OUTLIERS)), back(at(1.0 - OUTLIERS))]
}

/// The width of a hue core (hue units), going round through 0 if it does.
fn core_width([lo, hi]: [i64; 2]) -> i64 {
    (hi - lo).rem_euclid(180)
}

/// Per colour, the room below and above its hues: [`HUE_MARGIN`], or less so that neighbouring colours' ranges
/// share no hue. Refused, naming both, when two colours' hues overlap or nearly.
fn hue_margins(colors: &[Learned]) -> Result<Vec<(i64, i64)>> {
    let mut margins = vec![(HUE_MARGIN, HUE_MARGIN); colors.len()];
    for (i, a) in colors.iter().enumerate() {
        for (j, b) in colors.iter().enumerate().skip(i + 1) {
            // The gaps from a's top to b's bottom and from b's top to a's bottom, round the circle.
            let up = (b.core_hue[0] - a.core_hue[1]).rem_euclid(180);
            let down = (a.core_hue[0] - b.core_hue[1]).rem_euclid(180);
            // Apart, the two gaps and the two cores go once round the circle.
            let overlap = up + down + core_width(a.core_hue) + core_width(b.core_hue) != 180;
            let gap = up.min(down);
            if overlap || gap < MIN_HUE_GAP {
                return Err(LearnError::Refused(format!(
                    "`{}` and `{}` overlap: their balls' hues are {}..{} and {}..{} (OpenCV's 0..179, the middle 98% \
                     of their pixels in the registration's light), too near to tell apart; check that the balls were \
                     named right, or use balls of more distinct colours",
                    a.name, b.name, a.core_hue[0], a.core_hue[1], b.core_hue[0], b.core_hue[1]
                )));
            }
            let room = (gap - 1) / 2;
            if up <= down {
                margins[i].1 = margins[i].1.min(room);
                margins[j].0 = margins[j].0.min(room);
            } else {
                margins[j].1 = margins[j].1.min(room);
                margins[i].0 = margins[i].0.min(room);
            }
        }
    }
    Ok(margins)
}

/// The median of hues on the circle (the one whose summed distance to the others is least).
fn circular_median(hues: impl Iterator<Item = u8>) -> u8 {
    let mut count = [0usize; 180];
    for h in hues {
        count[usize::from(h % 180)] += 1;
    }
    let cost = |c: usize| -> usize { (0..180).map(|h| count[h] * hue_distance(c as u8, h as u8) as usize).sum() };
    (0..180).min_by_key(|&c| cost(c)).unwrap_or(0) as u8
}

/// The median of channel `k` of HSV samples.
fn median(samples: &[[u8; 3]], k: usize) -> u8 {
    percentile(samples, k, 0.5)
}

/// The `q` quantile of channel `k` of HSV samples (not empty).
fn percentile(samples: &[[u8; 3]], k: usize, q: f64) -> u8 {
    let mut v: Vec<u8> = samples.iter().map(|s| s[k]).collect();
    v.sort_unstable();
    v.get(((v.len().max(1) - 1) as f64 * q).round() as usize).copied().unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn learned(name: &str, core_hue: [i64; 2]) -> Learned {
        Learned { name: name.into(), blobs: Vec::new(), hsv: Vec::new(), core_hue }
    }

    #[test]
    fn hue_cores_go_round_through_zero() {
        let reds: Vec<u8> = (0..100).map(|i| [176, 177, 178, 179, 0, 1, 2, 3][i % 8]).collect();
        assert_eq!(hue_core(&reds), [176, 3]);
        assert_eq!(core_width([176, 3]), 7);
        let greens: Vec<u8> = (0..100).map(|i| 55 + (i % 10) as u8).collect();
        assert_eq!(hue_core(&greens), [55, 64]);
    }

    #[test]
    fn margins_keep_neighbours_apart_and_overlaps_are_refused() {
        // Red round 0, orange just above it: 5 units apart, two units of room each side.
        let m =
            hue_margins(&[learned("red", [175, 4]), learned("orange", [9, 16]), learned("green", [50, 70])]).unwrap();
        assert_eq!(m[0], (HUE_MARGIN, 2));
        assert_eq!(m[1], (2, HUE_MARGIN));
        assert_eq!(m[2], (HUE_MARGIN, HUE_MARGIN));
        assert!(4 + m[0].1 < 9 - m[1].0);
        let e = hue_margins(&[learned("red", [175, 8]), learned("orange", [6, 16])]).unwrap_err();
        assert!(e.to_string().contains("`red` and `orange` overlap"), "{e}");
        // One inside the other, round 0.
        assert!(hue_margins(&[learned("a", [170, 10]), learned("b", [178, 2])]).is_err());
    }
}
