//! `dynamo`: run the grasp-decision pipeline, one of its stages, its benchmarks and tools.
//!
//! The commands live in [`commands`], one module per group; [`cli`] holds what they share
//! (the configuration loader, the exit status of an error). The pipeline itself is the
//! `dynamo-launcher` crate.

mod cli;
mod commands;
mod svg;

use clap::{Parser, Subcommand};
use commands::*;
use std::process::ExitCode;

/// The system allocator with each stage thread's hot-path pool in front, counting per thread
/// what each serves (`allocs/f`, `pool/f` in the run table).
#[global_allocator]
static ALLOCATOR: dynamo_pipeline::pool_alloc::PoolAllocator =
    dynamo_pipeline::pool_alloc::PoolAllocator;

#[derive(Parser)]
#[command(
    name = "dynamo",
    version,
    about = "DYNAMO-GRASP real-time grasp-decision pipeline"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run every stage of the graph as pinned threads in this process and print the latency
    /// table.
    Run(run::RunArgs),
    /// Run one stage as its own process (`dynamo graph` lists them).
    Stage(run::StageArgs),
    /// The stage graph: slots, edges, payloads, default budgets.
    Graph(run::GraphArgs),
    /// Configuration: print the effective one, or check a file.
    Config {
        #[command(subcommand)]
        action: config::ConfigCommand,
    },
    /// Benchmarks (ratios measured in one run).
    Bench {
        #[command(subcommand)]
        what: bench::BenchWhat,
    },
    /// All IK solutions for a flange pose in the base frame (rotation vector, radians).
    Ik(kinematics::IkArgs),
    /// Flange pose for a joint vector (radians).
    Fk(kinematics::FkArgs),
    /// Write the 4x256x256 tensor (float32 .npy) of one recorded frame.
    Crop(frames::CropArgs),
    /// Write a synthetic frame in the replay format plus a PNG preview.
    Scene(frames::SceneArgs),
    /// Grasp candidates for a 256x256 affordance map and mask.
    Cluster(frames::ClusterArgs),
    /// The chosen grasp of an analytic scorer on a recorded frame.
    Score(frames::ScoreArgs),
    /// Play a recording into the camera service (recorded rate, a fixed rate, or max).
    Replay(camera::ReplayArgs),
    /// Write the frames of the live camera service into a recording directory.
    Record(camera::RecordArgs),
    /// Percentile tables and plots from `dynamo run --hlog` interval logs (A/B with --vs).
    Report(report::ReportArgs),
    /// Hardware-in-the-loop run: camera and UR emulators (or external), deadline checks.
    Hil(hil::HilArgs),
    /// What this machine grants the configured pipeline (RT, memlock, CPUs, /dev/shm).
    Doctor(doctor::DoctorArgs),
    /// Live per-stage statistics of a running pipeline (refreshes in place).
    Top(top::TopArgs),
    /// The suction-picking simulator: labelled datasets, one grasp as a picture, parameters.
    Sim {
        #[command(subcommand)]
        cmd: sim::SimCommand,
    },
    /// ONNX model tools: run a model under tract on saved crop tensors.
    Model {
        #[command(subcommand)]
        cmd: model::ModelCommand,
    },
    /// Success rates of grasp methods on held-out simulated scenes (thesis Table 3.4).
    Eval(sim::EvalArgs),
    /// The VLM zero-shot method (thesis ch. 4) on one frame: three prompted rounds to an
    /// OpenAI-compatible endpoint, answers cached.
    Vlm(vlm::VlmArgs),
    /// The UR controller over RTDE: serve an emulated one, or read a controller's stream.
    Robot {
        #[command(subcommand)]
        cmd: robot::RobotCommand,
    },
}

fn main() -> ExitCode {
    use dynamo_pipeline::pool_alloc;
    pool_alloc::mark_installed();
    dynamo_pipeline::rt::set_allocation_counters(dynamo_pipeline::rt::AllocationCounters {
        system: pool_alloc::thread_system_allocations,
        pooled: pool_alloc::thread_pooled_allocations,
    });
    let cli = Cli::parse();
    match dispatch(cli.command) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(cli::exit_status(&e))
        }
    }
}

fn dispatch(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::Run(a) => run::run(a),
        Command::Stage(a) => run::stage(a),
        Command::Graph(a) => run::graph(a),
        Command::Config { action } => config::config(action),
        Command::Bench { what } => bench::bench(what),
        Command::Ik(a) => kinematics::ik(a),
        Command::Fk(a) => kinematics::fk(a),
        Command::Crop(a) => frames::crop(a),
        Command::Scene(a) => frames::scene(a),
        Command::Cluster(a) => frames::cluster(a),
        Command::Score(a) => frames::score(a),
        Command::Replay(a) => camera::replay(a),
        Command::Record(a) => camera::record(a),
        Command::Report(a) => report::report(a),
        Command::Hil(a) => hil::hil(a),
        Command::Doctor(a) => doctor::doctor(a),
        Command::Top(a) => top::top(a),
        Command::Sim { cmd } => sim::sim(cmd),
        Command::Eval(a) => sim::eval(a),
        Command::Model { cmd } => model::model(cmd),
        Command::Vlm(a) => vlm::vlm(a),
        Command::Robot { cmd } => robot::robot(cmd),
    }
}
