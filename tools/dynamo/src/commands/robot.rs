//! `dynamo robot`: the UR controller over RTDE. `emulate` serves an emulated controller's
//! RTDE port (for HIL runs and for other RTDE clients); `state` reads a controller's stream
//! (a real UR, URSim, or the emulator) and reports its rate, jitter, clock mapping and modes;
//! `gripper` reads (and optionally tries) a Robotiq EPick over Modbus RTU.

use crate::cli::{bad_input, load_config, ConfigArgs};
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use dynamo_launcher::launch::install_signal_flag;
use dynamo_pipeline::rt::now_ns;
use dynamo_rtde::protocol::{Value, RTDE_PORT};
use dynamo_rtde::variables::{robot_mode, safety_status};
use dynamo_rtde::{
    ClockMap, ControllerSample, EmulatorConfig, Motion, RtdeClient, RtdeEmulator, STATE_VARIABLES,
};
use serde_json::json;
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// `dynamo robot ...`
#[derive(Subcommand)]
pub enum RobotCommand {
    /// Serve an emulated UR e-Series controller's RTDE interface until SIGINT/SIGTERM.
    Emulate(EmulateArgs),
    /// Read a controller's RTDE stream: rate, jitter, clock offset and drift, modes.
    State(StateArgs),
    /// Read a Robotiq EPick's status over Modbus RTU (activating it if it is not).
    Gripper(GripperArgs),
    /// Turn a run's picks log and MCAP recording into a labelled dataset in the
    /// `dynamo sim gen` format (real picks for tools/train).
    Dataset(crate::commands::pick_dataset::DatasetArgs),
}

/// `dynamo robot gripper`
#[derive(Args)]
pub struct GripperArgs {
    /// `epick://HOST[:PORT]` (the UR tool socket, port 54321, by default).
    url: String,
    /// Also grip for this many seconds and release (moves nothing but the vacuum).
    #[arg(long)]
    grip_s: Option<f64>,
    /// JSON output.
    #[arg(long)]
    json: bool,
}

/// `dynamo robot emulate`
#[derive(Args)]
pub struct EmulateArgs {
    /// Address to listen on (the controller's port is 30004).
    #[arg(long, default_value = "127.0.0.1:30004")]
    bind: String,
    /// `hold` (rest at the home pose) or `sine` (every joint on a sine about it).
    #[arg(long, default_value = "hold")]
    motion: String,
    /// Sine amplitude, rad.
    #[arg(long, default_value_t = 0.2)]
    amplitude_rad: f64,
    /// Sine frequency, Hz.
    #[arg(long, default_value_t = 0.5)]
    frequency_hz: f64,
    /// Controller clock rate error, ppm.
    #[arg(long, default_value_t = 0.0)]
    drift_ppm: f64,
    /// Also serve an emulated EPick (Modbus RTU over TCP) on this address; its seal follows
    /// the emulated arm's push force.
    #[arg(long, value_name = "BIND")]
    epick: Option<String>,
    #[command(flatten)]
    config: ConfigArgs,
}

/// `dynamo robot state`
#[derive(Args)]
pub struct StateArgs {
    /// `rtde://HOST[:PORT]` (port 30004 by default).
    url: String,
    /// Packages to read.
    #[arg(long, default_value_t = 2500)]
    samples: usize,
    /// JSON output.
    #[arg(long)]
    json: bool,
}

/// `dynamo robot`
pub fn robot(cmd: RobotCommand) -> Result<ExitCode> {
    match cmd {
        RobotCommand::Emulate(a) => emulate(a),
        RobotCommand::State(a) => state(a),
        RobotCommand::Gripper(a) => gripper(a),
        RobotCommand::Dataset(a) => crate::commands::pick_dataset::dataset(a),
    }
}

fn gripper(a: GripperArgs) -> Result<ExitCode> {
    let addr = match dynamo_launcher::robot_bridge::gripper_address(&a.url) {
        Ok(addr) => addr,
        Err(e) => return bad_input(e.to_string()),
    };
    let mut c = dynamo_epick::EpickClient::connect(
        &addr,
        dynamo_epick::registers::SLAVE,
        Duration::from_millis(500),
    )?;
    let mut status = c.status()?;
    let mut steps = vec![("read", status)];
    if !status.is_operational() {
        status = c.activate(Duration::from_secs(3))?;
        steps.push(("activated", status));
    }
    if let Some(secs) = a.grip_s {
        if !(secs.is_finite() && secs > 0.0 && secs <= 25.0) {
            return bad_input(format!("--grip-s {secs}: must be in (0, 25] s"));
        }
        c.request(&dynamo_epick::EpickRequest::grip(60.0, 15.0, secs))?;
        std::thread::sleep(Duration::from_secs_f64(secs));
        steps.push(("gripping", c.status()?));
        c.request(&dynamo_epick::EpickRequest::release())?;
        std::thread::sleep(Duration::from_millis(300));
        steps.push(("released", c.status()?));
    }
    if a.json {
        let v: Vec<_> = steps
            .iter()
            .map(|(k, s)| json!({"step": k, "status": s, "fault": s.fault.name()}))
            .collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for (k, s) in &steps {
            println!(
                "{k}: operational {}, object {:?}, actuator {:?}, fault {}, pressure {} kPa (request {})",
                s.is_operational(),
                s.object,
                s.actuator,
                s.fault.name(),
                s.pressure_kpa,
                s.pressure_request_kpa
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// host:port of an `rtde://` URL.
pub fn rtde_address(url: &str) -> Result<String> {
    let Some(rest) = url.strip_prefix("rtde://") else {
        return bad_input(format!("{url:?}: expected rtde://HOST[:PORT]"));
    };
    if rest.is_empty() {
        return bad_input(format!("{url:?}: no host"));
    }
    Ok(if rest.contains(':') {
        rest.to_string()
    } else {
        format!("{rest}:{RTDE_PORT}")
    })
}

/// The RTDE emulator for the configured arm: at its home pose, its joints following servo
/// targets with headroom over the planned speeds (twice the arm's limit; a real arm tracks
/// servoj targets within its limits, the cap only keeps a bad target from teleporting it).
/// A push meets the object at the pre-grasp's standoff.
pub fn emulator_for(cfg: &dynamo_rt_config::Config) -> EmulatorConfig {
    EmulatorConfig {
        max_joint_speed_rad_s: 2.0 * cfg.robot.max_speed_rad_s().into_iter().fold(0.0, f64::max),
        kinematics: dynamo_geometry::kinematics::UrKinematics::new(cfg.robot.dh_params()),
        contact: dynamo_rtde::emulator::ContactModel {
            surface_m: cfg.reach.pregrasp_distance_m,
            ..Default::default()
        },
        ..EmulatorConfig::holding(cfg.robot.home_pose_rad)
    }
}

/// Whether to execute: both opt-ins (`--execute`, `robot.execute`) and an RTDE robot, or
/// neither; anything in between is refused before anything starts (exit 2).
pub fn execution_opt_in(flag: bool, switch: bool, rtde: bool) -> Result<bool> {
    match (flag, switch, rtde) {
        (false, false, _) => Ok(false),
        (true, true, true) => Ok(true),
        (true, false, _) => bad_input("--execute: robot.execute = false in the configuration; both must be set to move the arm"),
        (false, true, _) => bad_input("robot.execute = true but --execute not given; both must be set to move the arm"),
        (true, true, false) => bad_input("--execute needs --robot rtde://HOST (or rtde-emulator with dynamo hil)"),
    }
}

fn emulate(a: EmulateArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let motion = match a.motion.as_str() {
        "hold" => Motion::Hold,
        "sine" => Motion::Sine {
            amplitude_rad: a.amplitude_rad,
            frequency_hz: a.frequency_hz,
        },
        other => return bad_input(format!("--motion {other:?}: hold or sine")),
    };
    let emu_cfg = dynamo_rtde::EmulatorConfig {
        motion,
        clock_drift_ppm: a.drift_ppm,
        ..emulator_for(&cfg)
    };
    let stop = install_signal_flag()?;
    let emu = RtdeEmulator::start(&a.bind, emu_cfg)
        .with_context(|| format!("listening on {}", a.bind))?;
    println!("listening on {}", emu.addr());
    let epick = match &a.epick {
        Some(bind) => {
            let g = dynamo_epick::emulator::EpickEmulator::start(
                bind,
                dynamo_epick::emulator::EmulatorConfig::default(),
                emu.cup_force(),
            )
            .with_context(|| format!("--epick {bind}"))?;
            println!("epick listening on {}", g.addr());
            Some(g)
        }
        None => None,
    };
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let s = emu.stats();
    eprintln!(
        "emulator: {} connection(s), {} packages sent, {} input packages",
        s.connections, s.packages_sent, s.inputs_received
    );
    if let Some(g) = epick {
        let s = g.stats();
        eprintln!(
            "epick emulator: {} connection(s), {} requests answered, {} bad frames",
            s.connections, s.answered, s.bad_frames
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn state(a: StateArgs) -> Result<ExitCode> {
    let addr = rtde_address(&a.url)?;
    if a.samples < 2 {
        return bad_input(format!("--samples {}: at least 2", a.samples));
    }
    let t = Duration::from_secs(5);
    let mut c = RtdeClient::connect(&addr, t)?;
    c.setup_outputs(500.0, &STATE_VARIABLES, t)?;
    c.start(t)?;
    let mut clock = ClockMap::new();
    let mut v = [Value::Bool(false); 12];
    let mut gaps_us = Vec::with_capacity(a.samples);
    let mut last = None;
    let mut s = ControllerSample::default();
    let t0 = Instant::now();
    for _ in 0..a.samples {
        c.recv_data(Instant::now() + Duration::from_millis(500), &mut v)?;
        let now = now_ns();
        s = ControllerSample::from_values(&v);
        clock.observe(s.timestamp_s, now);
        if let Some(prev) = last.replace(now) {
            gaps_us.push((now - prev) as f64 / 1e3);
        }
    }
    let span = t0.elapsed().as_secs_f64();
    let [p50, p99, max] =
        dynamo_launcher::report::p50_p99_max(&mut gaps_us).unwrap_or([f64::NAN; 3]);
    let rate = a.samples as f64 / span;
    let offset_ms = clock.offset_ns(s.timestamp_s).unwrap_or(f64::NAN) / 1e6;
    let drift = clock.drift_ppm();
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "controller": c.version.to_string(), "rate_hz": rate,
                "inter_arrival_us": {"p50": p50, "p99": p99, "max": max},
                "clock_offset_ms": offset_ms, "clock_drift_ppm": drift,
                "robot_mode": robot_mode::name(s.robot_mode), "safety_status": safety_status::name(s.safety_status),
                "actual_q": s.actual_q,
            }))?
        );
    } else {
        println!(
            "controller {} at {addr}: {} packages at {rate:.1} Hz",
            c.version, a.samples
        );
        println!("inter-arrival p50 {p50:.0} us, p99 {p99:.0} us, max {max:.0} us");
        println!(
            "clock: host - controller {offset_ms:.3} ms, drift {}",
            drift.map_or("n/a".into(), |d| format!("{d:+.1} ppm"))
        );
        println!(
            "robot_mode {}, safety_status {}, actual_q {:?}",
            robot_mode::name(s.robot_mode),
            safety_status::name(s.safety_status),
            s.actual_q
        );
    }
    Ok(ExitCode::SUCCESS)
}
