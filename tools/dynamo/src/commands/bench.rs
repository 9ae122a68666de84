//! `dynamo bench`: benchmarks that print ratios measured in one run.

use crate::cli::{load_config, ConfigArgs};
use anyhow::{anyhow, Result};
use clap::Subcommand;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// What `dynamo bench` measures.
#[derive(Subcommand)]
pub enum BenchWhat {
    /// One hop through iceoryx2 (WaitSet and busy-poll) vs a copying crossbeam channel.
    Transport {
        /// Messages per configuration.
        #[arg(long, default_value_t = 2000)]
        iterations: usize,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// The crop stage against the memory-bandwidth floor.
    Crop {
        #[command(flatten)]
        config: ConfigArgs,
        /// Frames timed.
        #[arg(long, default_value_t = 300)]
        iterations: usize,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// The built-in depth segmentation (`segment.mode = "depth"`) on synthetic scenes:
    /// instance IoU against the renderer's masks, target purity, time per frame.
    Segment {
        #[command(flatten)]
        config: ConfigArgs,
        /// Scenes segmented (seeds camera.seed ..).
        #[arg(long, default_value_t = 100)]
        scenes: usize,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// The cluster stage, the seal map, and grid vs brute-force DBSCAN.
    Cluster {
        #[command(flatten)]
        config: ConfigArgs,
        /// Maps timed.
        #[arg(long, default_value_t = 200)]
        iterations: usize,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// ONNX inference under tract (1 and N threads) and, if installed, onnxruntime.
    Infer {
        #[command(flatten)]
        config: ConfigArgs,
        /// Models to time (default: models/dynamo_grasp_fast.onnx and
        /// models/reference/dynamo_grasp_linformer.onnx).
        #[arg(long = "model")]
        models: Vec<PathBuf>,
        /// Runs timed per model and setting.
        #[arg(long, default_value_t = 50)]
        iterations: usize,
        /// Threads for the multithreaded rows.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Python with onnxruntime for the comparison rows (default: $DYNAMO_PYTHON or python3).
        #[arg(long)]
        python: Option<String>,
        /// Skip onnxruntime.
        #[arg(long)]
        no_onnxruntime: bool,
        /// Also time every node of each model's plan (1 thread): per operator and the
        /// slowest nodes.
        #[arg(long)]
        profile: bool,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// The whole pipeline on one recorded frame replayed at the camera rate, per stage and end
    /// to end; with --vs-python, the Python stack (numpy crop, onnxruntime, sklearn DBSCAN,
    /// ur-analytic-ik: tools/reference/python_stack.py) on the same frame, and the ratios.
    Pipeline {
        #[command(flatten)]
        config: ConfigArgs,
        /// Frames on each side.
        #[arg(long, default_value_t = 300)]
        frames: u64,
        /// A DYNAMO-GRASP frame directory (default: the shared sample `single/`).
        #[arg(long)]
        sample: Option<PathBuf>,
        /// Target object id in the sample's segmentation mask.
        #[arg(long, default_value_t = 49)]
        target: u8,
        /// Also run the Python stack.
        #[arg(long)]
        vs_python: bool,
        /// Python with tools/reference/requirements.txt installed (default: $DYNAMO_PYTHON or
        /// python3).
        #[arg(long)]
        python: Option<String>,
        /// onnxruntime intra-op threads on the Python side (the pipeline's inference runs
        /// `infer.threads`, default 1).
        #[arg(long, default_value_t = 1)]
        python_threads: usize,
        /// Run the Python stack's frames back to back (default: paced at the pipeline's
        /// camera rate, `pipeline.camera_rate_hz`, as the pipeline's replay is).
        #[arg(long)]
        python_back_to_back: bool,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// IK per call and the reach stage per frame.
    Reach {
        #[command(flatten)]
        config: ConfigArgs,
        /// Frames timed.
        #[arg(long, default_value_t = 300)]
        iterations: usize,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
}

/// Default models of `dynamo bench infer`: the shipped model and the reference architecture.
fn default_bench_models() -> Vec<PathBuf> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    vec![
        root.join("dynamo_grasp_fast.onnx"),
        root.join("reference/dynamo_grasp_linformer.onnx"),
    ]
}

/// `dynamo bench ...`
pub fn bench(what: BenchWhat) -> Result<ExitCode> {
    let (text, json_text) = match what {
        BenchWhat::Transport { iterations, json } => {
            let b = dynamo_bench::transport::run(iterations);
            (
                b.table(),
                json.then(|| serde_json::to_string_pretty(&b)).transpose()?,
            )
        }
        BenchWhat::Crop {
            config,
            iterations,
            json,
        } => {
            let b = dynamo_bench::stages::crop_bench(&load_config(&config)?, iterations);
            (
                b.table(),
                json.then(|| serde_json::to_string_pretty(&b)).transpose()?,
            )
        }
        BenchWhat::Segment {
            config,
            scenes,
            json,
        } => {
            let b = dynamo_bench::segment::run(&load_config(&config)?, scenes);
            (
                b.table(),
                json.then(|| serde_json::to_string_pretty(&b)).transpose()?,
            )
        }
        BenchWhat::Cluster {
            config,
            iterations,
            json,
        } => {
            let b = dynamo_bench::stages::cluster_bench(&load_config(&config)?, iterations);
            (
                b.table(),
                json.then(|| serde_json::to_string_pretty(&b)).transpose()?,
            )
        }
        BenchWhat::Infer {
            config,
            models,
            iterations,
            threads,
            python,
            no_onnxruntime,
            profile,
            json,
        } => {
            let cfg = load_config(&config)?;
            let paths = if models.is_empty() {
                default_bench_models()
            } else {
                models
            };
            let mut list = Vec::new();
            for p in paths {
                let bytes =
                    std::fs::read(&p).map_err(|e| anyhow!("--model {}: {e}", p.display()))?;
                let name = p
                    .file_stem()
                    .map(|s| s.to_string_lossy().to_string())
                    .unwrap_or_default();
                list.push(dynamo_bench::infer::BenchModel {
                    name,
                    path: p,
                    bytes,
                });
            }
            let py = python
                .or_else(|| std::env::var("DYNAMO_PYTHON").ok())
                .unwrap_or_else(|| "python3".into());
            let b = dynamo_bench::infer::infer_bench(
                &cfg,
                &list,
                iterations,
                threads,
                (!no_onnxruntime).then_some(py.as_str()),
            )
            .map_err(|e| anyhow!(e))?;
            let mut text = b.table();
            if profile {
                for m in &list {
                    let (ops, slow) = dynamo_bench::infer::infer_profile(&cfg, m, iterations, 12)
                        .map_err(|e| anyhow!(e))?;
                    text.push_str(&dynamo_bench::infer::profile_table(&m.name, &ops, &slow));
                }
            }
            (
                text,
                json.then(|| serde_json::to_string_pretty(&b)).transpose()?,
            )
        }
        BenchWhat::Pipeline {
            config,
            frames,
            sample,
            target,
            vs_python,
            python,
            python_threads,
            python_back_to_back,
            json,
        } => {
            if frames == 0 {
                return crate::cli::bad_input("--frames 0: the bench needs at least one frame");
            }
            // The shared data folder: DYNAMO_SHARED_DIR, else shared/ beside the checkout.
            let sample = sample.unwrap_or_else(|| {
                std::env::var_os("DYNAMO_SHARED_DIR")
                    .map(PathBuf::from)
                    .unwrap_or_else(|| {
                        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared")
                    })
                    .join("data/dynamo-grasp-samples/single")
            });
            let python = vs_python.then(|| {
                python
                    .or_else(|| std::env::var("DYNAMO_PYTHON").ok())
                    .unwrap_or_else(|| "python3".into())
            });
            let b = crate::commands::bench_pipeline::run(
                &crate::commands::bench_pipeline::PipelineBenchArgs {
                    config,
                    frames,
                    sample,
                    target,
                    python,
                    python_threads,
                    python_back_to_back,
                },
            )?;
            (
                b.table(),
                json.then(|| serde_json::to_string_pretty(&b)).transpose()?,
            )
        }
        BenchWhat::Reach {
            config,
            iterations,
            json,
        } => {
            let b = dynamo_bench::stages::reach_bench(&load_config(&config)?, iterations);
            (
                b.table(),
                json.then(|| serde_json::to_string_pretty(&b)).transpose()?,
            )
        }
    };
    match json_text {
        Some(j) => println!("{j}"),
        None => print!("{text}"),
    }
    Ok(ExitCode::SUCCESS)
}
