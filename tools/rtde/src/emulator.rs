//! A UR e-Series controller's RTDE server, emulated: the protocol as a controller speaks it
//! (version negotiation, URControl version, recipe setup with `NOT_FOUND`, start and pause,
//! data packages at the recipe's frequency from a 500 Hz control loop, input packages), an
//! arm that holds, moves on a fixed sine, or follows servo targets written to input
//! registers, and faults injected on demand (connection dropped, loop stalled, a malformed
//! package, a protective stop). One client at a time, as the HIL harness needs.
//!
//! Servo targets: the client writes [`SERVO_INPUTS`]: `input_double_register_0..5` (joint
//! targets, rad), `input_int_register_0` = 1 to servo, `input_int_register_1` a heartbeat; the
//! emulated joints move toward the targets at most `max_joint_speed_rad_s`, and stop servoing
//! after [`SERVO_WATCHDOG`] without an input package. Variables without a model read as zero.
//!
//! Force mode (the DYNAMO-GRASP push): `input_int_register_0` = 2 with the push direction
//! in `input_double_register_6..8` (base frame), the force in `_9` (N) and the speed limit
//! in `_10` (m/s), as the servo program's `force_mode` takes them. The emulated arm moves
//! the flange along the direction (inverse kinematics every cycle) with an admittance law
//! (speed = gain * (force wanted - force felt), within the limit) against a [`ContactModel`]:
//! free travel to the object's surface, then a spring that is the cup and the object,
//! the object sliding while pushed harder than its friction until it meets support. The
//! force felt is reported in `actual_TCP_force` (the reaction on the tool, base frame) and
//! in [`RtdeEmulator::cup_force`], which an emulated gripper reads to decide its seal.

use crate::protocol::{
    split_package, write_package, Command, ControllerVersion, FieldType, Recipe, TextMessage,
    Value, PROTOCOL_VERSION,
};
use crate::variables::{input_type, output_type, robot_mode, safety_status};
use dynamo_geometry::kinematics::UrKinematics;
use nalgebra::{Translation3, Vector3};
use std::f64::consts::PI;
use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The controller's control cycle, seconds (500 Hz).
pub const CYCLE_S: f64 = 0.002;

/// The servo program's input registers (tools/robot/dynamo_servo.script), in the order the
/// robot bridge's input recipe sends them: joint target 0..5 (rad), the mode ([`MODE_HOLD`],
/// [`MODE_SERVO`], [`MODE_PUSH`]), a heartbeat, the push direction (base frame, unit), the
/// push force (N) and the push's speed limit (m/s).
pub const SERVO_INPUTS: [&str; 13] = [
    "input_double_register_0",
    "input_double_register_1",
    "input_double_register_2",
    "input_double_register_3",
    "input_double_register_4",
    "input_double_register_5",
    "input_int_register_0",
    "input_int_register_1",
    "input_double_register_6",
    "input_double_register_7",
    "input_double_register_8",
    "input_double_register_9",
    "input_double_register_10",
];

/// `input_int_register_0`: hold still (and leave force mode).
pub const MODE_HOLD: i32 = 0;
/// `input_int_register_0`: servo to the joint target.
pub const MODE_SERVO: i32 = 1;
/// `input_int_register_0`: push along the direction in force mode.
pub const MODE_PUSH: i32 = 2;

/// What the emulated cup meets when it pushes (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactModel {
    /// Travel from where the push began to the object's surface, m (the pre-grasp's
    /// standoff, `reach.pregrasp_distance_m`).
    pub surface_m: f64,
    /// Stiffness of the cup's bellows and the object, N/m.
    pub stiffness_n_per_m: f64,
    /// The object slides while pushed harder than this, N.
    pub slide_force_n: f64,
    /// ... until it has slid this far and meets support, m.
    pub slide_m: f64,
}

impl Default for ContactModel {
    fn default() -> Self {
        Self {
            surface_m: 0.07,
            stiffness_n_per_m: 2000.0,
            slide_force_n: 2.0,
            slide_m: 0.015,
        }
    }
}

/// Force mode's admittance: m/s of speed per newton of force error.
const ADMITTANCE_M_S_PER_N: f64 = 0.1;

/// How the emulated arm moves when not servoing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    /// At rest.
    Hold,
    /// Joint k at `home[k] + amplitude_rad * sin(2 pi frequency_hz t + k / 2)`, t the
    /// controller timestamp: a stream whose every value a reader can check.
    Sine {
        /// Amplitude, rad.
        amplitude_rad: f64,
        /// Frequency, Hz.
        frequency_hz: f64,
    },
}

/// The emulated controller.
#[derive(Debug, Clone, Copy)]
pub struct EmulatorConfig {
    /// Joint positions at start, rad.
    pub home_q: [f64; 6],
    /// How the arm moves.
    pub motion: Motion,
    /// Fastest servo motion per joint, rad/s.
    pub max_joint_speed_rad_s: f64,
    /// The version `v` answers.
    pub version: ControllerVersion,
    /// The controller clock's rate error against the host's, parts per million (a real
    /// controller's crystal drifts; the client's clock mapping must absorb it).
    pub clock_drift_ppm: f64,
    /// The arm's kinematics (force mode moves the flange in Cartesian space).
    pub kinematics: UrKinematics,
    /// What a push meets.
    pub contact: ContactModel,
}

impl EmulatorConfig {
    /// An e-Series controller (PolyScope 5.15) holding `home_q`.
    pub fn holding(home_q: [f64; 6]) -> Self {
        Self {
            home_q,
            motion: Motion::Hold,
            max_joint_speed_rad_s: 1.0,
            version: ControllerVersion {
                major: 5,
                minor: 15,
                bugfix: 0,
                build: 0,
            },
            clock_drift_ppm: 0.0,
            kinematics: UrKinematics::new(dynamo_rt_config::UrModel::Ur16e.dh()),
            contact: ContactModel::default(),
        }
    }
}

/// The position of joint `k` at controller time `t_s` under `Motion::Sine`.
pub fn sine_position(home: f64, k: usize, amplitude_rad: f64, frequency_hz: f64, t_s: f64) -> f64 {
    home + amplitude_rad * (2.0 * std::f64::consts::PI * frequency_hz * t_s + 0.5 * k as f64).sin()
}

/// Faults to inject, shared with the emulator's thread.
#[derive(Debug, Default)]
pub struct Faults {
    /// Close the client's connection now.
    pub drop_connection: AtomicBool,
    /// Stop sending (the control loop stalls) for this many milliseconds.
    pub stall_ms: AtomicU64,
    /// Send one malformed package (a size field below the header) next.
    pub malformed: AtomicBool,
    /// Protective stop: `safety_status` 3, the arm halts; clearing it resumes.
    pub protective_stop: AtomicBool,
    /// `robot_mode` override (-2: none).
    pub robot_mode: AtomicI32,
    /// An external force on the tool (a collision), N along base -z, f64 bits; 0: none.
    pub external_force_n: AtomicU64,
}

/// Without an input package for this long, servoing stops (the servo program's RTDE
/// watchdog on a real controller, tools/robot/dynamo_servo.script).
pub const SERVO_WATCHDOG: Duration = Duration::from_millis(100);

/// What the emulator has done, for tests and the HIL summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct EmulatorStats {
    /// Connections accepted.
    pub connections: u64,
    /// Data packages sent.
    pub packages_sent: u64,
    /// Input packages received.
    pub inputs_received: u64,
    /// Control cycles that servoed.
    pub servo_cycles: u64,
    /// Largest |q - previous q| per cycle over all joints while servoing, rad.
    pub max_step_rad: f64,
    /// Lowest and highest position of each joint over the servo cycles, rad (every 2 ms
    /// sample of the motion the emulated arm made).
    pub servo_q_min: [f64; 6],
    /// See `servo_q_min`.
    pub servo_q_max: [f64; 6],
    /// Times the servo watchdog stopped servoing.
    pub watchdog_stops: u64,
    /// The latest joint positions, rad.
    pub q: [f64; 6],
    /// Control cycles in force mode.
    pub push_cycles: u64,
    /// Largest push force felt, N.
    pub max_push_force_n: f64,
}

/// A running emulator; dropped: stopped.
pub struct RtdeEmulator {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    faults: Arc<Faults>,
    stats: Arc<Mutex<EmulatorStats>>,
    cup_force: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl RtdeEmulator {
    /// Listen on `bind` (e.g. `127.0.0.1:0` for an ephemeral port) and serve.
    pub fn start(bind: &str, cfg: EmulatorConfig) -> std::io::Result<Self> {
        let listener = TcpListener::bind(bind)?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let faults = Arc::new(Faults {
            robot_mode: AtomicI32::new(-2),
            ..Faults::default()
        });
        let stats = Arc::new(Mutex::new(EmulatorStats {
            q: cfg.home_q,
            servo_q_min: [f64::INFINITY; 6],
            servo_q_max: [f64::NEG_INFINITY; 6],
            ..Default::default()
        }));
        let cup_force = Arc::new(AtomicU64::new(0f64.to_bits()));
        let (s, f, st, cf) = (
            Arc::clone(&stop),
            Arc::clone(&faults),
            Arc::clone(&stats),
            Arc::clone(&cup_force),
        );
        let thread = std::thread::Builder::new()
            .name("dynamo-rtde-emulator".into())
            .spawn(move || serve(listener, cfg, &s, &f, &st, &cf))?;
        Ok(Self {
            addr,
            stop,
            faults,
            stats,
            cup_force,
            thread: Some(thread),
        })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The fault switches.
    pub fn faults(&self) -> &Faults {
        &self.faults
    }

    /// Its tally so far.
    pub fn stats(&self) -> EmulatorStats {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The push force on the cup, N as f64 bits (for an emulated gripper's seal).
    pub fn cup_force(&self) -> Arc<AtomicU64> {
        Arc::clone(&self.cup_force)
    }
}

impl Drop for RtdeEmulator {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn serve(
    listener: TcpListener,
    cfg: EmulatorConfig,
    stop: &AtomicBool,
    faults: &Faults,
    stats: &Mutex<EmulatorStats>,
    cup_force: &AtomicU64,
) {
    // The arm keeps its state across connections, as a controller's does.
    let mut arm = Arm {
        q: cfg.home_q,
        qd: [0.0; 6],
        target_q: cfg.home_q,
        push: None,
        force_n: 0.0,
    };
    let epoch = Instant::now();
    let mut pending = None;
    while !stop.load(Ordering::Relaxed) {
        let next = match pending.take() {
            Some(s) => Ok(s),
            None => listener.accept().map(|(s, _)| s),
        };
        match next {
            Ok(stream) => {
                stats.lock().unwrap_or_else(|e| e.into_inner()).connections += 1;
                faults.drop_connection.store(false, Ordering::Relaxed);
                // A newer client replaces the current one (the emulator serves one at a time).
                pending = Session::new(stream, &cfg, epoch)
                    .run(&mut arm, &listener, stop, faults, stats, cup_force)
                    .unwrap_or(None);
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(2))
            }
            Err(_) => std::thread::sleep(Duration::from_millis(10)),
        }
    }
}

struct Arm {
    q: [f64; 6],
    qd: [f64; 6],
    target_q: [f64; 6],
    /// The push under way (or the contact it left), if any.
    push: Option<Push>,
    /// The push force felt, N.
    force_n: f64,
}

/// A push's geometry: where it began, along which direction, how far the object has slid.
#[derive(Debug, Clone, Copy)]
struct Push {
    start_m: Vector3<f64>,
    direction: Vector3<f64>,
    slid_m: f64,
}

impl Push {
    /// The force felt with the flange at `flange_m`; the object slides on while pushed
    /// harder than its friction.
    fn force(&mut self, c: &ContactModel, flange_m: &Vector3<f64>) -> f64 {
        let travel = (flange_m - self.start_m).dot(&self.direction);
        let mut press = travel - c.surface_m - self.slid_m;
        if press > 0.0 && self.slid_m < c.slide_m {
            let spring = c.stiffness_n_per_m * press;
            if spring > c.slide_force_n {
                let slide =
                    ((spring - c.slide_force_n) / c.stiffness_n_per_m).min(c.slide_m - self.slid_m);
                self.slid_m += slide;
                press -= slide;
            }
        }
        c.stiffness_n_per_m * press.max(0.0)
    }
}

/// The names of a setup request (`,`-joined; ur_rtde ends the list with a comma, which
/// controllers accept) and each one's type in `table`, if it has one.
fn recipe_request(
    names: &[u8],
    table: fn(&str) -> Option<FieldType>,
) -> (Vec<String>, Vec<Option<FieldType>>) {
    let names: Vec<String> = std::str::from_utf8(names)
        .unwrap_or("")
        .split(',')
        .filter(|n| !n.is_empty())
        .map(str::to_string)
        .collect();
    let types = names.iter().map(|n| table(n)).collect();
    (names, types)
}

/// A setup answer: the recipe id (0: refused), then each type's name or `NOT_FOUND`.
fn setup_answer(id: u8, types: &[Option<FieldType>]) -> Vec<u8> {
    let words: Vec<&str> = types
        .iter()
        .map(|t| t.map_or("NOT_FOUND", FieldType::name))
        .collect();
    let mut b = vec![id];
    b.extend_from_slice(words.join(",").as_bytes());
    b
}

/// One client's connection.
struct Session<'a> {
    stream: TcpStream,
    cfg: &'a EmulatorConfig,
    epoch: Instant,
    buf: Vec<u8>,
    len: usize,
    out: Vec<u8>,
    payload: Vec<u8>,
    outputs: Option<(Recipe, u32)>,
    inputs: Vec<Recipe>,
    started: bool,
    /// Input registers: double 0..48, int 0..48.
    double_regs: [f64; 48],
    int_regs: [i32; 48],
    values: Vec<Value>,
    last_input: Instant,
}

impl<'a> Session<'a> {
    fn new(stream: TcpStream, cfg: &'a EmulatorConfig, epoch: Instant) -> Self {
        let _ = stream.set_nonblocking(true);
        let _ = stream.set_nodelay(true);
        Self {
            stream,
            cfg,
            epoch,
            buf: vec![0; 64 * 1024],
            len: 0,
            out: Vec::with_capacity(8 * 1024),
            payload: Vec::with_capacity(8 * 1024),
            outputs: None,
            inputs: Vec::new(),
            started: false,
            double_regs: [0.0; 48],
            int_regs: [0; 48],
            values: Vec::with_capacity(64),
            last_input: Instant::now(),
        }
    }

    /// Serve until the client leaves, a fault drops it, or a newer client connects (then
    /// returned).
    fn run(
        mut self,
        arm: &mut Arm,
        listener: &TcpListener,
        stop: &AtomicBool,
        faults: &Faults,
        stats: &Mutex<EmulatorStats>,
        cup_force: &AtomicU64,
    ) -> std::io::Result<Option<TcpStream>> {
        let mut cycle: u64 = 0;
        let mut next = Instant::now();
        loop {
            if stop.load(Ordering::Relaxed) || faults.drop_connection.swap(false, Ordering::Relaxed)
            {
                return Ok(None);
            }
            if let Ok((newer, _)) = listener.accept() {
                return Ok(Some(newer));
            }
            let stall = faults.stall_ms.swap(0, Ordering::Relaxed);
            if stall > 0 {
                std::thread::sleep(Duration::from_millis(stall));
                next = Instant::now();
            }
            // Read and answer whatever the client sent.
            match self.stream.read(&mut self.buf[self.len..]) {
                Ok(0) => return Ok(None),
                Ok(n) => self.len += n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => {}
                Err(e) => return Err(e),
            }
            if !self.handle_packages(stats)? {
                return Ok(None);
            }
            // One control cycle.
            let t_s = self.controller_time_s();
            self.step(arm, t_s, faults, stats);
            cup_force.store(arm.force_n.to_bits(), Ordering::Relaxed);
            if faults.malformed.swap(false, Ordering::Relaxed) {
                self.stream.write_all(&[0, 1, b'U'])?;
            }
            if self.started {
                if let Some((recipe, divisor)) = &self.outputs {
                    if cycle.is_multiple_of(*divisor as u64) {
                        self.values.clear();
                        for (name, t) in recipe.names.iter().zip(&recipe.types) {
                            self.values
                                .push(self.output_value(name, *t, arm, t_s, faults));
                        }
                        self.payload.clear();
                        recipe.encode(&self.values, &mut self.payload);
                        self.out.clear();
                        write_package(&mut self.out, Command::DataPackage, &self.payload);
                        match self.stream.write_all(&self.out) {
                            Ok(()) => {
                                stats
                                    .lock()
                                    .unwrap_or_else(|e| e.into_inner())
                                    .packages_sent += 1
                            }
                            Err(e) if e.kind() == ErrorKind::WouldBlock => {}
                            Err(e) => return Err(e),
                        }
                    }
                }
            }
            cycle += 1;
            next += Duration::from_secs_f64(CYCLE_S);
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else if now - next > Duration::from_millis(20) {
                next = now; // far behind (a stall): resume the schedule from now
            }
        }
    }

    /// Controller time: seconds since the emulator started, on a clock `clock_drift_ppm` off.
    fn controller_time_s(&self) -> f64 {
        self.epoch.elapsed().as_secs_f64() * (1.0 + self.cfg.clock_drift_ppm * 1e-6)
    }

    fn step(&mut self, arm: &mut Arm, t_s: f64, faults: &Faults, stats: &Mutex<EmulatorStats>) {
        let previous = arm.q;
        let stopped = faults.protective_stop.load(Ordering::Relaxed);
        if self.int_regs[0] != MODE_HOLD && self.last_input.elapsed() > SERVO_WATCHDOG {
            self.int_regs[0] = 0;
            stats
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .watchdog_stops += 1;
        }
        let servo = self.int_regs[0] == MODE_SERVO;
        let pushing = self.int_regs[0] == MODE_PUSH;
        if stopped {
            arm.qd = [0.0; 6];
        } else if pushing {
            self.push_step(arm);
        } else if servo {
            let max_step = self.cfg.max_joint_speed_rad_s * CYCLE_S;
            for k in 0..6 {
                arm.target_q[k] = self.double_regs[k];
                let d = (arm.target_q[k] - arm.q[k]).clamp(-max_step, max_step);
                arm.q[k] += d;
                arm.qd[k] = d / CYCLE_S;
            }
        } else if let Motion::Sine {
            amplitude_rad,
            frequency_hz,
        } = self.cfg.motion
        {
            for k in 0..6 {
                arm.q[k] = sine_position(self.cfg.home_q[k], k, amplitude_rad, frequency_hz, t_s);
                arm.qd[k] = amplitude_rad
                    * 2.0
                    * std::f64::consts::PI
                    * frequency_hz
                    * (2.0 * std::f64::consts::PI * frequency_hz * t_s + 0.5 * k as f64).cos();
            }
            arm.target_q = arm.q;
        } else {
            arm.qd = [0.0; 6];
            arm.target_q = arm.q;
        }
        // The contact a push made lasts until the arm has backed out to where it began (the
        // object then counts as taken: the next push meets a fresh one).
        let flange = self.cfg.kinematics.fk(&arm.q).translation.vector;
        arm.force_n = match arm.push.as_mut() {
            Some(p) if pushing || (flange - p.start_m).dot(&p.direction) > 1e-3 => {
                p.force(&self.cfg.contact, &flange)
            }
            _ => {
                arm.push = None;
                0.0
            }
        };
        let mut s = stats.lock().unwrap_or_else(|e| e.into_inner());
        if pushing && !stopped {
            s.push_cycles += 1;
            s.max_push_force_n = s.max_push_force_n.max(arm.force_n);
        }
        if (servo || pushing) && !stopped {
            s.servo_cycles += 1;
            let step = arm
                .q
                .iter()
                .zip(&previous)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            s.max_step_rad = s.max_step_rad.max(step);
            for k in 0..6 {
                s.servo_q_min[k] = s.servo_q_min[k].min(arm.q[k]);
                s.servo_q_max[k] = s.servo_q_max[k].max(arm.q[k]);
            }
        }
        s.q = arm.q;
    }

    /// One force-mode cycle: the flange moves along the push direction at the admittance
    /// law's speed, through inverse kinematics from the current joints.
    fn push_step(&mut self, arm: &mut Arm) {
        let kin = &self.cfg.kinematics;
        let raw = Vector3::new(
            self.double_regs[6],
            self.double_regs[7],
            self.double_regs[8],
        );
        let Some(direction) = raw.try_normalize(1e-9) else {
            arm.qd = [0.0; 6];
            return;
        };
        let pose = kin.fk(&arm.q);
        let same = arm
            .push
            .is_some_and(|p| (p.direction - direction).norm() < 1e-6);
        if !same {
            arm.push = Some(Push {
                start_m: pose.translation.vector,
                direction,
                slid_m: 0.0,
            });
        }
        let (wanted_n, limit) = (self.double_regs[9], self.double_regs[10].abs());
        let speed = (ADMITTANCE_M_S_PER_N * (wanted_n - arm.force_n)).clamp(-limit, limit);
        let moved = Translation3::from(direction * speed * CYCLE_S) * pose;
        let previous = arm.q;
        // The IK solution nearest the current joints: the arm's branch, never a jump.
        let (lo, hi) = ([-4.0 * PI; 6], [4.0 * PI; 6]);
        if let Some(q) = kin.ik_nearest(&moved, &previous, &lo, &hi) {
            arm.q = q;
        }
        arm.qd = std::array::from_fn(|k| (arm.q[k] - previous[k]) / CYCLE_S);
        arm.target_q = arm.q;
    }

    fn output_value(
        &self,
        name: &str,
        t: FieldType,
        arm: &Arm,
        t_s: f64,
        faults: &Faults,
    ) -> Value {
        let mode = faults.robot_mode.load(Ordering::Relaxed);
        match name {
            "timestamp" => Value::F64(t_s),
            "actual_q" => Value::V6(arm.q),
            "actual_qd" => Value::V6(arm.qd),
            "target_q" => Value::V6(arm.target_q),
            "robot_mode" => Value::I32(if mode == -2 {
                robot_mode::RUNNING
            } else {
                mode
            }),
            "safety_status" | "safety_mode" => {
                Value::I32(if faults.protective_stop.load(Ordering::Relaxed) {
                    safety_status::PROTECTIVE_STOP
                } else {
                    safety_status::NORMAL
                })
            }
            "runtime_state" => Value::U32(2), // playing
            "actual_TCP_force" => {
                let d = arm.push.map_or(Vector3::zeros(), |p| p.direction);
                let external = f64::from_bits(faults.external_force_n.load(Ordering::Relaxed));
                let f = -d * arm.force_n - Vector3::z() * external;
                Value::V6([f.x, f.y, f.z, 0.0, 0.0, 0.0])
            }
            "speed_scaling" | "target_speed_fraction" => Value::F64(1.0),
            n => {
                if let Some(k) = n
                    .strip_prefix("input_double_register_")
                    .and_then(|k| k.parse::<usize>().ok())
                {
                    return Value::F64(self.double_regs[k]);
                }
                if let Some(k) = n
                    .strip_prefix("input_int_register_")
                    .and_then(|k| k.parse::<usize>().ok())
                {
                    return Value::I32(self.int_regs[k]);
                }
                Value::zero(t)
            }
        }
    }

    /// Answer every whole package in the buffer; false when the client must be dropped.
    fn handle_packages(&mut self, stats: &Mutex<EmulatorStats>) -> std::io::Result<bool> {
        let mut at = 0;
        loop {
            let (cmd, payload, used) = match split_package(&self.buf[at..self.len]) {
                Ok(Some(p)) => (p.command, p.payload.to_vec(), p.len),
                Ok(None) => break,
                Err(_) => return Ok(false), // a corrupt stream: a controller drops the client
            };
            at += used;
            self.answer(cmd, &payload, stats)?;
        }
        self.buf.copy_within(at..self.len, 0);
        self.len -= at;
        Ok(true)
    }

    fn reply(&mut self, cmd: Command, payload: &[u8]) -> std::io::Result<()> {
        let mut pkg = Vec::with_capacity(3 + payload.len());
        write_package(&mut pkg, cmd, payload);
        // The answers are small; block for them.
        self.stream.set_nonblocking(false)?;
        let r = self.stream.write_all(&pkg);
        self.stream.set_nonblocking(true)?;
        r
    }

    fn answer(
        &mut self,
        cmd: Command,
        p: &[u8],
        stats: &Mutex<EmulatorStats>,
    ) -> std::io::Result<()> {
        match cmd {
            Command::RequestProtocolVersion => {
                let v = p.get(..2).map(|b| u16::from_be_bytes([b[0], b[1]]));
                self.reply(cmd, &[(v == Some(PROTOCOL_VERSION)) as u8])
            }
            Command::GetUrcontrolVersion => {
                let mut b = Vec::new();
                self.cfg.version.encode(&mut b);
                self.reply(cmd, &b)
            }
            Command::SetupOutputs => {
                let freq = p
                    .get(..8)
                    .map(|b| f64::from_be_bytes(b.try_into().unwrap()))
                    .unwrap_or(0.0);
                let (names, types) = recipe_request(p.get(8..).unwrap_or(&[]), output_type);
                let ok = freq > 0.0 && freq <= 500.0 && types.iter().all(Option::is_some);
                let answer = setup_answer(ok as u8, &types);
                if ok {
                    let divisor = (500.0 / freq).round().max(1.0) as u32;
                    let types = types.into_iter().map(Option::unwrap).collect();
                    self.outputs = Some((
                        Recipe {
                            id: 1,
                            names,
                            types,
                        },
                        divisor,
                    ));
                }
                self.reply(cmd, &answer)
            }
            Command::SetupInputs => {
                let (names, types) = recipe_request(p, input_type);
                let ok = types.iter().all(Option::is_some) && self.inputs.len() < 254;
                let id = if ok { self.inputs.len() as u8 + 1 } else { 0 };
                let answer = setup_answer(id, &types);
                if ok {
                    let types = types.into_iter().map(Option::unwrap).collect();
                    self.inputs.push(Recipe { id, names, types });
                }
                self.reply(cmd, &answer)
            }
            Command::Start => {
                self.started = self.outputs.is_some();
                self.reply(cmd, &[self.started as u8])
            }
            Command::Pause => {
                self.started = false;
                self.reply(cmd, &[1])
            }
            Command::DataPackage => {
                let Some(recipe) = p
                    .first()
                    .and_then(|id| self.inputs.iter().find(|r| r.id == *id))
                    .cloned()
                else {
                    return self.message(1, "input data package for an unknown recipe");
                };
                let mut vals = vec![Value::Bool(false); recipe.names.len()];
                if recipe.decode(p, &mut vals).is_err() {
                    return self.message(1, "malformed input data package");
                }
                for (name, v) in recipe.names.iter().zip(&vals) {
                    if let Some(k) = name
                        .strip_prefix("input_double_register_")
                        .and_then(|k| k.parse::<usize>().ok())
                    {
                        self.double_regs[k] = v.as_f64();
                    } else if let Some(k) = name
                        .strip_prefix("input_int_register_")
                        .and_then(|k| k.parse::<usize>().ok())
                    {
                        self.int_regs[k] = v.as_f64() as i32;
                    }
                }
                self.last_input = Instant::now();
                stats
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .inputs_received += 1;
                Ok(())
            }
            Command::TextMessage => Ok(()),
        }
    }

    fn message(&mut self, level: u8, text: &str) -> std::io::Result<()> {
        let mut b = Vec::new();
        TextMessage {
            level,
            message: text.into(),
            source: "dynamo-rtde-emulator".into(),
        }
        .encode(&mut b);
        self.reply(Command::TextMessage, &b)
    }
}
