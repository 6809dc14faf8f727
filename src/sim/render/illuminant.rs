//! The light's colour and the camera's exposure, applied in linear light to what the renderer computes: a webcam
//! whose white balance and exposure were set under one light and that then sees another. The renderer's colours are
//! what the camera delivers under the neutral light (6500 K); another colour temperature is the Planckian radiator's
//! white as linear sRGB (CIE 1931 chromaticity by Kim et al.'s cubic fit, 1667..25000 K) over the neutral one's, at
//! the same luminance; fluorescent tubes add green; the exposure scales everything by 2^EV. Then the camera encodes
//! sRGB again, clipping at its white.

use crate::vision::white_balance::{linear_to_srgb, srgb_to_linear};

/// The light a photo is taken under, against the neutral light the renderer's colours are defined in (a
/// scenario's `[light]`: every key optional).
#[derive(Clone, Copy, Debug, PartialEq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Illuminant {
    /// Colour temperature of the light (K); 6500 is neutral, lower is warmer (a desk lamp is 2700).
    pub kelvin: f64,
    /// Extra green, at the same luminance (0.15: 15 % more, the tint of fluorescent tubes).
    pub green_tint: f64,
    /// Exposure against the neutral light's (stops; -1 is half the light).
    pub exposure_ev: f64,
}

impl Default for Illuminant {
    fn default() -> Illuminant {
        Illuminant::NEUTRAL
    }
}

impl Illuminant {
    /// The light the renderer's colours are defined in.
    pub const NEUTRAL: Illuminant = Illuminant { kelvin: NEUTRAL_K, green_tint: 0.0, exposure_ev: 0.0 };

    /// A light of colour temperature `kelvin` at the neutral light's luminance.
    pub fn kelvin(kelvin: f64) -> Illuminant {
        Illuminant { kelvin, ..Illuminant::NEUTRAL }
    }

    /// Cool-white fluorescent tubes: 4100 K with a green tint.
    pub fn fluorescent() -> Illuminant {
        Illuminant { kelvin: 4100.0, green_tint: 0.15, exposure_ev: 0.0 }
    }

    /// The same light, `ev` stops brighter (negative: darker).
    pub fn with_exposure_ev(self, ev: f64) -> Illuminant {
        Illuminant { exposure_ev: ev, ..self }
    }

    /// What is wrong with it for rendering, if anything: the key and the reason.
    pub fn problem(&self) -> Option<(&'static str, String)> {
        if !(self.kelvin.is_finite() && (1667.0..=25000.0).contains(&self.kelvin)) {
            return Some(("kelvin", format!("{}: must be within 1667..25000 K", self.kelvin)));
        }
        if !(self.green_tint.is_finite() && (-0.5..=1.0).contains(&self.green_tint)) {
            return Some(("green_tint", format!("{}: must be within -0.5..1", self.green_tint)));
        }
        if !(self.exposure_ev.is_finite() && (-6.0..=3.0).contains(&self.exposure_ev)) {
            return Some(("exposure_ev", format!("{}: must be within -6..3 stops", self.exposure_ev)));
        }
        None
    }

    /// Whether it changes nothing.
    pub fn is_neutral(&self) -> bool {
        self.gains_rgb() == [1.0; 3]
    }

    /// The per-channel gains (R, G, B) in linear light against the neutral light.
    pub fn gains_rgb(&self) -> [f64; 3] {
        // Exactly the neutral light: exactly no change (no rounding through the black body's colour).
        if *self == Illuminant::NEUTRAL {
            return [1.0; 3];
        }
        let (light, neutral) = (planck_rgb(self.kelvin), planck_rgb(NEUTRAL_K));
        let mut g: [f64; 3] = std::array::from_fn(|c| light[c] / neutral[c]);
        g[1] *= 1.0 + self.green_tint;
        let y = LUMA[0] * g[0] + LUMA[1] * g[1] + LUMA[2] * g[2];
        let scale = self.exposure_ev.exp2() / y;
        g.map(|x| x * scale)
    }
}

/// The neutral light's colour temperature (K).
const NEUTRAL_K: f64 = 6500.0;
/// Rec. 709 luminance weights.
const LUMA: [f64; 3] = [0.2126, 0.7152, 0.0722];

/// CIE 1931 xy of a Planckian radiator at `kelvin` (Kim et al. 2002, valid 1667..25000 K).
fn planck_xy(kelvin: f64) -> (f64, f64) {
    let t = kelvin.clamp(1667.0, 25000.0);
    let (t1, t2, t3) = (1e3 / t, 1e6 / (t * t), 1e9 / (t * t * t));
    let x = if t <= 4000.0 {
        -0.266_123_9 * t3 - 0.234_358_9 * t2 + 0.877_695_6 * t1 + 0.179_910
    } else {
        -3.025_846_9 * t3 + 2.107_037_9 * t2 + 0.222_634_7 * t1 + 0.240_390
    };
    let y = if t <= 2222.0 {
        -1.106_381_4 * x.powi(3) - 1.348_110_20 * x * x + 2.185_558_32 * x - 0.202_196_83
    } else if t <= 4000.0 {
        -0.954_947_6 * x.powi(3) - 1.374_185_93 * x * x + 2.091_370_15 * x - 0.167_488_67
    } else {
        3.081_758_0 * x.powi(3) - 5.873_386_70 * x * x + 3.751_129_97 * x - 0.370_014_83
    };
    (x, y)
}

/// Linear sRGB of a Planckian radiator's white at luminance 1.
fn planck_rgb(kelvin: f64) -> [f64; 3] {
    let (x, y) = planck_xy(kelvin);
    let xyz = [x / y, 1.0, (1.0 - x - y) / y];
    // XYZ to linear sRGB (IEC 61966-2-1).
    let m = [[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]];
    m.map(|row| row[0] * xyz[0] + row[1] * xyz[1] + row[2] * xyz[2])
}

/// Per channel, what the camera delivers (8-bit scale, before its noise) for what the renderer computed under the
/// neutral light: sampled finely and interpolated, since a frame has a million pixels.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct ToneTables {
    /// In R, G, B order; entry k is the output for input k / STEPS_PER_LEVEL.
    tables: [Vec<f32>; 3],
}

/// Table entries per 8-bit level, and the highest input level tabulated (bright surfaces compute above 255).
const STEPS_PER_LEVEL: f32 = 8.0;
const MAX_LEVEL: f32 = 320.0;

impl ToneTables {
    pub fn new(illuminant: &Illuminant) -> ToneTables {
        let gains = illuminant.gains_rgb();
        let n = (MAX_LEVEL * STEPS_PER_LEVEL) as usize + 2;
        let table = |g: f64| -> Vec<f32> {
            (0..n)
                .map(|k| {
                    let v = f64::from(k as f32 / STEPS_PER_LEVEL) / 255.0;
                    (linear_to_srgb((g * srgb_to_linear(v)).min(1.0)) * 255.0) as f32
                })
                .collect()
        };
        ToneTables { tables: gains.map(table) }
    }

    /// An RGB value (8-bit scale) under the light.
    #[inline]
    pub fn apply(&self, rgb: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|c| {
            let x = (rgb[c].clamp(0.0, MAX_LEVEL)) * STEPS_PER_LEVEL;
            let (k, f) = (x as usize, x.fract());
            let t = &self.tables[c];
            t[k] + (t[k + 1] - t[k]) * f
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temperatures_warm_and_cool_at_the_same_luminance() {
        let warm = Illuminant::kelvin(2700.0).gains_rgb();
        let cool = Illuminant::kelvin(7500.0).gains_rgb();
        assert!(warm[0] > 1.5 && warm[2] < 0.3, "{warm:?}");
        assert!(cool[0] < 1.0 && cool[2] > 1.0, "{cool:?}");
        for g in [warm, cool, Illuminant::fluorescent().gains_rgb()] {
            assert!((LUMA[0] * g[0] + LUMA[1] * g[1] + LUMA[2] * g[2] - 1.0).abs() < 1e-12);
        }
        let dark = Illuminant::kelvin(6500.0).with_exposure_ev(-1.0).gains_rgb();
        assert!(dark.iter().all(|g| (g - 0.5).abs() < 1e-12), "{dark:?}");
        assert!(Illuminant::NEUTRAL.is_neutral());
        // Kim et al.'s fit at 6500 K against the published locus (0.3135, 0.3237).
        let (x, y) = planck_xy(6500.0);
        assert!((x - 0.3135).abs() < 5e-4 && (y - 0.3237).abs() < 5e-4, "{x} {y}");
    }

    #[test]
    fn tone_tables_match_the_direct_computation() {
        let light = Illuminant::kelvin(3000.0).with_exposure_ev(-0.7);
        let (tables, gains) = (ToneTables::new(&light), light.gains_rgb());
        for v in [0.0f32, 3.3, 26.0, 117.5, 200.2, 254.9, 270.0] {
            let got = tables.apply([v; 3]);
            for c in 0..3 {
                let want = linear_to_srgb((gains[c] * srgb_to_linear(f64::from(v) / 255.0)).min(1.0)) * 255.0;
                assert!((f64::from(got[c]) - want).abs() < 0.02, "{v} channel {c}: {} vs {want}", got[c]);
            }
        }
    }
}
