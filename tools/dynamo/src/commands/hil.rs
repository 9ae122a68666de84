//! `dynamo hil`: hardware-in-the-loop harness. A camera emulator (the capture stage at the
//! camera rate with real timestamps, or an external driver), the pipeline, and a UR
//! controller emulator that publishes the joint state at 500 Hz, consumes decisions and
//! checks each against its deadline, counted in 2 ms control cycles:
//!
//! deadline = capture time + end-to-end budget; a decision is usable at the first control
//! cycle at or after its arrival; it is late if that cycle starts after the deadline.
//!
//! The run passes when no decision was late and every produced frame was decided or counted
//! as dropped; otherwise it exits 1 and names the stages that went over their budgets.

use crate::cli::{bad_input, load_config, BadInput, ConfigArgs};
use anyhow::{anyhow, Context, Result};
use clap::Args;
use dynamo_launcher::launch::{install_signal_flag, run_pipeline_for};
use dynamo_launcher::report::RunReport;
use dynamo_pipeline::frames::{GraspDecision, RobotState};
use dynamo_pipeline::rt::now_ns;
use dynamo_pipeline::ticker::Ticker;
use dynamo_pipeline::transport::Transport;
use dynamo_rt_config::{CameraSource, Config};
use serde::Serialize;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// UR e-Series RTDE control cycle, ns (500 Hz).
pub const CONTROL_CYCLE_NS: u64 = 2_000_000;

/// `dynamo hil`
#[derive(Args)]
pub struct HilArgs {
    /// Camera: `synthetic`, `replay` (with --replay DIR) or `external` (a driver publishes).
    #[arg(long, default_value = "synthetic")]
    camera: String,
    /// Recording for `--camera replay`.
    #[arg(long)]
    replay: Option<PathBuf>,
    /// Robot: `emulator` (built in, 500 Hz on the robot_state service), `rtde://HOST[:PORT]`
    /// (a UR controller or URSim over RTDE, through the robot bridge), `rtde-emulator` (the
    /// RTDE controller emulator on 127.0.0.1, through the same bridge and protocol), or
    /// `external` (another process publishes robot_state). Except with `emulator`, deadlines
    /// are checked at the pipeline's decision monitor.
    #[arg(long, default_value = "emulator")]
    robot: String,
    /// Execute grasp decisions on the arm (with `robot.execute = true` and an RTDE robot):
    /// the motion to the pre-grasp, servoed at 500 Hz. Off by default.
    #[arg(long)]
    execute: bool,
    /// With --execute: the suction gripper, `epick://HOST[:PORT]` or `epick-emulator` (an
    /// emulated EPick whose seal follows the emulated arm's push force; needs `--robot
    /// rtde-emulator`). Sets robot.gripper.
    #[arg(long)]
    gripper: Option<String>,
    /// With --execute: append each pick's outcome to this file, one JSON line per pick.
    #[arg(long, value_name = "FILE.jsonl")]
    picks: Option<PathBuf>,
    /// With `--robot rtde-emulator`: inject a fault into the emulated controller, `KIND@S`
    /// seconds into the run: `drop` (close the connection), `malformed` (one corrupt package),
    /// `stall:MS` (stop sending for MS ms), `protective-stop:MS` (a protective stop for MS
    /// ms). Repeatable.
    #[arg(long = "fault", value_name = "KIND@S")]
    faults: Vec<String>,
    /// Test duration, seconds.
    #[arg(long, default_value_t = 60.0)]
    duration: f64,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    config: ConfigArgs,
}

/// What the controller emulator saw.
#[derive(Debug, Default, Clone, Serialize)]
pub struct ControllerTally {
    /// Control cycles run.
    pub cycles: u64,
    /// Cycles that started more than one cycle late (the emulator's own scheduling jitter).
    pub overrun_cycles: u64,
    /// Decisions consumed.
    pub decisions: u64,
    /// Decisions usable only after their deadline.
    pub late: u64,
    /// Worst lateness, control cycles.
    pub worst_late_cycles: u64,
    /// Decisions lost on the decision edge before the controller read them.
    pub drops: u64,
    /// Robot-state samples published.
    pub states_published: u64,
}

/// The UR controller emulator loop (500 Hz) until `stop`.
pub fn run_controller(
    transport: &Transport,
    cfg: &Config,
    stop: &AtomicBool,
    ready: std::sync::mpsc::Sender<()>,
) -> Result<ControllerTally> {
    // The controller runs above every stage, as a robot controller would: with SCHED_FIFO
    // stages it gets the next priority up (a warning if not permitted).
    let top = cfg.stages.max_priority();
    if top > 0 {
        if let Err(e) = dynamo_pipeline::rt::set_fifo_priority((top + 1).min(99)) {
            eprintln!("warning: UR emulator: {e}");
        }
    }
    let node = transport.node(&format!("dynamo_ur_emulator_{}", std::process::id()))?;
    let mut state_pub = transport.publisher::<RobotState>(&node)?;
    let decisions = transport.subscriber::<GraspDecision>(&node)?;
    let budget_ns = cfg.pipeline.end_to_end_budget_us * 1000;
    let mut t = ControllerTally::default();
    let q = cfg.robot.home_pose_rad;
    let _ = ready.send(());
    // The control cycle on absolute deadlines; a cycle woken more than a period late is an
    // overrun (the ticker then skips, never bursts).
    let mut ticker = Ticker::new(CONTROL_CYCLE_NS, now_ns());
    while let Some(tick) = ticker.wait(stop) {
        let cycle_start = tick.woke_ns;
        if tick.lateness_ns() > CONTROL_CYCLE_NS {
            t.overrun_cycles += 1;
        }
        // Publish the joint state of this cycle (the arm rests at its home pose).
        if let Ok(mut s) = state_pub.loan() {
            *s.payload_mut() = RobotState {
                sequence: t.cycles,
                time_ns: cycle_start,
                positions_rad: q,
                velocities_rad_s: [0.0; 6],
                accelerations_rad_s2: [0.0; 6],
                robot_mode: dynamo_pipeline::frames::UR_ROBOT_MODE_RUNNING,
                safety_status: 1,
                modes_reported: 1,
                reserved: 0,
            };
            let _ = state_pub.send(s, Default::default());
            t.states_published += 1;
        }
        // Consume every decision that arrived since the last cycle.
        while let Some(d) = decisions.next()? {
            t.decisions += 1;
            let deadline = d.user_header().capture_time_ns + budget_ns;
            if cycle_start > deadline {
                t.late += 1;
                t.worst_late_cycles = t
                    .worst_late_cycles
                    .max((cycle_start - deadline).div_ceil(CONTROL_CYCLE_NS));
            }
        }
        t.cycles += 1;
    }
    t.drops = decisions.drops();
    Ok(t)
}

/// The HIL verdict.
#[derive(Debug, Serialize)]
pub struct HilSummary {
    /// Pass / fail.
    pub passed: bool,
    /// Why it failed (empty when it passed).
    pub failures: Vec<String>,
    /// Controller emulator tally (none with an external robot).
    pub controller: Option<ControllerTally>,
    /// The RTDE robot bridge's tally (with `rtde://` or `rtde-emulator`).
    pub bridge: Option<dynamo_launcher::robot_bridge::BridgeStats>,
    /// The RTDE controller emulator's tally (with `rtde-emulator`).
    pub emulator: Option<dynamo_rtde::emulator::EmulatorStats>,
    /// The emulated gripper's tally (with `--gripper epick-emulator`).
    pub gripper_emulator: Option<dynamo_epick::emulator::EmulatorStats>,
    /// Faults injected: (kind, seconds into the run).
    pub injected: Vec<(String, f64)>,
    /// The pipeline's own report.
    pub run: RunReport,
}

/// A fault to inject into the RTDE emulator.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Fault {
    Drop,
    Malformed,
    Stall(u64),
    ProtectiveStop(u64),
    /// An external force on the tool for 200 ms (a collision), N.
    Collision(u64),
    /// The held object drops off the emulated gripper.
    GripperDrop,
    /// The emulated gripper reports this gFLT code for 1 s.
    GripperCode(u8),
    /// The gripper's Modbus connection drops.
    GripperDisconnect,
}

fn parse_fault(s: &str) -> Result<(Fault, f64)> {
    let bad = || {
        BadInput(format!(
            "--fault {s:?}: expected drop@S, malformed@S, stall:MS@S, protective-stop:MS@S, collision:N@S, gripper-drop@S, gripper-fault:CODE@S or gripper-disconnect@S"
        ))
    };
    let (kind, at) = s.split_once('@').ok_or_else(bad)?;
    let at: f64 = at.parse().map_err(|_| bad())?;
    if !(at.is_finite() && at >= 0.0) {
        return Err(bad().into());
    }
    let ms = |v: &str| v.parse::<u64>().ok().filter(|m| (1..=60_000).contains(m));
    let f = match kind.split_once(':') {
        None if kind == "drop" => Fault::Drop,
        None if kind == "malformed" => Fault::Malformed,
        Some(("stall", m)) => Fault::Stall(ms(m).ok_or_else(bad)?),
        Some(("protective-stop", m)) => Fault::ProtectiveStop(ms(m).ok_or_else(bad)?),
        Some(("collision", n)) => Fault::Collision(
            n.parse::<u64>()
                .ok()
                .filter(|n| (1..=1000).contains(n))
                .ok_or_else(bad)?,
        ),
        None if kind == "gripper-drop" => Fault::GripperDrop,
        None if kind == "gripper-disconnect" => Fault::GripperDisconnect,
        Some(("gripper-fault", c)) => Fault::GripperCode(
            c.parse::<u8>()
                .ok()
                .filter(|c| (1..=15).contains(c))
                .ok_or_else(bad)?,
        ),
        _ => return Err(bad().into()),
    };
    Ok((f, at))
}

/// Inject `faults` into the emulators' switches on schedule, until `stop` (a thread of the
/// caller's).
fn inject(
    emu: &dynamo_rtde::emulator::Faults,
    gripper: Option<&dynamo_epick::emulator::Faults>,
    faults: &[(Fault, f64)],
    stop: &AtomicBool,
) {
    let t0 = std::time::Instant::now();
    let mut events: Vec<(f64, Fault, bool)> = Vec::new();
    for (f, at) in faults {
        events.push((*at, *f, true));
        let lasts_s = match f {
            Fault::ProtectiveStop(ms) => Some(*ms as f64 / 1e3),
            Fault::Collision(_) => Some(0.2),
            Fault::GripperCode(_) => Some(1.0),
            _ => None,
        };
        if let Some(d) = lasts_s {
            events.push((at + d, *f, false));
        }
    }
    events.sort_by(|a, b| a.0.total_cmp(&b.0));
    for (at, f, on) in events {
        while t0.elapsed().as_secs_f64() < at {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        match f {
            Fault::Drop => emu.drop_connection.store(true, Ordering::Relaxed),
            Fault::Malformed => emu.malformed.store(true, Ordering::Relaxed),
            Fault::Stall(ms) => emu.stall_ms.store(ms, Ordering::Relaxed),
            Fault::ProtectiveStop(_) => emu.protective_stop.store(on, Ordering::Relaxed),
            Fault::Collision(n) => emu
                .external_force_n
                .store(if on { n as f64 } else { 0.0 }.to_bits(), Ordering::Relaxed),
            Fault::GripperDrop => {
                if let Some(g) = gripper {
                    g.drop_object.store(true, Ordering::Relaxed)
                }
            }
            Fault::GripperCode(code) => {
                if let Some(g) = gripper {
                    g.fault_code
                        .store(if on { code } else { 0 }, Ordering::Relaxed)
                }
            }
            Fault::GripperDisconnect => {
                if let Some(g) = gripper {
                    g.drop_connection.store(true, Ordering::Relaxed)
                }
            }
        }
    }
}

fn verdict(report: &RunReport, controller: Option<&ControllerTally>) -> Vec<String> {
    let mut f = Vec::new();
    let late = controller.map_or(report.late_decisions, |c| c.late);
    let decided = controller.map_or(report.frames.decided, |c| c.decisions);
    if late > 0 {
        let worst = controller.map_or(String::new(), |c| {
            format!(", worst {} control cycles late", c.worst_late_cycles)
        });
        let mut msg = format!("deadline missed for {late} of {decided} decisions{worst}");
        let mut over: Vec<String> = report
            .stages
            .iter()
            .filter(|s| s.misses > 0)
            .map(|s| {
                format!(
                    "stage {} exceeded its {} us budget in {} frames (p99 {:.0} us)",
                    s.name, s.budget_us, s.misses, s.processing.p99_us
                )
            })
            .collect();
        if over.is_empty() {
            // No stage over budget: name the one with the largest share of the latency.
            if let Some(s) = report.stages.iter().max_by(|a, b| {
                (a.processing.p99_us / a.budget_us as f64)
                    .total_cmp(&(b.processing.p99_us / b.budget_us as f64))
            }) {
                over.push(format!(
                    "no stage over budget; closest: stage {} at p99 {:.0} us of {} us",
                    s.name, s.processing.p99_us, s.budget_us
                ));
            }
        }
        msg.push_str(": ");
        msg.push_str(&over.join("; "));
        f.push(msg);
    }
    if let Some(u) = report.frames.unaccounted {
        if u != 0 {
            f.push(format!("{u} frame(s) lost without being counted"));
        }
    }
    if report.frames.decided == 0 {
        f.push("no decision at all".into());
    }
    for status in ["robot_state_stale", "robot_not_ready"] {
        if let Some(n) = report.decisions.get(status).filter(|n| **n > 0) {
            f.push(format!(
                "{n} decision(s) {status}: the robot state was missing, old or not ready"
            ));
        }
    }
    for e in &report.errors {
        f.push(format!("stage error: {e}"));
    }
    f
}

/// `dynamo hil`
pub fn hil(a: HilArgs) -> Result<ExitCode> {
    let mut cfg = load_config(&a.config)?;
    if !(a.duration.is_finite() && a.duration > 0.0) {
        return bad_input(format!("--duration {}: must be > 0 seconds", a.duration));
    }
    cfg.camera.source = match a.camera.as_str() {
        "synthetic" => CameraSource::Synthetic,
        "external" => CameraSource::External,
        "replay" => {
            let dir = a
                .replay
                .as_ref()
                .ok_or_else(|| anyhow!("--camera replay needs --replay DIR"))?;
            cfg.camera.replay_dir = dir.display().to_string();
            CameraSource::Replay
        }
        other => return bad_input(format!("--camera {other:?}: synthetic, replay or external")),
    };
    let (emulate_robot, rtde) = match a.robot.as_str() {
        "emulator" => (true, None),
        "external" => (false, None),
        "rtde-emulator" => (false, Some(None)),
        url if url.starts_with("rtde://") => (
            false,
            Some(Some(crate::commands::robot::rtde_address(url)?)),
        ),
        other => {
            return bad_input(format!(
                "--robot {other:?}: emulator, rtde://HOST[:PORT], rtde-emulator or external"
            ))
        }
    };
    cfg.robot.state_from_service = true;
    if let Some(g) = &a.gripper {
        cfg.robot.gripper = g.clone();
    }
    cfg.validate().context("invalid configuration")?;
    if cfg.robot.gripper == "epick-emulator" && a.robot != "rtde-emulator" {
        return bad_input("--gripper epick-emulator needs --robot rtde-emulator (its seal follows the emulated arm's push)");
    }
    // Every argument is checked before anything is started: a refused command leaves no
    // service, thread or shared memory behind.
    let faults: Vec<(Fault, f64)> = a
        .faults
        .iter()
        .map(|f| parse_fault(f))
        .collect::<Result<_>>()?;
    if !faults.is_empty() && a.robot != "rtde-emulator" {
        return bad_input("--fault needs --robot rtde-emulator");
    }
    let gripper_fault = faults.iter().any(|(f, _)| {
        matches!(
            f,
            Fault::GripperDrop | Fault::GripperCode(_) | Fault::GripperDisconnect
        )
    });
    if gripper_fault && cfg.robot.gripper != "epick-emulator" {
        return bad_input("--fault gripper-*: needs --gripper epick-emulator");
    }
    // Execution: opt-in twice (the flag for this run, the switch in the configuration), and
    // only over RTDE.
    let execute =
        crate::commands::robot::execution_opt_in(a.execute, cfg.robot.execute, rtde.is_some())?;
    if a.picks.is_some() && !execute {
        return bad_input("--picks: records executed picks; it needs --execute");
    }
    let stop = install_signal_flag()?;
    let transport = Transport::from_config(&cfg)?;
    let ctl_stop = Arc::new(AtomicBool::new(false));
    let controller = if emulate_robot {
        let (tx, rx) = std::sync::mpsc::channel();
        let (transport, cfg2, s) = (transport.clone(), cfg.clone(), Arc::clone(&ctl_stop));
        let h = std::thread::Builder::new()
            .name("dynamo-ur-emulator".into())
            .spawn(move || run_controller(&transport, &cfg2, &s, tx))?;
        rx.recv_timeout(Duration::from_secs(10))
            .map_err(|_| anyhow!("UR emulator did not start"))?;
        Some(h)
    } else {
        None
    };
    // RTDE: the bridge (and, for rtde-emulator, the controller emulator it talks to).
    let rtde_emulator = match &rtde {
        Some(None) => Some(
            dynamo_rtde::RtdeEmulator::start(
                "127.0.0.1:0",
                crate::commands::robot::emulator_for(&cfg),
            )
            .context("starting the RTDE emulator")?,
        ),
        _ => None,
    };
    let gripper_emulator = match &rtde_emulator {
        Some(emu) if cfg.robot.gripper == "epick-emulator" => {
            let g = dynamo_epick::emulator::EpickEmulator::start(
                "127.0.0.1:0",
                dynamo_epick::emulator::EmulatorConfig::default(),
                emu.cup_force(),
            )
            .context("starting the EPick emulator")?;
            cfg.robot.gripper = format!("epick://{}", g.addr());
            Some(g)
        }
        _ => None,
    };
    let execute = execute.then_some(&cfg);
    let picks = a.picks.as_deref();
    let bridge = match (&rtde, &rtde_emulator) {
        (Some(Some(addr)), _) => Some(dynamo_launcher::robot_bridge::RobotBridge::start(
            &transport, addr, execute, picks,
        )?),
        (Some(None), Some(emu)) => Some(dynamo_launcher::robot_bridge::RobotBridge::start(
            &transport,
            &emu.addr().to_string(),
            execute,
            picks,
        )?),
        _ => None,
    };
    if let Some(b) = &bridge {
        if !b.wait_first_state(Duration::from_secs(2)) {
            eprintln!(
                "warning: no robot state from {} within 2 s; decisions stay robot_state_stale until it comes",
                b.stats().controller
            );
        }
    }
    let inject_stop = AtomicBool::new(false);
    let report = std::thread::scope(|scope| {
        if let Some(emu) = &rtde_emulator {
            if !faults.is_empty() {
                let (f, s) = (&faults, &inject_stop);
                let g = gripper_emulator.as_ref().map(|g| g.faults());
                scope.spawn(move || inject(emu.faults(), g, f, s));
            }
        }
        let r = run_pipeline_for(
            &dynamo_launcher::graph::pipeline_graph(),
            &cfg,
            Duration::from_secs_f64(a.duration),
            stop,
        );
        inject_stop.store(true, Ordering::Relaxed);
        r
    });
    let bridge = bridge.map(|b| b.stop());
    let emulator_stats = rtde_emulator.as_ref().map(|e| e.stats());
    let gripper_emulator_stats = gripper_emulator.as_ref().map(|g| g.stats());
    drop(gripper_emulator);
    drop(rtde_emulator);
    ctl_stop.store(true, Ordering::Relaxed);
    let tally = match controller {
        Some(h) => Some(h.join().map_err(|_| anyhow!("UR emulator panicked"))??),
        None => None,
    };
    let report = report?;
    let mut failures = verdict(&report, tally.as_ref());
    if let Some(x) = bridge.as_ref().and_then(|b| b.execution.as_ref()) {
        if x.targets_outside_limits > 0 {
            failures.push(format!(
                "{} servo target(s) outside the joint limits",
                x.targets_outside_limits
            ));
        }
    }
    if let Some(e) = &emulator_stats {
        let (lo, hi) = cfg.robot.position_limits_rad();
        for k in 0..6 {
            if e.servo_cycles > 0
                && (e.servo_q_min[k] < lo[k] - 1e-9 || e.servo_q_max[k] > hi[k] + 1e-9)
            {
                failures.push(format!(
                    "joint {k} left its limits while servoing: {:.4}..{:.4} rad, limits {:.4}..{:.4}",
                    e.servo_q_min[k], e.servo_q_max[k], lo[k], hi[k]
                ));
            }
        }
    }
    let summary = HilSummary {
        passed: failures.is_empty(),
        failures,
        controller: tally,
        bridge,
        emulator: emulator_stats,
        gripper_emulator: gripper_emulator_stats,
        injected: faults
            .iter()
            .map(|(f, at)| (format!("{f:?}"), *at))
            .collect(),
        run: report,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print!("{}", summary.run.table());
        if let Some(c) = &summary.controller {
            println!(
                "controller: {} cycles at 500 Hz ({} overruns), {} decisions, {} late (worst {} cycles), {} lost on the decision edge",
                c.cycles, c.overrun_cycles, c.decisions, c.late, c.worst_late_cycles, c.drops
            );
        }
        if let Some(b) = &summary.bridge {
            println!(
                "robot bridge: {} (URControl {}), {} connection(s), {} packages, {} states published, inter-arrival p50/p99/max {} us, clock offset {} ms drift {}, faults {:?}",
                b.controller,
                b.controller_version,
                b.connections,
                b.packages,
                b.published,
                b.inter_arrival_us.map_or("-".into(), |q| format!("{:.0}/{:.0}/{:.0}", q[0], q[1], q[2])),
                b.clock_offset_ms.map_or("-".into(), |o| format!("{o:.3}")),
                b.clock_drift_ppm.map_or("-".into(), |d| format!("{d:+.1} ppm")),
                b.faults
            );
        }
        if let Some(x) = summary.bridge.as_ref().and_then(|b| b.execution.as_ref()) {
            println!(
                "execution: {} motion(s) started, {} reached the pre-grasp, {} push(es), outcomes {:?}, aborted {:?}, refused {:?}, {} servo targets, capture to first servo target p50/p99/max {} us, max tracking error {:.4} rad",
                x.started,
                x.reached_pregrasp,
                x.pushes,
                x.outcomes,
                x.aborted,
                x.refused,
                x.targets_sent,
                x.capture_to_first_target_us.map_or("-".into(), |q| format!("{:.0}/{:.0}/{:.0}", q[0], q[1], q[2])),
                x.max_tracking_error_rad
            );
        }
        if let Some(g) = summary.bridge.as_ref().and_then(|b| b.gripper.as_ref()) {
            println!(
                "gripper: EPick at {}, {} connection(s), {} status reads, {} requests, exchange p50/max {} us, faults {:?}; picks logged {}, lost {}",
                g.gripper,
                g.connections,
                g.polls,
                g.requests,
                g.exchange_us.map_or("-".into(), |q| format!("{:.0}/{:.0}", q[0], q[1])),
                g.faults,
                summary.bridge.as_ref().map_or(0, |b| b.picks_logged),
                summary.bridge.as_ref().map_or(0, |b| b.picks_lost),
            );
        }
        if summary.passed {
            println!("HIL PASSED: every decision met its deadline, every frame is accounted for");
        } else {
            for f in &summary.failures {
                println!("HIL FAILED: {f}");
            }
        }
    }
    Ok(if summary.passed {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
