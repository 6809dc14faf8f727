//! A live camera's own automatic exposure and white balance, turned off once they have settled: a webcam left on
//! auto changes its exposure and colours with what is on the board (a red ball under it, the arm's shadow), which no
//! fixed colour range can follow. The board corrects what the room's light does; the camera must hold still.
//!
//! The decisions (what to ask the camera, whether it took it, whether its photos have settled) are pure functions
//! of what the camera answers, behind [`Controls`], so that they are testable without a camera.

use opencv::prelude::*;
use opencv::videoio;
use serde::Serialize;

/// How long a freshly opened camera is left on auto to settle before its values are kept (s).
pub const AUTO_SETTLE_S: f64 = 1.0;
/// After the change, photos are thrown away until this many in a row agree in brightness within
/// [`STEADY_SHARE`], for at most [`MAX_STEADY_FRAMES`] photos.
pub const STEADY_FRAMES: usize = 3;
pub const STEADY_SHARE: f64 = 0.01;
pub const MAX_STEADY_FRAMES: usize = 60;
/// OpenCV's V4L2 backend passes V4L2's own values for auto exposure (`V4L2_CID_EXPOSURE_AUTO`'s menu): manual.
pub const AUTO_EXPOSURE_MANUAL: f64 = 1.0;

/// A camera control that changes the colours or the brightness of its photos.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Control {
    AutoExposure,
    Exposure,
    Gain,
    AutoWhiteBalance,
    WhiteBalanceTemperature,
}

impl Control {
    /// OpenCV's property for it.
    pub fn property(self) -> i32 {
        match self {
            Control::AutoExposure => videoio::CAP_PROP_AUTO_EXPOSURE,
            Control::Exposure => videoio::CAP_PROP_EXPOSURE,
            Control::Gain => videoio::CAP_PROP_GAIN,
            Control::AutoWhiteBalance => videoio::CAP_PROP_AUTO_WB,
            Control::WhiteBalanceTemperature => videoio::CAP_PROP_WB_TEMPERATURE,
        }
    }
}

/// What a camera lets the cell do with its controls.
pub trait Controls {
    /// The control's present value; None if the camera has no such control.
    fn get(&mut self, control: Control) -> Option<f64>;
    /// Asks for a value; whether the camera said it took it.
    fn set(&mut self, control: Control, value: f64) -> bool;
}

/// OpenCV's capture: its V4L2 backend answers -1 for a control the camera lacks; errors are refusals.
impl Controls for videoio::VideoCapture {
    fn get(&mut self, control: Control) -> Option<f64> {
        let v = VideoCaptureTraitConst::get(self, control.property()).ok()?;
        (v.is_finite() && v >= 0.0).then_some(v)
    }

    fn set(&mut self, control: Control, value: f64) -> bool {
        VideoCaptureTrait::set(self, control.property(), value).unwrap_or(false)
    }
}

/// One control asked for, and what the camera did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Outcome {
    pub control: Control,
    /// What it was on auto, what was asked, and what it reads after.
    pub before: Option<f64>,
    pub asked: f64,
    pub after: Option<f64>,
    /// The camera said yes and reads the value asked for.
    pub accepted: bool,
}

/// What was done to the camera's automatic controls, for the run report.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CameraSettings {
    /// Left on auto this long before the values were kept (s).
    pub settle_s: f64,
    pub controls: Vec<Outcome>,
    /// Whether exposure and white balance hold still now (false: refused, or the camera has no such control).
    pub exposure_locked: bool,
    pub white_balance_locked: bool,
    /// Photos thrown away after the change while the camera settled, and whether it did within the limit.
    pub discarded_frames: usize,
    pub steady: bool,
}

impl CameraSettings {
    /// In words: what the camera accepted and what it refused.
    pub fn summary(&self) -> Vec<String> {
        let mut lines: Vec<String> = self
            .controls
            .iter()
            .map(|o| {
                let was = o.before.map_or("-".into(), |v| format!("{v}"));
                let now = o.after.map_or("-".into(), |v| format!("{v}"));
                let verdict = if o.accepted { "accepted" } else { "refused" };
                format!("camera: {:?} {was} -> asked {} -> reads {now}: {verdict}", o.control, o.asked)
            })
            .collect();
        if !self.exposure_locked {
            lines.push("camera: auto exposure stays on (refused or absent): brightness may drift between photos; the board's white reference corrects it per photo".into());
        }
        if !self.white_balance_locked {
            lines.push("camera: auto white balance stays on (refused or absent): colours may drift between photos; the board's white reference corrects them per photo".into());
        }
        if !self.steady {
            lines.push(format!(
                "camera: photos still changed in brightness after {} thrown away",
                self.discarded_frames
            ));
        }
        lines
    }
}

/// What to ask, in order, of a camera whose automatic controls read `settled` (as [`Controls::get`] after
/// [`AUTO_SETTLE_S`] on auto): auto off first, then the values auto had settled on written back (a camera may reset
/// them on leaving auto). Controls the camera lacks are not asked for.
pub fn lock_plan(settled: impl Fn(Control) -> Option<f64>) -> Vec<(Control, f64)> {
    let mut plan = Vec::new();
    if settled(Control::AutoExposure).is_some() {
        plan.push((Control::AutoExposure, AUTO_EXPOSURE_MANUAL));
        for c in [Control::Exposure, Control::Gain] {
            if let Some(v) = settled(c) {
                plan.push((c, v));
            }
        }
    }
    if settled(Control::AutoWhiteBalance).is_some() {
        plan.push((Control::AutoWhiteBalance, 0.0));
        if let Some(v) = settled(Control::WhiteBalanceTemperature) {
            plan.push((Control::WhiteBalanceTemperature, v));
        }
    }
    plan
}

/// Turns the camera's auto exposure and white balance off, keeping the values they settled on; what it accepted.
/// Frames are not taken here: see [`steady`].
pub fn lock(camera: &mut dyn Controls) -> (Vec<Outcome>, bool, bool) {
    let before: Vec<(Control, Option<f64>)> = [
        Control::AutoExposure,
        Control::Exposure,
        Control::Gain,
        Control::AutoWhiteBalance,
        Control::WhiteBalanceTemperature,
    ]
    .into_iter()
    .map(|c| (c, camera.get(c)))
    .collect();
    let settled = |c: Control| before.iter().find(|b| b.0 == c).and_then(|b| b.1);
    let outcomes: Vec<Outcome> = lock_plan(settled)
        .into_iter()
        .map(|(control, asked)| {
            let said = camera.set(control, asked);
            let after = camera.get(control);
            // Drivers round to their step: within half a percent (or half a unit) is what was asked.
            let close = after.is_some_and(|a| (a - asked).abs() <= (0.005 * asked.abs()).max(0.5));
            Outcome { control, before: settled(control), asked, after, accepted: said && close }
        })
        .collect();
    let took = |c: Control| outcomes.iter().any(|o| o.control == c && o.accepted);
    let (exposure, white) = (took(Control::AutoExposure), took(Control::AutoWhiteBalance));
    (outcomes, exposure, white)
}

/// Whether photos whose mean brightness were `means` (oldest first) have settled: the last [`STEADY_FRAMES`] agree
/// within [`STEADY_SHARE`] of their mean.
pub fn steady(means: &[f64]) -> bool {
    let Some(last) = means.len().checked_sub(STEADY_FRAMES).map(|k| &means[k..]) else { return false };
    let mean = last.iter().sum::<f64>() / last.len() as f64;
    last.iter().all(|m| (m - mean).abs() <= STEADY_SHARE * mean.max(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steadiness_needs_three_agreeing_photos() {
        assert!(!steady(&[100.0, 100.0]));
        assert!(!steady(&[80.0, 90.0, 100.0]));
        assert!(steady(&[60.0, 100.0, 100.5, 99.6]));
    }

    #[test]
    fn the_plan_turns_auto_off_first_and_keeps_the_settled_values() {
        let all = |c: Control| match c {
            Control::AutoExposure => Some(3.0),
            Control::Exposure => Some(156.0),
            Control::Gain => Some(12.0),
            Control::AutoWhiteBalance => Some(1.0),
            Control::WhiteBalanceTemperature => Some(4600.0),
        };
        assert_eq!(
            lock_plan(all),
            vec![
                (Control::AutoExposure, AUTO_EXPOSURE_MANUAL),
                (Control::Exposure, 156.0),
                (Control::Gain, 12.0),
                (Control::AutoWhiteBalance, 0.0),
                (Control::WhiteBalanceTemperature, 4600.0),
            ]
        );
        // A camera without auto white balance is not asked about it.
        let no_wb = |c: Control| all(c).filter(|_| !matches!(c, Control::AutoWhiteBalance));
        assert_eq!(lock_plan(no_wb).len(), 3);
        assert!(lock_plan(|_| None).is_empty());
    }
}
