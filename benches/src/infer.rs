//! Inference latency of ONNX models under tract, single-threaded and with tract's
//! multithreaded matmul, and (when the Python package is installed) the same files under
//! onnxruntime, all in one run so the ratios compare like with like.
//!
//! Input: a real crop tensor of a synthetic scene (the values do not change tract's work, but
//! keep the comparison honest). onnxruntime runs in a child Python process
//! (`tools/train/ort_bench.py`) one model at a time, after tract, on the same machine.

use crate::stages::{StageBench, Timing};
use crate::time_n;
use dynamo_grasp::crop::crop;
use dynamo_grasp::crop::CropScratch;
use dynamo_grasp::crop::ImageView;
use dynamo_grasp::onnx::OnnxModel;
use dynamo_pipeline::frames::{boxed_zeroed, AffordanceMaps, CropTensor};
use dynamo_rt_config::Config;
use std::path::{Path, PathBuf};

/// A model to time: a name and its bytes' origin.
pub struct BenchModel {
    /// Label in the table.
    pub name: String,
    /// File (for onnxruntime and messages).
    pub path: PathBuf,
    /// Bytes (the shipped model is embedded).
    pub bytes: Vec<u8>,
}

/// A real crop of a synthetic scene, with its colour channels (for the RGB model; a depth
/// model reads the first four).
fn crop_tensor(cfg: &Config) -> Box<CropTensor> {
    let mut cfg = cfg.clone();
    cfg.camera.colour = true;
    let cfg = &cfg;
    let sf = dynamo_synthetic::synthetic_frame(cfg, cfg.camera.seed);
    let f = &sf.frame;
    let view = ImageView {
        width: f.width as usize,
        height: f.height as usize,
        intrinsics: f.intrinsics,
        depth: dynamo_grasp::crop::CountsDepth {
            counts: &f.depth,
            unit_m: f.depth_unit_m,
        },
        mask: &f.mask,
        target_id: f.target_id,
    };
    let mut t = boxed_zeroed::<CropTensor>();
    crop(&view, &cfg.crop, &mut CropScratch::new(), &mut t).expect("synthetic frame crops");
    dynamo_grasp::crop::fill_colour(f.colour.as_deref(), view.width, view.height, &mut t);
    t
}

/// onnxruntime p50/p99/max (us) for `path` with `threads` intra-op threads, if available.
fn onnxruntime(
    python: &str,
    path: &Path,
    iterations: usize,
    threads: usize,
) -> Result<(f64, f64, f64), String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/train/ort_bench.py");
    let out = std::process::Command::new(python)
        .arg(&script)
        .arg("--model")
        .arg(path)
        .args([
            "--iterations",
            &iterations.to_string(),
            "--threads",
            &threads.to_string(),
        ])
        .output()
        .map_err(|e| format!("{python}: {e}"))?;
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr)
            .lines()
            .last()
            .unwrap_or("failed")
            .to_string());
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).map_err(|e| format!("ort_bench output: {e}"))?;
    let get = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    Ok((get("p50_us"), get("p99_us"), get("max_us")))
}

/// Time every model: tract 1 thread, tract `threads` threads, onnxruntime 1 and `threads`.
pub fn infer_bench(
    cfg: &Config,
    models: &[BenchModel],
    iterations: usize,
    threads: usize,
    python: Option<&str>,
) -> Result<StageBench, String> {
    let t = crop_tensor(cfg);
    let mut out = boxed_zeroed::<AffordanceMaps>();
    let mut timings = Vec::new();
    let mut ratios = Vec::new();
    let mut p50 = std::collections::BTreeMap::new();
    for m in models {
        for th in [1, threads.max(2)] {
            let mut model =
                OnnxModel::from_bytes(&m.bytes, &m.path, th).map_err(|e| e.to_string())?;
            let h = time_n(iterations, 3, || {
                model.run(&t, &mut out).expect("bench model runs");
            });
            let s = h.summary();
            p50.insert((m.name.clone(), "tract", th), s.p50_us);
            timings.push(Timing {
                name: format!(
                    "tract {} ({th} thread{})",
                    m.name,
                    if th > 1 { "s" } else { "" }
                ),
                latency: s,
            });
        }
    }
    let mut ort_note = None;
    if let Some(py) = python {
        'models: for m in models {
            for th in [1, threads.max(2)] {
                match onnxruntime(py, &m.path, iterations, th) {
                    Ok((a, b, max)) => {
                        p50.insert((m.name.clone(), "ort", th), a);
                        timings.push(Timing {
                            name: format!(
                                "onnxruntime {} ({th} thread{})",
                                m.name,
                                if th > 1 { "s" } else { "" }
                            ),
                            latency: dynamo_pipeline::latency::LatencySummary {
                                count: iterations as u64,
                                p50_us: a,
                                p99_us: b,
                                max_us: max,
                                ..Default::default()
                            },
                        });
                    }
                    Err(e) => {
                        ort_note = Some(format!("onnxruntime skipped: {e}"));
                        break 'models;
                    }
                }
            }
        }
    }
    let th = threads.max(2);
    for m in models {
        let n = &m.name;
        if let (Some(a), Some(b)) = (
            p50.get(&(n.clone(), "tract", 1)),
            p50.get(&(n.clone(), "tract", th)),
        ) {
            ratios.push((format!("tract {n}: 1 thread / {th} threads p50"), a / b));
        }
        for t in [1, th] {
            if let (Some(a), Some(b)) = (
                p50.get(&(n.clone(), "tract", t)),
                p50.get(&(n.clone(), "ort", t)),
            ) {
                ratios.push((
                    format!("{n}: tract / onnxruntime p50 at {t} thread(s)"),
                    a / b,
                ));
            }
        }
    }
    if models.len() >= 2 {
        let (a, b) = (&models[0].name, &models[1].name);
        if let (Some(x), Some(y)) = (
            p50.get(&(b.clone(), "tract", 1)),
            p50.get(&(a.clone(), "tract", 1)),
        ) {
            ratios.push((format!("tract 1 thread: {b} / {a} p50"), x / y));
        }
    }
    if let Some(n) = ort_note {
        ratios.push((n, f64::NAN));
    }
    Ok(StageBench { timings, ratios })
}

/// One row of [`infer_profile`]: time per run in one node, or summed over an operator kind.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ProfileRow {
    /// The node's name, or the operator kind for the summary rows.
    pub what: String,
    /// tract's operator.
    pub op: String,
    /// Median microseconds per run.
    pub p50_us: f64,
    /// Share of the summed medians.
    pub share: f64,
}

/// Where tract's time goes in one model at 1 thread: per operator kind (summed over its
/// nodes), then the slowest `top` nodes, on the same crop tensor as [`infer_bench`].
pub fn infer_profile(
    cfg: &Config,
    model: &BenchModel,
    runs: usize,
    top: usize,
) -> Result<(Vec<ProfileRow>, Vec<ProfileRow>), String> {
    let t = crop_tensor(cfg);
    let mut m = OnnxModel::from_bytes(&model.bytes, &model.path, 1).map_err(|e| e.to_string())?;
    let nodes = m.profile(&t, runs)?;
    let total: f64 = nodes.iter().map(|n| n.p50_us).sum::<f64>().max(1e-9);
    let mut by_op: std::collections::BTreeMap<String, (usize, f64)> = Default::default();
    for n in &nodes {
        let e = by_op.entry(n.op.clone()).or_default();
        e.0 += 1;
        e.1 += n.p50_us;
    }
    let mut ops: Vec<ProfileRow> = by_op
        .into_iter()
        .map(|(op, (count, us))| ProfileRow {
            what: format!("{count} node(s)"),
            op,
            p50_us: us,
            share: us / total,
        })
        .collect();
    ops.sort_by(|a, b| b.p50_us.total_cmp(&a.p50_us));
    let mut slow: Vec<ProfileRow> = nodes
        .iter()
        .map(|n| ProfileRow {
            what: n.node.clone(),
            op: n.op.clone(),
            p50_us: n.p50_us,
            share: n.p50_us / total,
        })
        .collect();
    slow.sort_by(|a, b| b.p50_us.total_cmp(&a.p50_us));
    slow.truncate(top);
    Ok((ops, slow))
}

/// [`infer_profile`]'s two tables for a terminal.
pub fn profile_table(model: &str, ops: &[ProfileRow], slow: &[ProfileRow]) -> String {
    let total: f64 = ops.iter().map(|r| r.p50_us).sum();
    let mut s =
        format!("tract profile of {model} at 1 thread: {total:.0} us per run summed over nodes\n");
    for (title, what, rows) in [("", "nodes", ops), ("slowest nodes\n", "node", slow)] {
        s.push_str(&format!(
            "{title}{:<24} {:<44} {:>9} {:>6}\n",
            "op", what, "p50_us", "share"
        ));
        for r in rows {
            s.push_str(&format!(
                "{:<24} {:<44} {:>9.1} {:>5.1}%\n",
                r.op,
                r.what,
                r.p50_us,
                100.0 * r.share
            ));
        }
    }
    s
}
