//! Helpers shared by the test files: the shipped config, the binary as a user runs it, fresh temporary folders,
//! waiting for a condition in real time, the simulated arm and world on an in-memory line driven by the bus's
//! simulated clock, and cell renderers made once per camera, scene and light. Each test file uses a part of them.
#![allow(dead_code, reason = "each test file uses a part of these helpers")]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

use sorter::arm::{Arm, ArmError, ArmSpec};
use sorter::config::Config;
use sorter::projection::Camera;
use sorter::sim::render::{CellRenderer, CellScene, Light};
use sorter::sim::scenario::Scenario;
use sorter::sim::servos::memory::{MemoryBus, MemoryLink};
use sorter::sim::world::World;

/// The shipped config, config/sorter.toml.
pub fn config() -> Config {
    Config::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml"))).unwrap()
}

/// The `sorter` binary, to run in the crate's folder (where config/ and scenarios/ are).
pub fn sorter_command() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_sorter"));
    command.current_dir(env!("CARGO_MANIFEST_DIR")).env_remove("SORTER_CONFIG");
    command
}

/// Runs `sorter` with `args` to the end.
pub fn sorter(args: &[&str]) -> Output {
    sorter_command().args(args).output().expect("run sorter")
}

/// A fresh, empty temporary folder for one test: `sorter-NAME-PID` in the system's temporary folder.
pub fn temp_dir(name: &str) -> TempDir {
    TempDir::new(&format!("sorter-{name}-{}", std::process::id()))
}

/// Derefs to the path and passes for one (`&dir`, `.arg(&dir)`).
macro_rules! path_like {
    ($t:ty, $field:tt) => {
        impl std::ops::Deref for $t {
            type Target = Path;
            fn deref(&self) -> &Path {
                &self.$field
            }
        }
        impl AsRef<Path> for $t {
            fn as_ref(&self) -> &Path {
                &self.$field
            }
        }
        impl AsRef<std::ffi::OsStr> for $t {
            fn as_ref(&self) -> &std::ffi::OsStr {
                self.$field.as_os_str()
            }
        }
    };
}

/// A temporary folder removed when it goes out of scope, unless the test is failing by a panic (then it is kept
/// to look at) or `SORTER_KEEP_TEST_FILES` is set: the suite leaves nothing behind (a full run wrote about 400 MB).
pub struct TempDir(PathBuf);

impl TempDir {
    /// `name` in the system's temporary folder, emptied.
    pub fn new(name: &str) -> TempDir {
        let dir = std::env::temp_dir().join(name);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }

    /// The path `name` inside the folder, which lives as long as the path does.
    pub fn file(self, name: &str) -> TempFile {
        TempFile { path: self.0.join(name), _dir: self }
    }
}

/// A path in a [`TempDir`] of its own, removed with it.
pub struct TempFile {
    path: PathBuf,
    _dir: TempDir,
}

path_like!(TempFile, path);

path_like!(TempDir, 0);

impl Drop for TempDir {
    fn drop(&mut self) {
        if !std::thread::panicking() && std::env::var_os("SORTER_KEEP_TEST_FILES").is_none() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// Waits in real time until `done` holds, checking every 5 ms; fails the test, naming `what`, after `limit` (make
/// it generous: it only bounds a test that would otherwise hang).
pub fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed() < limit, "waited {limit:?} for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The shipped config's simulated arm ([`sorter::sim::arm_bus`]) with the fault spec `faults`, on its simulated
/// clock for in-memory lines.
pub fn memory_bus(faults: &str) -> MemoryBus {
    MemoryBus::new(sorter::sim::arm_bus(&config()).with_faults(faults.parse().unwrap()))
}

/// The arm of the shipped config connected over an in-memory line to `bus` (nothing written yet).
pub fn connect(bus: &MemoryBus) -> Result<Arm<MemoryLink>, ArmError> {
    let spec = ArmSpec::from_config(&config());
    Arm::connect(bus.open(spec.baud), spec)
}

/// [`connect`], configured, torque on.
pub fn ready(bus: &MemoryBus) -> Arm<MemoryLink> {
    let mut arm = connect(bus).unwrap();
    arm.configure().unwrap();
    arm.torque(true).unwrap();
    arm
}

/// Runs the bus clock until no servo is moving (the last goals reached, or a gripper stopped on an object); fails
/// the test if that takes more than 5 s of bus time.
pub fn settle(bus: &MemoryBus) {
    let still = bus.run_until(Duration::from_secs(5), |b| (0..=253).filter_map(|id| b.servo(id)).all(|s| !s.moving()));
    assert!(still, "servos still moving after 5 s of bus time");
}

/// The cell renderer of `camera`, `scene` and `light`, made on first use and then shared by every test of the
/// file: making one renders the static scene (about 2 s of CPU at 1280x720), while a frame from it costs a tenth
/// of that, and its frames depend only on what it was made from and the seed (the same pixels as from a renderer
/// of its own). Two tests asking for different renderers make them at once.
pub fn cell_renderer(camera: Camera, scene: CellScene, light: Light) -> Arc<CellRenderer> {
    type Slot = Arc<OnceLock<Arc<CellRenderer>>>;
    static MADE: Mutex<Vec<(Camera, CellScene, Light, Slot)>> = Mutex::new(Vec::new());
    let slot = {
        let mut made = MADE.lock().unwrap_or_else(|p| p.into_inner());
        match made.iter().find(|(c, s, l, _)| (c, s, l) == (&camera, &scene, &light)) {
            Some((.., slot)) => Arc::clone(slot),
            None => {
                let slot = Slot::default();
                made.push((camera, scene.clone(), light, Arc::clone(&slot)));
                slot
            }
        }
    };
    Arc::clone(slot.get_or_init(|| Arc::new(CellRenderer::with_light(camera, scene, light))))
}

/// How often the world is stepped against the servos (as the running simulated cell does).
const WORLD_STEP: Duration = Duration::from_millis(2);

/// The simulated world of a scenario stepped against the simulated arm's servos on the bus clock, every 2 ms of
/// bus time: the running cell's physics, deterministic. Lock order: the bus, then the world.
pub struct SimWorld {
    pub bus: MemoryBus,
    world: Arc<Mutex<World>>,
}

impl SimWorld {
    /// The world of `scenario` in the shipped config's cell, and its arm's bus with no faults.
    pub fn start(scenario: &Scenario) -> SimWorld {
        let bus = memory_bus("");
        let world = Arc::new(Mutex::new(World::new(&config(), scenario).unwrap()));
        let stepped = Arc::clone(&world);
        bus.every(WORLD_STEP, move |b| stepped.lock().unwrap().step(b.now(), b));
        SimWorld { bus, world }
    }

    /// The world, stepped to the bus's present time.
    pub fn world(&self) -> MutexGuard<'_, World> {
        let mut bus = self.bus.lock();
        let mut world = self.world.lock().unwrap();
        let t_s = bus.now();
        world.step(t_s, &mut bus);
        world
    }
}

/// A Python with `package` (a pinned PyPI requirement) importable as `module`: the venv target/`venv`, made on first
/// use.
pub fn python_with(venv: &str, package: &str, module: &str) -> PathBuf {
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("target").join(venv);
    let python = venv.join("bin/python");
    let has = |p: &Path| Command::new(p).args(["-c", &format!("import {module}")]).status().is_ok_and(|s| s.success());
    if !has(&python) {
        let ok = Command::new("python3").arg("-m").arg("venv").arg(&venv).status().expect("python3 -m venv");
        assert!(ok.success(), "creating {}", venv.display());
        let ok = Command::new(&python).args(["-m", "pip", "install", "-q", package]).status().expect("pip");
        assert!(ok.success(), "pip install {package}");
    }
    assert!(has(&python), "{} cannot import {module}", python.display());
    python
}
