//! Thread priorities. The threads that keep time with the servos (the control loop while it streams, and in the
//! simulated cell the servos and the world) stand above ordinary work: a real-time priority (FIFO, low) where the
//! system permits, else the best nice value allowed. The cell's helpers (camera, detection, rendering, recording,
//! the live view) stand below ordinary work, so that on a busy machine they give way to the loop first. Linux only
//! decides between the threads of one session by these; between sessions it shares by session, so a busy machine
//! still takes time from the whole process: a real-time priority is what holds the loop's cycles then.

use nix::sys::resource::{getrlimit, Resource};
use std::fmt;
use thread_priority::{
    set_thread_priority_and_policy, thread_native_id, thread_schedule_policy_param, NormalThreadSchedulePolicy,
    RealtimeThreadSchedulePolicy, ScheduleParams, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
};

/// FIFO priority of the simulated servos and world (1..=99, higher first): above the controller, as real servos
/// answer whatever the controller's computer does.
pub const SIMULATOR_FIFO: u8 = 20;
/// FIFO priority of the control loop while it streams.
pub const CONTROL_FIFO: u8 = 10;
/// The nice value of the cell's helper threads (ordinary work is 0; 10 gives a thread about a tenth of a core
/// that a nice-0 thread also wants).
pub const HELPER_NICE: i32 = 10;

/// Where a thread stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Standing {
    /// Real-time, FIFO at this priority.
    Fifo(u8),
    /// Ordinary time sharing at this nice value.
    Nice(i32),
}

impl fmt::Display for Standing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Standing::Fifo(p) => write!(f, "real-time (FIFO {p})"),
            Standing::Nice(n) => write!(f, "nice {n}"),
        }
    }
}

impl Standing {
    /// Real-time.
    pub fn is_realtime(&self) -> bool {
        matches!(self, Standing::Fifo(_))
    }
}

/// The calling thread's scheduling: real-time at a FIFO priority, or time sharing (SCHED_OTHER, or another
/// ordinary policy such as idle) at a nice value.
#[derive(Clone, Copy, Debug)]
struct Scheduling {
    policy: ThreadSchedulePolicy,
    fifo: u8,
    nice: i32,
}

fn current() -> Scheduling {
    let (policy, params) = thread_schedule_policy_param(thread_native_id()).unwrap_or((
        ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Other),
        ScheduleParams { sched_priority: 0 },
    ));
    Scheduling { policy, fifo: params.sched_priority.clamp(0, 99) as u8, nice: nice() }
}

/// The calling thread's nice value (field 19 of its `stat`; 0 where it cannot be read).
fn nice() -> i32 {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").unwrap_or_default();
    // The command name (field 2) is in parentheses and may hold spaces: count from its end.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    rest.split_whitespace().nth(16).and_then(|n| n.parse().ok()).unwrap_or(0)
}

fn set_fifo(fifo: u8) -> bool {
    let Ok(value) = ThreadPriorityValue::try_from(fifo) else { return false };
    let policy = ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo);
    set_thread_priority_and_policy(thread_native_id(), ThreadPriority::Crossplatform(value), policy).is_ok()
}

/// Time sharing at `nice` (the crate takes a nice value as a point on its 0..=99 scale: the point that maps to it).
fn set_nice(nice: i32) -> bool {
    let policy = ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Other);
    let point = (0..=99u8)
        .filter_map(|p| ThreadPriorityValue::try_from(p).ok())
        .find(|&v| ThreadPriority::Crossplatform(v).to_posix(policy).is_ok_and(|n| n == nice));
    point.is_some_and(|v| {
        set_thread_priority_and_policy(thread_native_id(), ThreadPriority::Crossplatform(v), policy).is_ok()
    })
}

/// The lowest nice value this process may set without `CAP_SYS_NICE` (`RLIMIT_NICE`: a limit of n allows 20 - n;
/// with the capability a real-time priority is permitted anyway).
fn nice_floor() -> i32 {
    let limit = getrlimit(Resource::RLIMIT_NICE).map_or(0, |(soft, _)| soft);
    20 - (limit.min(40) as i32)
}

/// Puts the calling thread at FIFO `fifo` where the system permits, else at the lowest nice value allowed (if lower
/// than its own). Where it now stands.
pub fn raise(fifo: u8) -> Standing {
    if set_fifo(fifo) {
        return Standing::Fifo(fifo);
    }
    let floor = nice_floor();
    if floor < nice() && set_nice(floor) {
        return Standing::Nice(floor);
    }
    Standing::Nice(nice())
}

/// Puts the calling thread below ordinary work: time sharing (a thread started by a real-time one inherits its
/// policy) at [`HELPER_NICE`], or where it is if that is lower still. Always permitted.
pub fn lower() {
    set_nice(nice().max(HELPER_NICE));
}

/// Puts the calling thread at idle priority (SCHED_IDLE): it runs only when nothing else on its core wants to.
pub fn idle() -> Result<(), String> {
    let policy = ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Idle);
    set_thread_priority_and_policy(thread_native_id(), ThreadPriority::Min, policy).map_err(|e| format!("{e:?}"))
}

/// The calling thread raised to FIFO `fifo` (or the best allowed) for as long as this lives, put back when dropped.
pub struct Raised {
    before: Scheduling,
    standing: Standing,
}

impl Raised {
    pub fn new(fifo: u8) -> Raised {
        let before = current();
        Raised { before, standing: raise(fifo) }
    }

    /// Where the thread stands while raised.
    pub fn standing(&self) -> Standing {
        self.standing
    }
}

impl Drop for Raised {
    fn drop(&mut self) {
        let b = self.before;
        if matches!(b.policy, ThreadSchedulePolicy::Realtime(_)) {
            set_fifo(b.fifo);
        } else {
            // Raising a nice value back is always permitted.
            set_nice(b.nice);
        }
    }
}

/// What the control loop will get here, found out on a thread of its own so nothing in this one changes.
pub fn control_standing() -> Standing {
    std::thread::spawn(|| raise(CONTROL_FIFO)).join().unwrap_or(Standing::Nice(0))
}

/// How a user who may not use a real-time priority is given one: an `rtprio` limit for their login (the exact lines
/// for `/etc/security/limits.d/`), or the capability on this binary.
pub fn how_to_grant() -> String {
    let user = std::env::var("USER").ok().filter(|u| !u.is_empty()).unwrap_or_else(|| "YOUR_USER".into());
    let exe = std::env::current_exe().map_or_else(|_| "/path/to/sorter".into(), |p| p.display().to_string());
    format!(
        "add the line `{user} - rtprio {SIMULATOR_FIFO}` to /etc/security/limits.d/sorter.conf (e.g. `echo '{user} - \
         rtprio {SIMULATOR_FIFO}' | sudo tee /etc/security/limits.d/sorter.conf`) and log in again, or give this binary \
         the capability: `sudo setcap cap_sys_nice+ep {exe}` (again after every build)"
    )
}

/// The CPU frequency governors in use (sysfs), each once; empty where the system does not say.
pub fn governors() -> Vec<String> {
    let mut found: Vec<String> = std::fs::read_dir("/sys/devices/system/cpu")
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().strip_prefix("cpu").is_some_and(|n| n.parse::<u32>().is_ok()))
        .filter_map(|e| std::fs::read_to_string(e.path().join("cpufreq/scaling_governor")).ok())
        .map(|g| g.trim().to_string())
        .collect();
    found.sort();
    found.dedup();
    found
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_raised_thread_is_put_back_and_a_lowered_one_gives_way() {
        std::thread::spawn(|| {
            let before = current();
            {
                let raised = Raised::new(CONTROL_FIFO);
                let now = current();
                match raised.standing() {
                    Standing::Fifo(p) => {
                        assert_eq!(now.policy, ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo));
                        assert_eq!(now.fifo, p);
                    }
                    Standing::Nice(n) => assert_eq!(now.nice, n),
                }
            }
            let after = current();
            assert_eq!((after.policy, after.fifo, after.nice), (before.policy, before.fifo, before.nice));
            lower();
            let low = current();
            assert_eq!(low.policy, ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Other));
            assert!(low.nice >= HELPER_NICE, "{}", low.nice);
        })
        .join()
        .unwrap();
    }
}
