//! The decisions about a live camera's automatic exposure and white balance, against cameras that answer as V4L2
//! webcams do: one that takes everything, one without auto white balance, one that says yes to an exposure and keeps
//! its own (a common UVC firmware habit), one that refuses to leave auto exposure. There is no camera here: these
//! cameras are models of drivers' answers, not drivers.

use sorter::camera::settings::{self, CameraSettings, Control, Controls, AUTO_EXPOSURE_MANUAL};
use std::collections::BTreeMap;

/// A camera's controls as a driver answers for them; `refuses` are never changed, `ignores` say yes but keep their
/// value.
struct ModelCamera {
    values: BTreeMap<&'static str, f64>,
    refuses: Vec<Control>,
    ignores: Vec<Control>,
    asked: Vec<(Control, f64)>,
}

fn key(c: Control) -> &'static str {
    match c {
        Control::AutoExposure => "auto_exposure",
        Control::Exposure => "exposure",
        Control::Gain => "gain",
        Control::AutoWhiteBalance => "auto_wb",
        Control::WhiteBalanceTemperature => "wb_temperature",
    }
}

impl ModelCamera {
    /// A webcam settled on auto: aperture-priority exposure (V4L2's 3) at 156 x 100 us, gain 12, auto white balance
    /// at 4600 K.
    fn webcam() -> ModelCamera {
        let values =
            [("auto_exposure", 3.0), ("exposure", 156.0), ("gain", 12.0), ("auto_wb", 1.0), ("wb_temperature", 4600.0)];
        ModelCamera {
            values: values.into_iter().collect(),
            refuses: Vec::new(),
            ignores: Vec::new(),
            asked: Vec::new(),
        }
    }
}

impl Controls for ModelCamera {
    fn get(&mut self, c: Control) -> Option<f64> {
        self.values.get(key(c)).copied()
    }

    fn set(&mut self, c: Control, v: f64) -> bool {
        self.asked.push((c, v));
        if self.refuses.contains(&c) || !self.values.contains_key(key(c)) {
            return false;
        }
        if !self.ignores.contains(&c) {
            // Leaving auto, this camera falls back to its default exposure until told otherwise.
            if c == Control::AutoExposure && (v - AUTO_EXPOSURE_MANUAL).abs() < 0.5 {
                self.values.insert("exposure", 250.0);
            }
            self.values.insert(key(c), v);
        }
        true
    }
}

fn outcome(s: &[settings::Outcome], c: Control) -> &settings::Outcome {
    s.iter().find(|o| o.control == c).unwrap()
}

#[test]
fn a_camera_that_takes_everything_is_locked_at_its_settled_values() {
    let mut cam = ModelCamera::webcam();
    let (outcomes, exposure, white) = settings::lock(&mut cam);
    assert!(exposure && white);
    assert!(outcomes.iter().all(|o| o.accepted), "{outcomes:?}");
    // Auto off first, then the settled exposure written back over the camera's default.
    assert_eq!(cam.asked[0], (Control::AutoExposure, AUTO_EXPOSURE_MANUAL));
    assert_eq!(cam.values["exposure"], 156.0);
    assert_eq!(cam.values["wb_temperature"], 4600.0);
    assert_eq!(cam.values["auto_wb"], 0.0);
    assert_eq!(outcome(&outcomes, Control::Exposure).before, Some(156.0));
}

#[test]
fn refusals_and_missing_controls_are_said() {
    // No auto white balance at all: not asked, and said to stay as it is.
    let mut cam = ModelCamera::webcam();
    cam.values.retain(|k, _| !k.starts_with("auto_wb") && !k.starts_with("wb_"));
    let (outcomes, exposure, white) = settings::lock(&mut cam);
    assert!(exposure && !white);
    assert!(cam.asked.iter().all(|a| !matches!(a.0, Control::AutoWhiteBalance | Control::WhiteBalanceTemperature)));
    let report = CameraSettings {
        settle_s: settings::AUTO_SETTLE_S,
        controls: outcomes,
        exposure_locked: exposure,
        white_balance_locked: white,
        discarded_frames: 4,
        steady: true,
    };
    let text = report.summary().join("\n");
    assert!(text.contains("auto white balance stays on"), "{text}");
    assert!(!text.contains("auto exposure stays on"), "{text}");

    // Says yes to an exposure and keeps its own: refused, by what it reads back.
    let mut cam = ModelCamera::webcam();
    cam.ignores.push(Control::Exposure);
    let (outcomes, _, _) = settings::lock(&mut cam);
    let e = outcome(&outcomes, Control::Exposure);
    assert!(!e.accepted && e.after == Some(250.0), "{e:?}");

    // Will not leave auto exposure.
    let mut cam = ModelCamera::webcam();
    cam.refuses.push(Control::AutoExposure);
    let (outcomes, exposure, white) = settings::lock(&mut cam);
    assert!(!exposure && white);
    assert!(!outcome(&outcomes, Control::AutoExposure).accepted);
    let json = serde_json::to_value(&outcomes).unwrap();
    assert_eq!(json[0]["control"], "auto_exposure");
    assert_eq!(json[0]["accepted"], false);
}

#[test]
fn photos_are_thrown_away_until_steady() {
    // Brightness after the change: the camera catching up over a few frames, then steady.
    let means = [40.0, 70.0, 92.0, 99.0, 100.0, 100.3, 99.8];
    let first_steady = (1..=means.len()).find(|&n| settings::steady(&means[..n]));
    assert_eq!(first_steady, Some(6), "the first three agreeing photos end at the sixth");
    assert!(!settings::steady(&[f64::NAN, 100.0, 100.0]), "a failed read is not steady");
}
