//! The robot bridge: a UR controller's RTDE stream onto the `robot_state` service, on its
//! own thread, off the stages.
//!
//! Connect, negotiate, set up [`STATE_VARIABLES`] at 500 Hz, start; for every data package
//! map the controller's `timestamp` to CLOCK_MONOTONIC ([`ClockMap`]: offset and drift from
//! the least-delayed packages), and publish the joint state with the controller's modes. Any
//! failure (no connection, a closed or stalled stream, a malformed package) is recorded by
//! name, nothing is published, and the bridge reconnects after a back-off (100 ms doubling
//! to 1 s). The reach stage sees no fresh state and decides `robot_state_stale`: a lost
//! controller is a decision status, never a silent default.
//!
//! With execution on ([`crate::execution`], opt-in), the same connection also writes the
//! servo program's input registers every cycle: `input_double_register_0..5` the joint
//! target, `input_int_register_0` the mode (0 hold, 1 servo, 2 push in force mode),
//! `input_int_register_1` a heartbeat the program's RTDE watchdog checks,
//! `input_double_register_6..10` the push's direction, force and speed limit
//! (tools/robot/dynamo_servo.script). With `robot.gripper` set, an [`EpickLink`] thread
//! keeps the gripper's status fresh for the executor and takes its vacuum requests; each
//! finished pick's [`PickOutcome`] goes, as one JSON line, to the picks log.

use crate::execution::{ExecutionStats, Executor, PickOutcome, Servo};
use dynamo_epick::client::{EpickLink, LinkStats, UR_TOOL_SOCKET_PORT};
use dynamo_pipeline::frames::{GraspDecision, RobotState};
use dynamo_pipeline::rt::now_ns;
use dynamo_pipeline::transport::Transport;
use dynamo_rtde::emulator::{MODE_HOLD, MODE_PUSH, MODE_SERVO, SERVO_INPUTS};
use dynamo_rtde::protocol::Value;
use dynamo_rtde::{ClockMap, ControllerSample, RtdeClient, RtdeError, STATE_VARIABLES};
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A package later than this after the previous one ends the connection as stalled.
pub const STALL_TIMEOUT: Duration = Duration::from_millis(100);
/// Set-up steps' time limit.
const SETUP_TIMEOUT: Duration = Duration::from_secs(2);

/// What the bridge did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct BridgeStats {
    /// host:port.
    pub controller: String,
    /// The controller's software version (last connection).
    pub controller_version: String,
    /// Connections made.
    pub connections: u64,
    /// Data packages received.
    pub packages: u64,
    /// Robot states published.
    pub published: u64,
    /// Packages passed over for a newer one that had already arrived (the bridge was late).
    pub skipped: u64,
    /// Connection failures and lost streams, by kind: (name, count).
    pub faults: Vec<(String, u64)>,
    /// The last failure's message.
    pub last_error: Option<String>,
    /// Clock offset host - controller at the last package, ms.
    pub clock_offset_ms: Option<f64>,
    /// Estimated drift of the host clock against the controller's, ppm.
    pub clock_drift_ppm: Option<f64>,
    /// Inter-arrival time of packages: p50, p99, max, microseconds (the first 65 536
    /// intervals, about 2 minutes; reported when the bridge stops).
    pub inter_arrival_us: Option<[f64; 3]>,
    /// Packages whose mapped measurement time lay after their reception (the fit lagging a
    /// drop in delay; their time is then the reception's).
    pub mapped_after_reception: u64,
    /// Execution's tally (with `robot.execute` and `--execute`).
    pub execution: Option<ExecutionStats>,
    /// The gripper link's tally (with `robot.gripper`).
    pub gripper: Option<LinkStats>,
    /// Picks finished (each one JSON line in the picks log, when one is written).
    pub picks_logged: u64,
    /// Pick outcomes the picks log lost: its queue full (64 behind) or a failed write.
    pub picks_lost: u64,
}

impl BridgeStats {
    fn fault(&mut self, e: &RtdeError) {
        let kind = match e {
            RtdeError::Connect { .. } => "connect",
            RtdeError::Io { .. } => "io",
            RtdeError::Closed { .. } => "closed",
            RtdeError::Timeout { .. } => "stalled",
            RtdeError::Protocol { .. } => "malformed",
            RtdeError::VersionRefused { .. } => "version_refused",
            RtdeError::Variable { .. } => "variable",
            RtdeError::Refused { .. } => "refused",
            RtdeError::WrongRecipe { .. } => "wrong_recipe",
        };
        match self.faults.iter_mut().find(|(k, _)| k == kind) {
            Some((_, n)) => *n += 1,
            None => self.faults.push((kind.to_string(), 1)),
        }
        self.last_error = Some(e.to_string());
    }
}

/// A running bridge; [`RobotBridge::stop`] joins it.
pub struct RobotBridge {
    stop: Arc<AtomicBool>,
    stats: Arc<Mutex<BridgeStats>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl RobotBridge {
    /// Start bridging the controller at `addr` (host:port) onto `transport`'s `robot_state`
    /// (the service is opened on the bridge's thread before this returns). With `execute`,
    /// grasp decisions are executed on the arm: the caller has checked the opt-in; its
    /// `robot.gripper` names the gripper, and each pick's outcome is appended to `picks_log`
    /// (JSON lines) if given.
    pub fn start(
        transport: &Transport,
        addr: &str,
        execute: Option<&dynamo_rt_config::Config>,
        picks_log: Option<&std::path::Path>,
    ) -> anyhow::Result<Self> {
        let execute = execute.cloned();
        let gripper = match execute.as_ref().map(|c| c.robot.gripper.as_str()) {
            Some(url) if !url.is_empty() => Some(
                EpickLink::start(&gripper_address(url)?, Duration::from_millis(10))
                    .map_err(|e| anyhow::anyhow!("starting the gripper link: {e}"))?,
            ),
            _ => None,
        };
        let picks = match picks_log {
            Some(path) => Some(PicksLog::create(path)?),
            None => None,
        };
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(Mutex::new(BridgeStats {
            controller: addr.to_string(),
            ..Default::default()
        }));
        let (s, st, addr, transport) = (
            Arc::clone(&stop),
            Arc::clone(&stats),
            addr.to_string(),
            transport.clone(),
        );
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("dynamo-robot-bridge".into())
            .spawn(move || {
                // iceoryx2 ports, and ruckig inside the executor, stay on this thread.
                let mut executor = execute.as_ref().map(Executor::new);
                let opened = transport
                    .node(&format!("dynamo_robot_bridge_{}", std::process::id()))
                    .and_then(|node| {
                        let p = transport.publisher::<RobotState>(&node)?;
                        let d = match executor {
                            Some(_) => Some(transport.subscriber::<GraspDecision>(&node)?),
                            None => None,
                        };
                        Ok((node, p, d))
                    });
                match opened {
                    Ok((_node, mut publisher, decisions)) => {
                        let _ = ready_tx.send(Ok(()));
                        let mut exec = executor.as_mut().zip(decisions.as_ref());
                        let mut io = ExecutionIo {
                            gripper: gripper.as_ref(),
                            picks: picks.as_ref(),
                            logged: 0,
                            lost: 0,
                        };
                        bridge_loop(&addr, &mut publisher, &mut exec, &mut io, &s, &st);
                        let mut stats = lock(&st);
                        if let Some(e) = &executor {
                            stats.execution = Some(e.summary());
                        }
                        stats.picks_logged = io.logged;
                        let lost = io.lost;
                        drop(stats);
                        let link = gripper.map(EpickLink::stop);
                        let write_failures = picks.map_or(0, PicksLog::close);
                        let mut stats = lock(&st);
                        stats.gripper = link;
                        stats.picks_lost = lost + write_failures;
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                    }
                }
            })?;
        match ready_rx.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(())) => Ok(Self {
                stop,
                stats,
                thread: Some(thread),
            }),
            Ok(Err(e)) => Err(anyhow::Error::new(e).context("robot bridge: opening robot_state")),
            Err(_) => anyhow::bail!("robot bridge: robot_state not opened within 10 s"),
        }
    }

    /// Wait until the first robot state is published, at most `timeout`; whether it was.
    /// (A pipeline started before it decides `robot_state_stale` for its first frames.)
    pub fn wait_first_state(&self, timeout: Duration) -> bool {
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if lock(&self.stats).published > 0 {
                return true;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        false
    }

    /// The tally so far.
    pub fn stats(&self) -> BridgeStats {
        lock(&self.stats).clone()
    }

    /// Stop and join; the final tally.
    pub fn stop(mut self) -> BridgeStats {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.stats()
    }
}

impl Drop for RobotBridge {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn lock(m: &Mutex<BridgeStats>) -> std::sync::MutexGuard<'_, BridgeStats> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The executor and the decisions it takes, when executing.
type Execution<'a> = Option<(
    &'a mut Executor,
    &'a dynamo_pipeline::transport::EdgeSubscriber<GraspDecision>,
)>;

/// The executor's gripper and picks log.
struct ExecutionIo<'a> {
    gripper: Option<&'a EpickLink>,
    picks: Option<&'a PicksLog>,
    logged: u64,
    /// Outcomes the log's full queue refused.
    lost: u64,
}

/// `epick://HOST[:PORT]` -> `HOST:PORT` (the UR tool socket's port by default).
pub fn gripper_address(url: &str) -> anyhow::Result<String> {
    let rest = url
        .strip_prefix("epick://")
        .ok_or_else(|| anyhow::anyhow!("robot.gripper {url:?}: expected epick://HOST[:PORT]"))?;
    if rest.is_empty() {
        anyhow::bail!("robot.gripper {url:?}: no host");
    }
    Ok(if rest.contains(':') {
        rest.to_string()
    } else {
        format!("{rest}:{UR_TOOL_SOCKET_PORT}")
    })
}

/// The picks log: a writer thread appending one JSON line per finished pick, so the 500 Hz
/// loop never waits on the disk; a full queue (64 picks behind) or a failed write is counted
/// (`picks_lost`), never silent.
struct PicksLog {
    tx: crossbeam_channel::Sender<PickOutcome>,
    thread: std::thread::JoinHandle<u64>,
}

impl PicksLog {
    fn create(path: &std::path::Path) -> anyhow::Result<Self> {
        use std::io::Write;
        let file = std::fs::File::create(path)
            .map_err(|e| anyhow::anyhow!("picks log {}: {e}", path.display()))?;
        let (tx, rx) = crossbeam_channel::bounded::<PickOutcome>(64);
        let thread = std::thread::Builder::new()
            .name("dynamo-picks-log".into())
            .spawn(move || {
                let mut w = std::io::BufWriter::new(file);
                let mut failures = 0u64;
                for pick in rx {
                    let written = serde_json::to_string(&pick)
                        .map_err(std::io::Error::other)
                        .and_then(|line| writeln!(w, "{line}"))
                        .and_then(|()| w.flush());
                    failures += written.is_err() as u64;
                }
                failures
            })?;
        Ok(Self { tx, thread })
    }

    /// Close the queue, wait for the writer; the writes that failed.
    fn close(self) -> u64 {
        drop(self.tx);
        self.thread.join().unwrap_or(0)
    }
}

fn bridge_loop(
    addr: &str,
    publisher: &mut dynamo_pipeline::transport::EdgePublisher<RobotState>,
    exec: &mut Execution<'_>,
    io: &mut ExecutionIo<'_>,
    stop: &AtomicBool,
    stats: &Mutex<BridgeStats>,
) {
    let mut backoff = Duration::from_millis(100);
    let mut clock = ClockMap::new();
    let mut gaps_us: Vec<f64> = Vec::with_capacity(1 << 16);
    let mut sequence = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let result = stream(
            addr,
            publisher,
            exec,
            io,
            stop,
            stats,
            &mut clock,
            &mut gaps_us,
            &mut sequence,
        );
        if let Some((e, _)) = exec {
            e.connection_ended(result.is_err());
            log_finished_picks(e, io);
            lock(stats).execution = Some(e.summary());
        }
        if let Err(e) = result {
            lock(stats).fault(&e);
        }
        // A controller that comes back may have rebooted: its clock starts again.
        clock.reset();
        let until = Instant::now() + backoff;
        while !stop.load(Ordering::Relaxed) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(5));
        }
        backoff = (backoff * 2).min(Duration::from_secs(1));
    }
    lock(stats).inter_arrival_us = crate::report::p50_p99_max(&mut gaps_us);
}

/// One connection: set up, then publish (and execute) until it fails or `stop`.
#[allow(clippy::too_many_arguments)]
fn stream(
    addr: &str,
    publisher: &mut dynamo_pipeline::transport::EdgePublisher<RobotState>,
    exec: &mut Execution<'_>,
    io: &mut ExecutionIo<'_>,
    stop: &AtomicBool,
    stats: &Mutex<BridgeStats>,
    clock: &mut ClockMap,
    gaps_us: &mut Vec<f64>,
    sequence: &mut u64,
) -> Result<(), RtdeError> {
    let mut c = RtdeClient::connect(addr, SETUP_TIMEOUT)?;
    c.setup_outputs(500.0, &STATE_VARIABLES, SETUP_TIMEOUT)?;
    let inputs = match exec {
        Some(_) => Some(c.setup_inputs(&SERVO_INPUTS, SETUP_TIMEOUT)?),
        None => None,
    };
    c.start(SETUP_TIMEOUT)?;
    let mut servo_values = [Value::F64(0.0); SERVO_INPUTS.len()];
    let mut heartbeat = 0i32;
    let mut last_decision: Option<u64> = None;
    {
        let mut s = lock(stats);
        s.connections += 1;
        s.controller_version = c.version.to_string();
    }
    let mut values = [Value::Bool(false); 12];
    let mut previous: Option<(f64, [f64; 6], u64)> = None;
    while !stop.load(Ordering::Relaxed) {
        c.recv_latest(Instant::now() + STALL_TIMEOUT, &mut values)?;
        let received_ns = now_ns();
        let s = ControllerSample::from_values(&values);
        clock.observe(s.timestamp_s, received_ns);
        let time_ns = clock.to_host_ns(s.timestamp_s).unwrap_or(received_ns);
        // Accelerations from consecutive velocities on the controller's clock.
        let mut ddq = [0.0; 6];
        if let Some((t0, qd0, r0)) = previous {
            let dt = s.timestamp_s - t0;
            if dt > 0.0 && dt < 0.1 {
                for k in 0..6 {
                    ddq[k] = (s.actual_qd[k] - qd0[k]) / dt;
                }
            }
            if gaps_us.len() < gaps_us.capacity() {
                gaps_us.push((received_ns - r0) as f64 / 1e3);
            }
        }
        previous = Some((s.timestamp_s, s.actual_qd, received_ns));
        let state = RobotState {
            sequence: *sequence,
            time_ns: time_ns.min(received_ns),
            positions_rad: s.actual_q,
            velocities_rad_s: s.actual_qd,
            accelerations_rad_s2: ddq,
            robot_mode: s.robot_mode,
            safety_status: s.safety_status,
            modes_reported: 1,
            reserved: 0,
        };
        *sequence += 1;
        let published = match publisher.loan() {
            Ok(mut sample) => {
                *sample.payload_mut() = state;
                publisher.send(sample, Default::default()).is_ok()
            }
            Err(_) => false,
        };
        if let (Some((executor, decisions)), Some(inputs)) = (exec.as_mut(), &inputs) {
            let reading = io.gripper.and_then(EpickLink::latest);
            // A new decision is offered once; the executor refuses it unless idle and safe.
            if let Ok(Some(d)) = decisions.latest() {
                let seq = d.user_header().sequence;
                if last_decision != Some(seq) {
                    last_decision = Some(seq);
                    let _ = executor.offer(
                        d.payload(),
                        seq,
                        d.user_header().capture_time_ns,
                        &s,
                        reading,
                    );
                }
            }
            let servo = executor
                .step(&s, received_ns, reading)
                .unwrap_or(Servo::Off);
            if let (Some(r), Some(g)) = (executor.take_gripper_request(), io.gripper) {
                g.post(&r);
            }
            log_finished_picks(executor, io);
            let (target, mode, push) = match servo {
                Servo::Target(q) => (q, MODE_SERVO, [0.0; 5]),
                Servo::Push {
                    direction: d,
                    force_n,
                    speed_m_s,
                } => (
                    s.actual_q,
                    MODE_PUSH,
                    [d[0], d[1], d[2], force_n, speed_m_s],
                ),
                Servo::Off => (s.actual_q, MODE_HOLD, [0.0; 5]),
            };
            for k in 0..6 {
                servo_values[k] = Value::F64(target[k]);
            }
            heartbeat = heartbeat.wrapping_add(1);
            servo_values[6] = Value::I32(mode);
            servo_values[7] = Value::I32(heartbeat);
            for k in 0..5 {
                servo_values[8 + k] = Value::F64(push[k]);
            }
            c.send_inputs(inputs, &servo_values)?;
        }
        let mut st = lock(stats);
        st.packages += 1;
        st.skipped = c.skipped;
        st.published += published as u64;
        st.mapped_after_reception += (time_ns > received_ns) as u64;
        st.clock_offset_ms = clock.offset_ns(s.timestamp_s).map(|o| o / 1e6);
        st.clock_drift_ppm = clock.drift_ppm();
    }
    Ok(())
}

/// Hand the picks finished since the last call to the picks log.
fn log_finished_picks(executor: &Executor, io: &mut ExecutionIo<'_>) {
    if executor.picks_finished > io.logged {
        io.logged = executor.picks_finished;
        if let Some(log) = io.picks {
            if log.tx.try_send(executor.last_outcome().clone()).is_err() {
                io.lost += 1;
            }
        }
    }
}
