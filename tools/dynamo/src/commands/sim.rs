//! `dynamo sim ...` (dataset generation, merge, one grasp as a picture, the simulator's
//! parameters) and `dynamo eval` (the thesis' Table 3.4 protocol).

use crate::cli::{bad_input, load_config, BadInput, ConfigArgs};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use dynamo_sim::config::SimConfig;
use dynamo_sim::dataset::{self, GenPlan, Shard};
use dynamo_sim::eval::{self, EvalPlan, Method};
use dynamo_sim::grasp::Outcome;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

/// Default first seed of generated training datasets.
pub const DEFAULT_TRAIN_SEED: u64 = 1_000_000;
/// Default first seed of held-out evaluation scenes (far from any training range).
pub const DEFAULT_EVAL_SEED: u64 = 9_000_000;

/// Simulator parameters: a TOML file with a `[sim]` table.
#[derive(Args, Clone, Default)]
pub struct SimFileArgs {
    /// Simulator parameters (TOML with a [sim] table; default: built-in, see `dynamo sim config`).
    #[arg(long = "sim")]
    pub(crate) sim: Option<PathBuf>,
}

impl SimFileArgs {
    pub(crate) fn load(&self) -> Result<SimConfig> {
        match &self.sim {
            None => Ok(SimConfig::default()),
            Some(p) => {
                let text = dynamo_rt_config::files::read_text_bounded(p, 1 << 20)?;
                SimConfig::from_toml_str(&text)
                    .map_err(|e| BadInput(format!("{}: {e}", p.display())).into())
            }
        }
    }
}

/// Most worker threads `--jobs` takes.
pub const MAX_JOBS: usize = 256;

fn parse_jobs(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if (1..=MAX_JOBS).contains(&n) => Ok(n),
        _ => Err(format!("{s:?}: expected a thread count in 1..={MAX_JOBS}")),
    }
}

/// `dynamo sim` subcommands.
#[derive(Subcommand)]
pub enum SimCommand {
    /// Generate (a shard of) a labelled dataset: settled scenes, crop tensors, label maps.
    Gen(GenArgs),
    /// Merge the shard manifests of a dataset directory into manifest.json.
    Merge {
        /// Dataset directory.
        dir: PathBuf,
    },
    /// Simulate one grasp and draw it (object motion, force over time) into a PNG.
    Show(ShowArgs),
    /// Print the effective simulator parameters as TOML.
    Config {
        #[command(flatten)]
        sim: SimFileArgs,
    },
}

/// What every batch command (gen, eval) takes: threads, progress, configurations.
#[derive(Args)]
pub struct BatchArgs {
    /// Worker threads, 1..=256 (default: the CPUs this process may use).
    #[arg(long, value_parser = parse_jobs)]
    jobs: Option<usize>,
    /// No progress output.
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    config: ConfigArgs,
    #[command(flatten)]
    sim: SimFileArgs,
}

/// `dynamo sim gen`.
#[derive(Args)]
pub struct GenArgs {
    /// Scenes in the whole dataset (all shards together).
    #[arg(long, default_value_t = 100)]
    scenes: usize,
    /// Dataset seed: scene i is drawn from seed + i.
    #[arg(long, default_value_t = DEFAULT_TRAIN_SEED)]
    seed: u64,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// This process's shard, I/K (scenes with index % K == I).
    #[arg(long, default_value = "0/1")]
    shard: String,
    #[command(flatten)]
    run: BatchArgs,
}

/// `dynamo sim show`.
#[derive(Args)]
pub struct ShowArgs {
    /// Scene seed.
    #[arg(long)]
    seed: u64,
    /// Camera pixel of the grasp point: u v.
    #[arg(long, num_args = 2, value_names = ["U", "V"], required = true)]
    point: Vec<f32>,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    /// Print the attempt as JSON.
    #[arg(long)]
    json: bool,
    /// The approach executed and drawn: `normal` (minus the surface normal, as the labels) or
    /// `predicted` (the configured GRASP-OPT model's roll and pitch at the point, as the
    /// cluster stage applies them; e.g. with `--set infer.builtin_model="grasp-opt"`).
    #[arg(long, default_value = "normal", value_parser = ["normal", "predicted"])]
    approach: String,
    #[command(flatten)]
    config: ConfigArgs,
    #[command(flatten)]
    sim: SimFileArgs,
}

/// `dynamo eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// Held-out scenes.
    #[arg(long, default_value_t = 260)]
    scenes: usize,
    /// Grasps per scene and method.
    #[arg(long, default_value_t = 5)]
    grasps: usize,
    /// Methods, comma-separated: model (DYNAMO-GRASP), model-msr, model-no-penalty (the
    /// thesis' ablations, built in), model-rgb (DYNAMO-GRASP RGB, built in; turns
    /// camera.colour on, which leaves the other methods' scenes and results as they are),
    /// grasp-opt (GRASP-OPT, built in: approach from its roll and pitch maps),
    /// grasp-opt-normal (its affordance with the normal approach), seal (the DexNet 3.0
    /// stand-in), centroid, vlm.
    #[arg(long, default_value = "model,model-msr,model-no-penalty,seal,centroid")]
    methods: String,
    /// First held-out seed (scene i: seed + i).
    #[arg(long, default_value_t = DEFAULT_EVAL_SEED)]
    seed: u64,
    /// Which candidates the attempts execute: `decision` (each attempt executes the method's
    /// best reachable candidate, as the pipeline would) or `ranked` (attempt k executes the
    /// k-th reachable candidate).
    #[arg(long, default_value = "decision")]
    protocol: String,
    /// ONNX model for the `model` method (default: infer.model_path); the same as
    /// `--model-file model=PATH`.
    #[arg(long)]
    model: Option<PathBuf>,
    /// METHOD=PATH: a learned method (model, model-msr, model-no-penalty, model-rgb,
    /// grasp-opt, which grasp-opt-normal shares) runs this ONNX file instead of its model,
    /// e.g. retrained ablations on the same scenes and noise; repeatable.
    #[arg(long = "model-file", value_name = "METHOD=PATH")]
    model_files: Vec<String>,
    /// Training datasets whose seed ranges must not overlap the evaluation's.
    #[arg(long = "train-dataset")]
    train_datasets: Vec<PathBuf>,
    /// Directory for eval.md, eval.csv, eval-scenes.csv, eval-attempts.jsonl, eval.png.
    #[arg(long, default_value = "eval-out")]
    out: PathBuf,
    /// The `vlm` method's endpoint and cache.
    #[command(flatten)]
    vlm: crate::commands::vlm::VlmFlags,
    #[command(flatten)]
    run: BatchArgs,
}

fn default_jobs() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// Progress on stderr: a bar with rate and ETA on a terminal, a line every 5 % otherwise.
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    total: usize,
    start: Instant,
    last_pct: std::sync::atomic::AtomicUsize,
    quiet: bool,
    what: &'static str,
}

impl Progress {
    fn new(total: usize, what: &'static str, quiet: bool) -> Self {
        let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let b = indicatif::ProgressBar::new(total as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} {msg} [{elapsed_precise} < {eta_precise}] {per_sec}",
                )
                .expect("valid template"),
            );
            b.set_message(what);
            b
        });
        Self {
            bar,
            total,
            start: Instant::now(),
            last_pct: std::sync::atomic::AtomicUsize::new(0),
            quiet,
            what,
        }
    }

    fn update(&self, done: usize, extra: &str) {
        if self.quiet {
            return;
        }
        if let Some(b) = &self.bar {
            b.set_position(done as u64);
            if !extra.is_empty() {
                b.set_message(format!("{} ({extra})", self.what));
            }
            return;
        }
        let pct = done * 100 / self.total.max(1);
        let prev = self.last_pct.load(std::sync::atomic::Ordering::Relaxed);
        if (pct / 5 > prev / 5 || done == self.total)
            && self
                .last_pct
                .compare_exchange(
                    prev,
                    pct,
                    std::sync::atomic::Ordering::Relaxed,
                    std::sync::atomic::Ordering::Relaxed,
                )
                .is_ok()
        {
            let el = self.start.elapsed().as_secs_f64();
            let rate = done as f64 / el.max(1e-9);
            let eta = (self.total - done) as f64 / rate.max(1e-9);
            eprintln!(
                "{done}/{} {} ({pct} %) {rate:.2}/s elapsed {el:.0} s eta {eta:.0} s {extra}",
                self.total, self.what
            );
        }
    }

    fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}

/// `dynamo sim ...`.
pub fn sim(cmd: SimCommand) -> Result<ExitCode> {
    match cmd {
        SimCommand::Gen(a) => gen(a),
        SimCommand::Merge { dir } => {
            let (scenes, grasps) = dataset::merge(&dir).map_err(anyhow::Error::msg)?;
            println!(
                "{}: {scenes} scenes, {grasps} labelled grasps",
                dir.join("manifest.json").display()
            );
            Ok(ExitCode::SUCCESS)
        }
        SimCommand::Show(a) => show(a),
        SimCommand::Config { sim } => {
            let c = sim.load()?;
            let mut t = toml::Table::new();
            let mut v = toml::Value::try_from(&c)?;
            shortest_f32(&mut v);
            t.insert("sim".into(), v);
            print!("{}", toml::to_string_pretty(&t)?);
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// The simulator's parameters are f32; TOML widens them to f64 (0.1 -> 0.10000000149011612).
/// Print each as the shortest decimal that reads back as the same f32.
fn shortest_f32(v: &mut toml::Value) {
    match v {
        toml::Value::Float(f) => {
            *f = format!("{}", *f as f32).parse().unwrap_or(*f);
        }
        toml::Value::Array(a) => a.iter_mut().for_each(shortest_f32),
        toml::Value::Table(t) => t.iter_mut().for_each(|(_, x)| shortest_f32(x)),
        _ => {}
    }
}

fn outcome_line(counts: &[u64; 8]) -> String {
    Outcome::ALL
        .iter()
        .zip(counts)
        .map(|(o, n)| format!("{} {n}", o.name()))
        .collect::<Vec<_>>()
        .join(", ")
}

fn gen(a: GenArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.run.config)?;
    let sim = a.run.sim.load()?;
    let shard = match Shard::parse(&a.shard) {
        Ok(s) => s,
        Err(e) => return bad_input(e),
    };
    let jobs = a.run.jobs.unwrap_or_else(default_jobs).max(1);
    let plan = GenPlan {
        scenes: a.scenes,
        seed: a.seed,
        shard,
        out: a.out.clone(),
        jobs,
    };
    let mine = shard.scenes(a.scenes).len();
    let progress = Progress::new(mine, "scenes", a.run.quiet);
    let t0 = Instant::now();
    let summary = dataset::generate(&cfg, &sim, &plan, &|done, grasps| {
        progress.update(done, &format!("{grasps} grasps"));
    })
    .map_err(anyhow::Error::msg)?;
    progress.finish();
    let secs = t0.elapsed().as_secs_f64();
    let rate = summary.grasps as f64 / secs;
    println!(
        "shard {}/{}: {} scenes, {} grasps in {secs:.1} s with {jobs} threads: {:.2} scenes/s, {rate:.0} grasps/s, {:.0} grasps/s per core",
        shard.index,
        shard.count,
        summary.scenes,
        summary.grasps,
        summary.scenes as f64 / secs,
        rate / jobs as f64
    );
    // Grasps that reached physics (not refused by the reach stage beforehand).
    let refused: u64 = Outcome::ALL
        .iter()
        .zip(summary.outcomes)
        .filter(|(o, _)| matches!(o, Outcome::Unreachable | Outcome::ArmCollision))
        .map(|(_, n)| n)
        .sum();
    let physics = summary.grasps as u64 - refused;
    println!(
        "physics: {physics} grasps simulated after the reach check ({:.0} per second per core); {refused} refused by the reach stage",
        physics as f64 / secs / jobs as f64
    );
    println!("outcomes: {}", outcome_line(&summary.outcomes));
    if !summary.refusals.is_empty() {
        println!(
            "reach refusals (status, link/wall): {}",
            dynamo_sim::label::counts_line(&summary.refusals)
        );
    }
    if !summary.touches.is_empty() {
        println!(
            "approach sweeps (outcome, tool part/what it touched first): {}",
            dynamo_sim::label::counts_line(&summary.touches)
        );
    }
    let t = &summary.angles;
    if t.points > 0 {
        println!(
            "angle trials: {} points x 4 tilts; the normal succeeded at {}, some trial at {}, a tilt did strictly better at {}; tilted trials: {}",
            t.points,
            t.normal_successes,
            t.any_successes,
            t.tilted_best,
            outcome_line(&t.tilted_outcomes)
        );
    }
    println!("wrote {}", a.out.join(shard.manifest_name()).display());
    if shard.count == 1 {
        let (n, g) = dataset::merge(&a.out).map_err(anyhow::Error::msg)?;
        println!(
            "merged: {} ({n} scenes, {g} grasps)",
            a.out.join("manifest.json").display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// The push from first contact at the original's 60 Hz force-sample rate, for plotting
/// outside: time, commanded and required force, S_deform, whether the force ramps, and the
/// target's position (bin frame, metres).
fn trace_60hz(
    trace: &[dynamo_sim::grasp::TraceSample],
    step_s: f32,
    target_id: u8,
) -> Vec<serde_json::Value> {
    use dynamo_sim::grasp::{steps_per_sample, FORCE_SAMPLE_HZ};
    trace
        .iter()
        .step_by(steps_per_sample(step_s, FORCE_SAMPLE_HZ))
        .map(|s| {
            let target = s.poses.iter().find(|p| p.0 == target_id).map(|p| p.1);
            serde_json::json!({
                "t_s": s.t_s,
                "force_n": s.force_n,
                "required_n": s.required_n,
                "s_deform": s.s_deform,
                "ramping": s.ramping,
                "target_position_m": target,
            })
        })
        .collect()
}

fn show(a: ShowArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let sim = a.sim.load()?;
    let approach = if a.approach == "predicted" {
        dynamo_sim::show::ShowApproach::Predicted
    } else {
        dynamo_sim::show::ShowApproach::Normal
    };
    let r = dynamo_sim::show::show(
        &cfg,
        &sim,
        a.seed,
        (a.point[0], a.point[1]),
        approach,
        &a.out,
    )
    // The simulator names the argument it refuses first (`--point ...`, `--approach ...`).
    .map_err(|e| -> anyhow::Error {
        if e.starts_with("--") {
            BadInput(e).into()
        } else {
            anyhow::Error::msg(e)
        }
    })?;
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "seed": a.seed,
                "scene_seed": r.scene_seed,
                "cell": [r.cell.0, r.cell.1],
                "result": r.result,
                "steps_traced": r.result.trace.len(),
                "trace_60hz": trace_60hz(&r.result.trace, sim.step_s, r.target_id),
                "approach_tilt_deg": r.approach_tilt_deg,
                "approach_fallback": r.approach_fallback,
                "out": a.out,
            }))?
        );
    } else {
        println!(
            "seed {} cell ({}, {}): {} score {:.3} p_move {:.3} S {:.2} force {:.1} N after {} steps -> {}",
            a.seed,
            r.cell.0,
            r.cell.1,
            r.result.outcome.name(),
            r.result.score,
            r.result.p_move,
            r.result.s_deform,
            r.result.force_n,
            r.result.steps,
            a.out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// The seed ranges of the datasets in `dirs` (their merged or shard manifests).
fn dataset_seed_ranges(dirs: &[PathBuf]) -> Result<Vec<(PathBuf, u64, u64)>> {
    let mut out = Vec::new();
    for d in dirs {
        let mut found = false;
        for entry in std::fs::read_dir(d).with_context(|| format!("reading {}", d.display()))? {
            let p = entry?.path();
            let name = p
                .file_name()
                .unwrap_or_default()
                .to_string_lossy()
                .to_string();
            if !(name.starts_with("manifest") && name.ends_with(".json")) {
                continue;
            }
            let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p)?)
                .with_context(|| format!("{}: not JSON", p.display()))?;
            let (Some(a), Some(b)) = (v["seed_range"][0].as_u64(), v["seed_range"][1].as_u64())
            else {
                return bad_input(format!("{}: no seed_range", p.display()));
            };
            out.push((p, a, b));
            found = true;
        }
        if !found {
            return bad_input(format!(
                "{}: no dataset manifest (manifest*.json)",
                d.display()
            ));
        }
    }
    Ok(out)
}

fn write(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// `dynamo eval`.
pub fn eval(a: EvalArgs) -> Result<ExitCode> {
    let mut cfg = load_config(&a.run.config)?;
    let sim = a.run.sim.load()?;
    let methods: Vec<Method> = match a.methods.split(',').map(Method::parse).collect() {
        Ok(m) => m,
        Err(e) => return bad_input(e),
    };
    if let Some(m) = &a.model {
        cfg.infer.model_path = m.display().to_string();
    }
    let mut model_files: Vec<(&'static str, String)> = Vec::new();
    for f in &a.model_files {
        let (key, path) = Method::parse_model_file(f).or_else(bad_input)?;
        if model_files.iter().any(|(k, _)| *k == key) {
            return bad_input(format!("--model-file {f:?}: {key} is given twice"));
        }
        if key == "model" && a.model.is_some() {
            return bad_input(format!(
                "--model-file {f:?}: --model already names model's file"
            ));
        }
        model_files.push((key, path));
    }
    // The RGB model needs the scenes' colour; the other methods read only the first four
    // channels, and colour draws from its own seed: their scenes and results do not change.
    if methods.iter().any(|m| m.name() == "model-rgb") {
        cfg.camera.colour = true;
    }
    let methods_have_vlm = methods.contains(&Method::Vlm);
    let (lo, hi) = (a.seed, a.seed + a.scenes as u64);
    for (manifest, s0, s1) in dataset_seed_ranges(&a.train_datasets)? {
        if s0 < hi && lo < s1 {
            return bad_input(format!(
                "--seed {} --scenes {}: evaluation seeds {lo}..{hi} overlap the training seeds {s0}..{s1} of {}",
                a.seed,
                a.scenes,
                manifest.display()
            ));
        }
    }
    let plan = EvalPlan {
        scenes: a.scenes,
        grasps: a.grasps,
        seed: a.seed,
        methods,
        jobs: a.run.jobs.unwrap_or_else(default_jobs).max(1),
        protocol: eval::Protocol::parse(&a.protocol).or_else(bad_input)?,
        vlm: match methods_have_vlm {
            true => Some(a.vlm.load()?),
            false => None,
        },
        model_files,
        settings: cfg
            .changed_from(&dynamo_rt_config::Config::default())
            .into_iter()
            .chain(
                dynamo_rt_config::changed_settings(&sim, &SimConfig::default())
                    .into_iter()
                    .map(|k| format!("sim.{k}")),
            )
            .collect(),
    };
    let progress = Progress::new(a.scenes, "scenes", a.run.quiet);
    let t0 = Instant::now();
    let scenes = match eval::evaluate(&cfg, &sim, &plan, &|d| progress.update(d, "")) {
        Ok(s) => s,
        Err(e) if e.starts_with("method ") => return bad_input(e),
        Err(e) => bail!(e),
    };
    progress.finish();
    let rows = eval::summarise(&plan, &scenes);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let md = eval::markdown(&plan, &rows);
    write(&a.out.join("eval.md"), &md)?;
    write(&a.out.join("eval.csv"), &eval::csv(&plan, &rows))?;
    write(
        &a.out.join("eval-scenes.csv"),
        &eval::scenes_csv(&plan, &scenes),
    )?;
    write(
        &a.out.join("eval-attempts.jsonl"),
        &eval::attempts_jsonl(&plan, &scenes),
    )?;
    let bars: Vec<(String, f64, f64)> = rows
        .iter()
        .map(|r| {
            let ci95 = 1.96 * r.std_across_scenes / (plan.scenes.max(1) as f64).sqrt();
            (r.name.to_string(), r.success_rate, ci95)
        })
        .collect();
    dynamo_sim::raster::bar_chart(
        &format!("{} held-out scenes x {} grasps", plan.scenes, plan.grasps),
        &bars,
        &a.out.join("eval.png"),
    )
    .map_err(anyhow::Error::msg)?;
    print!("{md}");
    println!(
        "\n{:.1} s; wrote eval.md, eval.csv, eval-scenes.csv, eval-attempts.jsonl, eval.png in {}",
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
