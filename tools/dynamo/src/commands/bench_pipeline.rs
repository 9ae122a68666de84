//! `dynamo bench pipeline [--vs-python]`: the whole pipeline on one recorded frame, replayed at
//! the camera rate, per stage and end to end; with `--vs-python`, the Python stack a user would
//! otherwise run (tools/reference/python_stack.py: numpy crop, onnxruntime, sklearn DBSCAN,
//! ur-analytic-ik) on the same frame in the same run, and the ratios.
//!
//! Steps:
//! 1. the frame (default: the shared DYNAMO-GRASP sample `single/`, target 49, the original
//!    camera's intrinsics) is written as a one-frame recording and replayed in a loop;
//! 2. `dynamo run`'s pipeline runs `--frames` frames on it and reports its table;
//! 3. the frame is cropped and scored once in process, and the tensor and map saved, so that
//!    the Python cluster step is also timed on the very maps our cluster stage gets;
//! 4. the Python stack runs `--frames` frames in a child process and prints JSON;
//! 5. the table: per stage p50 and p99 of both, Python / pipeline.
//!
//! The two sides do not do identical work, and the table says so: the pipeline's end to end
//! runs from the capture stamp to the published decision (capture, four shared-memory hops,
//! reach with collision checks and a trajectory), the Python loop from arrays in memory to
//! one IK solution; our cluster stage also scores the seal at each candidate.

use crate::cli::{load_config, ConfigArgs};
use anyhow::{anyhow, bail, Context, Result};
use dynamo_contract::{boxed_zeroed, AffordanceMaps, GRID, GRID_CELLS};
use dynamo_io::recording::{self, MetaOverrides, Recording};
use dynamo_launcher::launch;
use dynamo_pipeline::latency::LatencySummary;
use dynamo_rt_config::{CameraSource, Config};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// What `dynamo bench pipeline` was asked.
pub struct PipelineBenchArgs {
    /// Configuration (camera rate, model, crop mode).
    pub config: ConfigArgs,
    /// Frames on each side.
    pub frames: u64,
    /// A DYNAMO-GRASP frame directory (depth_image*.npy, segmask*.npy).
    pub sample: PathBuf,
    /// Target object id in the segmentation mask.
    pub target: u8,
    /// Python with the reference stack's packages; None = no Python side.
    pub python: Option<String>,
    /// onnxruntime intra-op threads.
    pub python_threads: usize,
    /// Run the Python frames back to back instead of at the pipeline's camera rate.
    pub python_back_to_back: bool,
}

/// One stage's row: the pipeline's and the Python stack's processing time.
#[derive(Debug, Serialize)]
pub struct VsRow {
    /// Stage (pipeline name; the Python step that does its work).
    pub stage: String,
    /// The pipeline's p50 / p99, us.
    pub pipeline_p50_us: f64,
    /// The pipeline's p99, us.
    pub pipeline_p99_us: f64,
    /// The Python step's p50, us (None: no Python side or no counterpart).
    pub python_p50_us: Option<f64>,
    /// The Python step's p99, us.
    pub python_p99_us: Option<f64>,
}

impl VsRow {
    fn ratio(py: Option<f64>, ours: f64) -> Option<f64> {
        py.filter(|_| ours > 0.0).map(|p| p / ours)
    }
}

/// The whole result.
#[derive(Debug, Serialize)]
pub struct PipelineBench {
    /// Rows per stage, then end to end.
    pub rows: Vec<VsRow>,
    /// The pipeline's frame accounting and decisions, as `dynamo run` reports them.
    pub pipeline: serde_json::Value,
    /// The Python stack's JSON (its versions, the first frame's candidates).
    pub python: Option<serde_json::Value>,
    /// Our selection's grasp cells (row, col) on the map the Python step is also timed on.
    pub our_cells_on_pipeline_map: Vec<[usize; 2]>,
    /// What differs between the two sides.
    pub notes: Vec<String>,
}

impl PipelineBench {
    /// A table for a terminal.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<34} {:>10} {:>10} {:>10} {:>10} {:>9} {:>9}\n",
            "stage (python step)", "ours_p50", "ours_p99", "py_p50", "py_p99", "p50_x", "p99_x"
        );
        let f =
            |v: Option<f64>, d: usize| v.map_or_else(|| "-".to_string(), |x| format!("{x:.d$}"));
        for r in &self.rows {
            s.push_str(&format!(
                "{:<34} {:>10.1} {:>10.1} {:>10} {:>10} {:>9} {:>9}\n",
                r.stage,
                r.pipeline_p50_us,
                r.pipeline_p99_us,
                f(r.python_p50_us, 1),
                f(r.python_p99_us, 1),
                f(VsRow::ratio(r.python_p50_us, r.pipeline_p50_us), 2),
                f(VsRow::ratio(r.python_p99_us, r.pipeline_p99_us), 2),
            ));
        }
        s.push_str("p50_x, p99_x: Python / pipeline (higher = the pipeline is faster)\n");
        for n in &self.notes {
            s.push_str(&format!("note: {n}\n"));
        }
        s
    }
}

/// Write the sample as a one-frame recording the replay camera loops over.
fn write_replay(sample: &Path, target: u8, dir: &Path) -> Result<recording::RecordedFrame> {
    let overrides = MetaOverrides {
        target_id: Some(u32::from(target)),
        ..MetaOverrides::dynamo_grasp()
    };
    let rec = Recording::open(sample, overrides)
        .with_context(|| format!("--sample {}", sample.display()))?;
    let mut frame = rec
        .load(0)
        .with_context(|| format!("--sample {}", sample.display()))?;
    let unit = frame.meta.depth_unit_m;
    let counts: Vec<u16> = match &frame.depth {
        recording::DepthData::Counts(c) => c.clone(),
        recording::DepthData::Metres(m) => m
            .iter()
            .map(|&d| {
                if d.is_finite() && d > 0.0 {
                    (d / unit).round().clamp(1.0, u16::MAX as f32) as u16
                } else {
                    0
                }
            })
            .collect(),
    };
    recording::write_frame(dir, 0, &frame.meta, &counts, &frame.mask)?;
    frame.depth = recording::DepthData::Counts(counts);
    Ok(frame)
}

/// The first frame's depth and mask files, which the Python side loads with numpy: the
/// original's `depth_image*.npy` / `segmask*.npy` pair (paired by [`Recording::open`]).
fn dynamo_grasp_pair(dir: &Path) -> Result<(PathBuf, PathBuf)> {
    let rec = Recording::open(dir, MetaOverrides::dynamo_grasp())
        .with_context(|| format!("--sample {}", dir.display()))?;
    let (depth, mask) = rec.files(0);
    let npy = |p: &Path| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    if !(npy(depth) && npy(mask)) {
        bail!(
            "--sample {}: the Python side reads the original's depth_image*.npy and segmask*.npy, not {}",
            dir.display(),
            depth.display()
        );
    }
    Ok((depth.to_path_buf(), mask.to_path_buf()))
}

/// The ONNX file the Python side loads: `infer.model_path`, or the built-in model's bytes.
fn model_file(cfg: &Config, dir: &Path) -> Result<PathBuf> {
    if !cfg.infer.model_path.is_empty() {
        return Ok(PathBuf::from(&cfg.infer.model_path));
    }
    let (bytes, _) = dynamo_grasp::scorer::builtin_model(cfg.infer.builtin_model);
    let p = dir.join("model.onnx");
    std::fs::write(&p, bytes).with_context(|| format!("writing {}", p.display()))?;
    Ok(p)
}

fn summary_of(v: &serde_json::Value) -> Option<(f64, f64)> {
    Some((v["p50_us"].as_f64()?, v["p99_us"].as_f64()?))
}

/// Run the bench (module docs).
pub fn run(a: &PipelineBenchArgs) -> Result<PipelineBench> {
    let mut cfg = load_config(&a.config)?;
    let work = std::env::temp_dir().join(format!("dynamo-bench-pipeline-{}", std::process::id()));
    let replay = work.join("replay");
    let result = (|| {
        let frame = write_replay(&a.sample, a.target, &replay)?;
        cfg.camera.source = CameraSource::Replay;
        cfg.camera.replay_dir = replay.display().to_string();
        cfg.camera.replay_loop = true;
        cfg.validate().context("the bench's replay configuration")?;

        // The pipeline.
        let stop = Arc::new(AtomicBool::new(false));
        let report = launch::run_pipeline(
            &dynamo_launcher::graph::pipeline_graph(),
            &cfg,
            a.frames,
            stop,
            None,
            None,
            None,
        )?;
        if !report.errors.is_empty() {
            bail!("the pipeline run failed: {}", report.errors.join("; "));
        }

        // The same frame's tensor and map, for the Python cluster step on our maps.
        let t = crate::commands::frames::crop_recorded(&frame, &cfg.crop)?;
        let mut scorer = dynamo_grasp::scorer::Scorer::for_config(&cfg)?;
        let mut maps = boxed_zeroed::<AffordanceMaps>();
        scorer
            .score(&t, &mut maps)
            .map_err(|r| anyhow!("scoring the bench frame: {}", r.name()))?;
        let tensor_npy = work.join("tensor.npy");
        let map_npy = work.join("map.npy");
        dynamo_io::npy::write_npy_f32(
            &tensor_npy,
            &[4, GRID as u64, GRID as u64],
            &t.data[..4 * GRID_CELLS],
        )?;
        dynamo_io::npy::write_npy_f32(
            &map_npy,
            &[GRID as u64, GRID as u64],
            &maps.maps[..GRID_CELLS],
        )?;

        // Our selection on that map (the cluster stage's ranking), to set beside the Python
        // step's on the same map.
        let mask = &t.data[3 * GRID_CELLS..4 * GRID_CELLS];
        let mut selector = dynamo_grasp::selection::Selector::new(&cfg.cluster);
        let picks: Vec<[usize; 2]> = selector
            .rank(&maps.maps[..GRID_CELLS], mask)
            .iter()
            .take(cfg.cluster.max_candidates)
            .map(|p| [p.row, p.col])
            .collect();

        // The Python stack.
        let python = match &a.python {
            None => None,
            Some(py) => Some(run_python(py, a, &cfg, &work, &tensor_npy, &map_npy)?),
        };
        Ok(assemble(&report, python, picks))
    })();
    let _ = std::fs::remove_dir_all(&work);
    result
}

fn run_python(
    py: &str,
    a: &PipelineBenchArgs,
    cfg: &Config,
    work: &Path,
    tensor_npy: &Path,
    map_npy: &Path,
) -> Result<serde_json::Value> {
    let kin = dynamo_geometry::kinematics::UrKinematics::new(cfg.robot.dh_params());
    let q0 = cfg.camera.observation_pose_rad;
    let cam = dynamo_geometry::cell::camera_pose(&cfg.camera, &kin, &q0).to_homogeneous();
    let cam_rows: Vec<f64> = (0..4)
        .flat_map(|r| (0..4).map(move |c| (r, c)))
        .map(|(r, c)| cam[(r, c)])
        .collect();
    let (depth, segmask) = dynamo_grasp_pair(&a.sample)?;
    let spec = serde_json::json!({
        "depth": depth, "segmask": segmask, "target": a.target,
        "model": model_file(cfg, work)?,
        "camera_in_base": cam_rows, "tcp_m": cfg.tool.tcp_m(), "q0": q0,
        "argmax_below": cfg.cluster.argmax_below, "threshold": cfg.cluster.threshold,
        "eps_px": cfg.cluster.eps_px, "min_samples": cfg.cluster.min_samples,
        "max_candidates": cfg.cluster.max_candidates,
        "normal_radius_m": cfg.infer.normal_radius_m,
        "tensor_npy": tensor_npy, "map_npy": map_npy,
    });
    let spec_path = work.join("spec.json");
    std::fs::write(&spec_path, serde_json::to_string_pretty(&spec)?)?;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../reference/python_stack.py");
    let out = std::process::Command::new(py)
        .arg(&script)
        .arg("--spec")
        .arg(&spec_path)
        .arg("--frames")
        .arg(a.frames.to_string())
        .arg("--threads")
        .arg(a.python_threads.to_string())
        .arg("--rate-hz")
        .arg(if a.python_back_to_back {
            "0".to_string()
        } else {
            cfg.pipeline.camera_rate_hz.to_string()
        })
        .output()
        .with_context(|| format!("--python {py}: cannot start it"))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(text.trim()).map_err(|_| {
        anyhow!(
            "--python {py}: {} printed no result (status {}): {}",
            script.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        )
    })?;
    if let Some(e) = v["error"].as_str() {
        bail!("--python {py}: {e}");
    }
    Ok(v)
}

fn assemble(
    report: &dynamo_launcher::report::RunReport,
    py: Option<serde_json::Value>,
    our_cells: Vec<[usize; 2]>,
) -> PipelineBench {
    let stage = |name: &str| report.stages.iter().find(|s| s.name == name);
    let ours = |name: &str| -> (f64, f64) {
        stage(name).map_or((0.0, 0.0), |s| (s.processing.p50_us, s.processing.p99_us))
    };
    let pys = |key: &str| py.as_ref().and_then(|v| summary_of(&v["stages"][key]));
    let mut rows = Vec::new();
    let mut push = |label: &str, (p50, p99): (f64, f64), theirs: Option<(f64, f64)>| {
        rows.push(VsRow {
            stage: label.to_string(),
            pipeline_p50_us: p50,
            pipeline_p99_us: p99,
            python_p50_us: theirs.map(|t| t.0),
            python_p99_us: theirs.map(|t| t.1),
        })
    };
    push("capture (-)", ours("capture"), None);
    push("crop (numpy original crop)", ours("crop"), pys("crop"));
    push("infer (onnxruntime)", ours("infer"), pys("infer"));
    push(
        "cluster (sklearn DBSCAN + normals)",
        ours("cluster"),
        pys("cluster"),
    );
    let same = py
        .as_ref()
        .and_then(|v| summary_of(&v["cluster_on_pipeline_maps"]["latency"]));
    push("cluster (python on our maps)", ours("cluster"), same);
    push("reach (ur-analytic-ik)", ours("reach"), pys("ik"));
    let e2e: LatencySummary = report
        .end_to_end
        .as_ref()
        .map(|e| e.latency)
        .unwrap_or_default();
    let py_e2e = py.as_ref().and_then(|v| summary_of(&v["end_to_end"]));
    push("end to end", (e2e.p50_us, e2e.p99_us), py_e2e);
    let mut notes = vec![
        "ours end to end: capture stamp to the published decision (capture, 4 shared-memory hops, reach with IK, limits, collision checks and a trajectory); Python: arrays in memory to one IK solution, one thread, no transport".into(),
        "our cluster stage also scores the seal at each candidate; the Python step does not".into(),
        "reach vs IK: the reach stage plans (IK of entry and pre-grasp, limits, bin collision, ruckig); the Python step solves IK once".into(),
    ];
    if let Some(rate) = py.as_ref().and_then(|v| v["rate_hz"].as_f64()) {
        notes.push(if rate > 0.0 {
            format!("both sides paced: a frame every 1/{rate} s (the camera rate); --python-back-to-back runs the Python frames without pause")
        } else {
            "the Python frames ran back to back (--python-back-to-back), the pipeline's at the camera rate".to_string()
        });
    }
    PipelineBench {
        rows,
        pipeline: serde_json::json!({
            "frames": report.frames,
            "decisions": report.decisions,
            "rejects": report.rejects,
            "late_decisions": report.late_decisions,
        }),
        python: py,
        our_cells_on_pipeline_map: our_cells,
        notes,
    }
}
