//! `dynamo run`, `dynamo stage NAME` and `dynamo graph`: the pipeline of the stage graph in
//! one process, one of its stages as a process, and the graph itself.

use crate::cli::{bad_input, load_config, ConfigArgs};
use anyhow::Result;
use clap::Args;
use dynamo_launcher::decision_log::DecisionLog;
use dynamo_launcher::graph::{markdown_table, pipeline_graph};
use dynamo_launcher::launch;
use dynamo_launcher::report::{DecisionTally, RunReport};
use std::path::PathBuf;
use std::process::ExitCode;

/// `dynamo run`
#[derive(Args)]
pub struct RunArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Stop after this many camera frames (0 = until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    /// Print the report as one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Write HdrHistogram interval logs (one interval per second) into this directory.
    #[arg(long)]
    hlog: Option<PathBuf>,
    /// Write every decision, one JSON object per line, into this file.
    #[arg(long)]
    decisions: Option<PathBuf>,
    /// Record every edge into this MCAP file (Foxglove opens it; `dynamo replay FILE.mcap`
    /// plays its camera frames back bit for bit; docs/cameras.md).
    #[arg(long, value_name = "FILE.mcap")]
    record: Option<PathBuf>,
    /// Take the joint state from a UR controller over RTDE, `rtde://HOST[:PORT]` (the robot
    /// bridge; sets robot.state_from_service). Default: the configuration's robot state.
    #[arg(long)]
    robot: Option<String>,
    /// Execute grasp decisions on the arm: needs --robot and robot.execute = true
    /// (docs/robot.md). Off by default.
    #[arg(long)]
    execute: bool,
    /// With --execute: the suction gripper, `epick://HOST[:PORT]` (sets robot.gripper; the
    /// DYNAMO-GRASP push then follows the approach).
    #[arg(long)]
    gripper: Option<String>,
    /// With --execute: append each pick's outcome to this file, one JSON line per pick.
    #[arg(long, value_name = "FILE.jsonl")]
    picks: Option<PathBuf>,
}

/// `dynamo run`: exit 1 when a stage failed or a frame is unaccounted for.
pub fn run(a: RunArgs) -> Result<ExitCode> {
    let mut cfg = load_config(&a.config)?;
    if let Some(g) = &a.gripper {
        cfg.robot.gripper = g.clone();
        anyhow::Context::context(cfg.validate(), "--gripper")?;
    }
    let addr = a
        .robot
        .as_deref()
        .map(crate::commands::robot::rtde_address)
        .transpose()?;
    let execute =
        crate::commands::robot::execution_opt_in(a.execute, cfg.robot.execute, addr.is_some())?;
    if a.picks.is_some() && !execute {
        return bad_input("--picks: records executed picks; it needs --execute");
    }
    if addr.is_some() {
        cfg.robot.state_from_service = true;
    }
    let log = a
        .decisions
        .as_deref()
        .map(DecisionLog::create)
        .transpose()?;
    let stop = launch::install_signal_flag()?;
    let bridge = match &addr {
        Some(addr) => {
            let transport = dynamo_pipeline::transport::Transport::from_config(&cfg)?;
            Some(dynamo_launcher::robot_bridge::RobotBridge::start(
                &transport,
                addr,
                execute.then_some(&cfg),
                a.picks.as_deref(),
            )?)
        }
        None => None,
    };
    if let Some(b) = &bridge {
        if !b.wait_first_state(std::time::Duration::from_secs(2)) {
            eprintln!(
                "warning: no robot state from {} within 2 s; decisions stay robot_state_stale until it comes",
                b.stats().controller
            );
        }
    }
    let recorder = a
        .record
        .map(|p| dynamo_launcher::mcap_recorder::McapRecorder::start(&cfg, p))
        .transpose()?;
    let report = launch::run_pipeline(
        &pipeline_graph(),
        &cfg,
        a.frames,
        stop,
        a.hlog,
        log,
        recorder.as_ref(),
    );
    let bridge = bridge.map(|b| b.stop());
    if let Some(r) = recorder {
        eprintln!("{}", r.finish()?.summary());
    }
    let report = report?;
    if let Some(b) = &bridge {
        eprintln!("robot bridge: {}", serde_json::to_string(b)?);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.table());
    }
    // A frame that is neither decided nor counted as dropped is a failure of the run.
    let lost = report.frames.unaccounted.is_some_and(|u| u != 0);
    if lost {
        eprintln!(
            "error: {} frame(s) unaccounted for (produced - decided - dropped)",
            report.frames.unaccounted.unwrap_or(0)
        );
    }
    Ok(if report.errors.is_empty() && !lost {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// `dynamo stage NAME`
#[derive(Args)]
pub struct StageArgs {
    /// Stage name (`dynamo graph` lists them).
    name: String,
    #[command(flatten)]
    config: ConfigArgs,
    /// For the source: stop after this many frames (0 = until a signal).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    /// Print the stage's report as JSON on stdout at exit.
    #[arg(long)]
    json: bool,
    /// Write this stage's HdrHistogram interval logs into this directory.
    #[arg(long)]
    hlog: Option<PathBuf>,
}

/// `dynamo stage NAME`: one stage as this process, publishing its live stats.
pub fn stage(a: StageArgs) -> Result<ExitCode> {
    let graph = pipeline_graph();
    let Some(slot) = graph.slot(&a.name) else {
        return bad_input(format!(
            "unknown stage {:?} (the stages are {})",
            a.name,
            graph.names()
        ));
    };
    let cfg = load_config(&a.config)?;
    let stop = launch::install_signal_flag()?;
    let outcome = launch::run_stage_process(&graph, &cfg, slot, a.frames, &stop, a.hlog)?;
    let report = RunReport::new(
        &cfg,
        &graph,
        vec![outcome],
        DecisionTally::default(),
        vec![],
        0.0,
    );
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report.stages)?);
    } else {
        eprint!("{}", report.table());
    }
    Ok(ExitCode::SUCCESS)
}

/// `dynamo graph`
#[derive(Args)]
pub struct GraphArgs {}

/// `dynamo graph`: the stage graph as the contract table (docs/architecture.md).
pub fn graph(_: GraphArgs) -> Result<ExitCode> {
    print!("{}", markdown_table(&pipeline_graph()));
    Ok(ExitCode::SUCCESS)
}
