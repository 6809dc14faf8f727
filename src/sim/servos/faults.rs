//! Fault injection: the fault spec and its parser, the seeded generator that makes runs repeat, and the counts of
//! what was injected.

use std::fmt;
use std::str::FromStr;
use std::time::Duration;

/// Fault injection, parsed from a spec such as `drop=0.01,corrupt=0.01,delay=0.02:3ms,silent=13,seed=7`.
///
/// `drop` and `corrupt` (flip one bit) act on each byte in both directions at the given rate;
/// `delay=RATE:DURATION` holds a reply back by DURATION at RATE; `silent=ID` (repeatable) makes
/// that servo never answer (it still acts on instructions); `seed` makes it all reproducible.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Faults {
    /// Per-byte drop probability.
    pub drop: f64,
    /// Per-byte bit-flip probability.
    pub corrupt: f64,
    /// Per-reply delay probability.
    pub delay_rate: f64,
    /// How long a delayed reply is held.
    pub delay: Duration,
    /// Servos that never answer.
    pub silent: Vec<u8>,
    /// Seed of the fault generator.
    pub seed: u64,
}

/// A fault spec that could not be parsed; names the bad key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FaultSpecError(pub String);

impl fmt::Display for FaultSpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "bad fault spec: {}", self.0)
    }
}

impl std::error::Error for FaultSpecError {}

fn parse_rate(key: &str, v: &str) -> Result<f64, FaultSpecError> {
    v.parse::<f64>()
        .ok()
        .filter(|r| (0.0..=1.0).contains(r))
        .ok_or_else(|| FaultSpecError(format!("`{key}` needs a rate between 0 and 1, got `{v}`")))
}

fn parse_duration(key: &str, v: &str) -> Result<Duration, FaultSpecError> {
    let bad = || FaultSpecError(format!("`{key}` needs a duration like 3ms, 500us or 1s, got `{v}`"));
    let split = v.find(|c: char| !(c.is_ascii_digit() || c == '.')).ok_or_else(bad)?;
    let n: f64 = v[..split].parse().map_err(|_| bad())?;
    let scale = match &v[split..] {
        "s" => 1.0,
        "ms" => 1e-3,
        "us" => 1e-6,
        _ => return Err(bad()),
    };
    Ok(Duration::from_secs_f64(n * scale))
}

impl FromStr for Faults {
    type Err = FaultSpecError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let mut f = Faults::default();
        for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let (key, value) =
                item.split_once('=').ok_or_else(|| FaultSpecError(format!("`{item}` is not KEY=VALUE")))?;
            match key {
                "drop" => f.drop = parse_rate(key, value)?,
                "corrupt" => f.corrupt = parse_rate(key, value)?,
                "delay" => {
                    let (rate, d) = value
                        .split_once(':')
                        .ok_or_else(|| FaultSpecError(format!("`delay` needs RATE:DURATION, got `{value}`")))?;
                    f.delay_rate = parse_rate(key, rate)?;
                    f.delay = parse_duration(key, d)?;
                }
                "silent" => f.silent.push(
                    value.parse().map_err(|_| FaultSpecError(format!("`silent` needs a servo id, got `{value}`")))?,
                ),
                "seed" => {
                    f.seed =
                        value.parse().map_err(|_| FaultSpecError(format!("`seed` needs an integer, got `{value}`")))?
                }
                _ => {
                    return Err(FaultSpecError(format!(
                        "unknown key `{key}` (known: drop, corrupt, delay, silent, seed)"
                    )))
                }
            }
        }
        Ok(f)
    }
}

/// A small deterministic generator (SplitMix64) so fault runs repeat for a seed.
#[derive(Debug, Clone)]
pub(super) struct Rng(pub(super) u64);

impl Rng {
    pub(super) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    pub(super) fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 <= p
    }
}

/// Counts of the faults injected so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FaultStats {
    /// Bytes dropped.
    pub dropped: u64,
    /// Bytes with a bit flipped.
    pub corrupted: u64,
    /// Replies delayed.
    pub delayed: u64,
    /// Replies suppressed because the servo is silent.
    pub silenced: u64,
}
