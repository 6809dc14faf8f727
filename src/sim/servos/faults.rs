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
    let bad = || FaultSpecError(format!("`{key}` needs a duration up to 1s like 3ms, 500us or 1s, got `{v}`"));
    let split = v.find(|c: char| !(c.is_ascii_digit() || c == '.')).ok_or_else(bad)?;
    let n: f64 = v[..split].parse().map_err(|_| bad())?;
    let scale = match &v[split..] {
        "s" => 1.0,
        "ms" => 1e-3,
        "us" => 1e-6,
        _ => return Err(bad()),
    };
    // At most a second: a reply held longer is a lost one (and a huge number would overflow a Duration).
    if n * scale > 1.0 {
        return Err(bad());
    }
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
#[derive(Debug, Clone, Default)]
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn chance(&mut self, p: f64) -> bool {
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

/// Faults being injected: the spec, the generator seeded from it, and the counts so far.
#[derive(Debug, Clone, Default)]
pub(super) struct Injector {
    pub(super) faults: Faults,
    rng: Rng,
    pub(super) stats: FaultStats,
}

impl Injector {
    /// Injects `faults` from now on, the generator restarted from their seed; the counts go on.
    pub(super) fn set(&mut self, faults: Faults) {
        self.rng = Rng(faults.seed);
        self.faults = faults;
    }

    /// Drops and corrupts bytes in place (used on both directions).
    pub(super) fn mangle(&mut self, bytes: &mut Vec<u8>) {
        if self.faults.drop == 0.0 && self.faults.corrupt == 0.0 {
            return;
        }
        let (rng, faults, stats) = (&mut self.rng, &self.faults, &mut self.stats);
        bytes.retain_mut(|b| {
            if rng.chance(faults.drop) {
                stats.dropped += 1;
                return false;
            }
            if rng.chance(faults.corrupt) {
                stats.corrupted += 1;
                *b ^= 1 << (rng.next_u64() % 8);
            }
            true
        });
    }

    /// Whether servo `id` keeps its reply to itself.
    pub(super) fn silences(&mut self, id: u8) -> bool {
        let silent = self.faults.silent.contains(&id);
        self.stats.silenced += u64::from(silent);
        silent
    }

    /// How long one reply is held back beyond its return delay.
    pub(super) fn extra_delay(&mut self) -> Duration {
        if self.rng.chance(self.faults.delay_rate) {
            self.stats.delayed += 1;
            self.faults.delay
        } else {
            Duration::ZERO
        }
    }
}
