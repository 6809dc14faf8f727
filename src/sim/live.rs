//! The running simulated cell: the simulated servos on a pseudo-terminal, the world stepped against them by a
//! background thread, and the renderer as the camera. The controller talks to it as to the real cell (the serial
//! device at [`SimCell::path`], frames from [`SimCell::photograph`]); the truth for the run report comes from
//! [`SimCell::objects`] and [`SimCell::violations`].
//!
//! Locks are always taken world first, then bus, and nothing renders while holding the bus (the servo thread needs
//! it every cycle).

use super::photos::{cell_camera, cell_scene, Lens};
use super::render::{CellRenderer, CellScene, Rgb};
use super::scenario::Scenario;
use super::servos::{FaultStats, Faults, SimHandle};
use super::world::{FingerCollision, World, WorldObject};
use crate::config::Config;
use crate::dynamixel::control_table as ct;
use crate::kinematics::Joints;
use nalgebra::{Point3, Vector3};
use serde::Serialize;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

/// How often the background thread steps the world.
const STEP_PERIOD: Duration = Duration::from_millis(2);

/// What the stepping thread shares with the cell.
struct Shared {
    world: Mutex<World>,
    bus: SimHandle,
    stop: AtomicBool,
    /// Where the hand and the objects were, every `HISTORY_PERIOD`.
    history: Mutex<Vec<Sample>>,
}

/// How often the truth is recorded for the report (every 10th step: 20 ms).
const HISTORY_EVERY: u32 = 10;

/// The truth at one moment: bus time, the grasp point and every object on the board (robot frame, mm).
#[derive(Clone, Debug)]
struct Sample {
    t_s: f64,
    hand_mm: Point3<f64>,
    on_board: Vec<(usize, Point3<f64>)>,
}

/// How closely the hand followed an object, by the simulator's own account.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Tracking {
    /// Horizontal distance between the grasp point and the followed object (mm).
    pub mean_error_mm: f64,
    pub max_error_mm: f64,
    /// Truth samples (every 20 ms) inside the stretches the controller said it was following.
    pub samples: usize,
}

impl Shared {
    /// The world stepped to the bus's present time (locks world, then bus; the bus is released on return).
    fn world_now(&self) -> MutexGuard<'_, World> {
        let mut world = self.world.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let mut bus = self.bus.lock();
        let t_s = bus.now();
        world.step(t_s, &mut bus);
        world
    }
}

/// A running simulated cell; stops on [`SimCell::stop`] or when dropped.
pub struct SimCell {
    shared: Arc<Shared>,
    stepper: Option<JoinHandle<()>>,
    /// Built at the start (it precomputes every ray and the static background); renders on one thread, so the other
    /// core stays with the control loop and the simulated servos.
    renderer: CellRenderer,
    photos: AtomicU64,
    /// The scenario's `camera_lag_s`.
    camera_lag: Duration,
}

impl SimCell {
    /// Starts the simulated bus of `config` ([`super::arm_bus`] with `faults`) on a pseudo-terminal, the world of
    /// `scenario`, and a thread that steps the world against the bus every 2 ms until stopped. A scenario colour the
    /// simulator cannot use is a [`super::SimError`].
    pub fn start(config: &Config, scenario: &Scenario, faults: Faults) -> anyhow::Result<SimCell> {
        let world = World::new(config, scenario)?;
        // The renderer first (it takes both cores for a moment), before the servos' clock and thread start.
        let camera = cell_camera(config, Lens::Pinhole);
        let scene = CellScene { robot_from_board: scenario.robot_from_board(config), ..cell_scene(config) };
        let renderer = CellRenderer::new(camera, scene).with_threads(1).with_illuminant(scenario.light);
        let bus = super::arm_bus(config).with_faults(faults).spawn()?;
        let shared = Arc::new(Shared {
            world: Mutex::new(world),
            bus,
            stop: AtomicBool::new(false),
            history: Mutex::new(Vec::new()),
        });
        // Stepped once before any photo: a photo never shows the world before its objects are on the board.
        drop(shared.world_now());
        let kin = config.kinematics();
        let stepper = {
            let shared = Arc::clone(&shared);
            std::thread::Builder::new().name("sim-world".into()).spawn(move || {
                // The world steps against the servos under their lock: at the servos' priority, so that a busy
                // machine cannot hold the lock, and with it the servos' answers, behind other processes.
                crate::priority::raise(crate::priority::SIMULATOR_FIFO);
                let mut k = 0u32;
                while !shared.stop.load(Ordering::Relaxed) {
                    let world = shared.world_now();
                    if k % HISTORY_EVERY == 0 {
                        let t_s = shared.bus.lock().now();
                        let hand_mm = Point3::from(kin.fk(&world.arm().joints).position_mm);
                        let on_board = world
                            .objects()
                            .iter()
                            .filter(|o| o.final_place == "board")
                            .filter_map(|o| o.position_mm.map(|p| (o.id, Point3::from(p))))
                            .collect();
                        drop(world);
                        shared.history.lock().unwrap_or_else(|p| p.into_inner()).push(Sample {
                            t_s,
                            hand_mm,
                            on_board,
                        });
                    } else {
                        drop(world);
                    }
                    k = k.wrapping_add(1);
                    std::thread::sleep(STEP_PERIOD);
                }
            })?
        };
        let camera_lag = Duration::from_secs_f64(scenario.camera_lag_s);
        Ok(SimCell { shared, stepper: Some(stepper), renderer, photos: AtomicU64::new(0), camera_lag })
    }

    /// The pseudo-terminal the controller opens as its serial port.
    pub fn path(&self) -> &str {
        self.shared.bus.path()
    }

    /// A frame of the cell camera now (pinhole lens): the objects on the board or held and the arm, as an 8-bit
    /// BGR Mat, with fresh sensor noise each time.
    pub fn photograph(&self) -> anyhow::Result<opencv::core::Mat> {
        std::thread::sleep(self.camera_lag);
        let (objects, arm) = {
            // The world as of its last step (every 2 ms, by the stepper at the servos' priority). Stepping it here
            // would hold the servos' lock from the controller's camera thread, which a busy machine can preempt
            // right there, silencing the servos for as long.
            let world = self.shared.world.lock().unwrap_or_else(|p| p.into_inner());
            (world.visible(), world.arm())
        };
        let renderer = &self.renderer;
        let seed = self.photos.fetch_add(1, Ordering::Relaxed);
        Ok(renderer.render(&objects, Some(&arm), seed).to_mat()?)
    }

    /// Bus time (s): the scenario's clock.
    pub fn now_s(&self) -> f64 {
        self.shared.bus.lock().now()
    }

    /// The truth about every object now.
    pub fn objects(&self) -> Vec<WorldObject> {
        self.shared.world_now().objects()
    }

    /// Every time a finger has met an object not between the fingers, so far.
    pub fn finger_collisions(&self) -> Vec<FingerCollision> {
        self.shared.world_now().finger_collisions().to_vec()
    }

    /// A person puts the hand-eye marker (a ball of `color`, `radius_mm`) between the open fingers, its centre at
    /// `offset_mm` in the tool frame.
    pub fn offer_marker(&self, color: Rgb, radius_mm: f64, offset_mm: Vector3<f64>) {
        self.shared.world_now().offer_marker(color, radius_mm, offset_mm);
    }

    /// The person takes the marker back.
    pub fn take_marker(&self) {
        let mut world = self.shared.world.lock().unwrap_or_else(|p| p.into_inner());
        world.take_marker(&mut self.shared.bus.lock());
    }

    /// Whether the gripper holds the marker now.
    pub fn holds_marker(&self) -> bool {
        self.shared.world_now().holds_marker()
    }

    /// A person moves the limp arm: each joint servo (torque off) is put at `q`. A servo with torque on cannot be
    /// moved by hand: that is an error naming it.
    pub fn move_by_hand(&self, q: &Joints, joint_ids: [u8; 4]) -> anyhow::Result<()> {
        let mut bus = self.shared.bus.lock();
        for (j, id) in joint_ids.iter().enumerate() {
            let servo = bus.servo_mut(*id).ok_or_else(|| anyhow::anyhow!("no servo {id} on the simulated bus"))?;
            anyhow::ensure!(!servo.torque(), "servo {id} holds torque: the simulated person cannot move it by hand");
            *servo = servo.clone().with_position(ct::rad_to_counts(q.0[j]));
        }
        Ok(())
    }

    /// The joints as the servos are now (the simulator's view).
    pub fn joints(&self) -> Joints {
        self.shared.world_now().arm().joints
    }

    /// The robot-frame centre (mm) of object `id` now, while it is on the board or held.
    pub fn position_mm(&self, id: usize) -> Option<Point3<f64>> {
        self.shared.world_now().position_mm(id)
    }

    /// How closely the hand followed an object during the given stretches of bus time (s), each with where the
    /// controller believed the object to be at its start: the object on the board nearest that place then is the one
    /// followed.
    pub fn tracking(&self, stretches: &[(f64, f64, [f64; 3])]) -> Option<Tracking> {
        let history = self.shared.history.lock().unwrap_or_else(|p| p.into_inner());
        let mut errors = Vec::new();
        for &(from, to, believed) in stretches {
            let inside: Vec<&Sample> = history.iter().filter(|s| (from..=to).contains(&s.t_s)).collect();
            let distance = |s: &Sample, id: usize| {
                s.on_board.iter().find(|(i, _)| *i == id).map(|(_, p)| (p - s.hand_mm).xy().norm())
            };
            let believed = Point3::from(believed);
            let Some(followed) = inside.first().and_then(|s| {
                s.on_board
                    .iter()
                    .min_by(|a, b| (a.1 - believed).norm().total_cmp(&(b.1 - believed).norm()))
                    .map(|o| o.0)
            }) else {
                continue;
            };
            errors.extend(inside.iter().filter_map(|s| distance(s, followed)));
        }
        (!errors.is_empty()).then(|| Tracking {
            mean_error_mm: errors.iter().sum::<f64>() / errors.len() as f64,
            max_error_mm: errors.iter().copied().fold(0.0, f64::max),
            samples: errors.len(),
        })
    }

    /// What the bus's safety monitor objected to so far, one sentence each.
    pub fn violations(&self) -> Vec<String> {
        self.shared.bus.lock().violations().iter().map(|v| v.text.clone()).collect()
    }

    /// Counts of the faults injected so far.
    pub fn fault_stats(&self) -> FaultStats {
        self.shared.bus.lock().fault_stats()
    }

    /// Stops the stepping thread and the simulated bus (as dropping does).
    pub fn stop(self) {
        drop(self);
    }
}

impl Drop for SimCell {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.stepper.take() {
            let _ = t.join();
        }
    }
}
