//! Inference latency of ONNX models under tract, single-threaded and with tract's
//! multithreaded matmul, and (when the Python package is installed) the same files under
//! onnxruntime, all in one run so the ratios compare like with like.
//!
//! tract runs the plan the pipeline would (`infer.direct_convolutions`: dynamo's direct kernels
//! for the convolutions they take); at 1 thread tract's own plan of the same file takes its
//! turn in the same rounds, so the kernels' gain is measured in the run too.
//!
//! Input: a real crop tensor of a synthetic scene (the values do not change tract's work, but
//! keep the comparison honest). onnxruntime runs in a child Python process
//! (`tools/train/ort_bench.py`) on the same machine, taking turns with tract in
//! [`INTERLEAVED_ROUNDS`] rounds per model and thread count.

use crate::stages::{StageBench, Timing};
use crate::time_n;
use dynamo_grasp::crop::crop;
use dynamo_grasp::crop::CropScratch;
use dynamo_grasp::crop::ImageView;
use dynamo_grasp::onnx::{LoadOptions, OnnxModel};
use dynamo_pipeline::frames::{boxed_zeroed, AffordanceMaps, CropTensor};
use dynamo_pipeline::latency::LatencyHistogram;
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
pub fn crop_tensor(cfg: &Config) -> Box<CropTensor> {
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

/// Rounds in which tract and onnxruntime take turns on each model and thread count. A shared
/// VM's speed drifts by up to 1.6x within minutes; two blocks timed one after the other would
/// put that drift into their ratio. Each round times tract, then onnxruntime, back to back;
/// the ratio reported is the median of the rounds' ratios, the rows pool every round.
pub const INTERLEAVED_ROUNDS: usize = 5;

/// One onnxruntime timing of `path` with `threads` intra-op threads: every run's
/// microseconds.
fn onnxruntime(
    python: &str,
    path: &Path,
    iterations: usize,
    threads: usize,
) -> Result<Vec<f64>, String> {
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
    v["samples_us"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_f64()).collect::<Vec<f64>>())
        .filter(|a| !a.is_empty())
        .ok_or_else(|| "ort_bench output: no samples_us".to_string())
}

/// Median of `v` (NaN when empty).
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

/// Microsecond samples as a latency histogram.
fn histogram_of(samples_us: &[f64]) -> LatencyHistogram {
    let mut h = LatencyHistogram::fine();
    for &us in samples_us {
        h.record_ns((us * 1000.0) as u64);
    }
    h
}

/// Time every model: tract and onnxruntime (when `python` has it) at 1 and `threads` threads,
/// taking turns in [`INTERLEAVED_ROUNDS`] rounds of `iterations / rounds` runs each.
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
    let mut ort_timings = Vec::new();
    let mut ratios = Vec::new();
    let mut tract_p50 = std::collections::BTreeMap::new();
    let mut paired = std::collections::BTreeMap::new();
    let mut ort_note = None;
    let per_round = iterations.div_ceil(INTERLEAVED_ROUNDS).max(1);
    let th = threads.max(2);
    let label = |runtime: &str, m: &BenchModel, t: usize| {
        format!(
            "{runtime} {} ({t} thread{})",
            m.name,
            if t > 1 { "s" } else { "" }
        )
    };
    let mut own_convolutions = Vec::new();
    for m in models {
        for t_n in [1, th] {
            let options = LoadOptions {
                threads: t_n,
                ..LoadOptions::of(&cfg.infer)
            };
            let mut model = OnnxModel::from_bytes_with(&m.bytes, &m.path, &options)
                .map_err(|e| e.to_string())?;
            // At 1 thread, where dynamo's direct kernels took convolutions, tract's own plan
            // of the same file takes its turn in the same rounds.
            let mut plain = if t_n == 1 && !model.direct_convolutions().replaced.is_empty() {
                let options = LoadOptions {
                    direct_convolutions: false,
                    ..options.clone()
                };
                Some(
                    OnnxModel::from_bytes_with(&m.bytes, &m.path, &options)
                        .map_err(|e| e.to_string())?,
                )
            } else {
                None
            };
            let mut plain_h = LatencyHistogram::fine();
            let mut plain_ratios = Vec::new();
            let mut tract = LatencyHistogram::fine();
            let mut ort_samples = Vec::new();
            let mut round_ratios = Vec::new();
            for round in 0..INTERLEAVED_ROUNDS {
                let warmup = if round == 0 { 3 } else { 1 };
                let h = time_n(per_round, warmup, || {
                    model.run(&t, &mut out).expect("bench model runs");
                });
                tract.merge(&h);
                if let Some(plain) = plain.as_mut() {
                    let p = time_n(per_round, warmup, || {
                        plain.run(&t, &mut out).expect("bench model runs");
                    });
                    plain_ratios.push(p.summary().p50_us / h.summary().p50_us);
                    plain_h.merge(&p);
                }
                let (Some(py), None) = (python, &ort_note) else {
                    continue;
                };
                match onnxruntime(py, &m.path, per_round, t_n) {
                    Ok(samples) => {
                        let ort_round = histogram_of(&samples).summary().p50_us;
                        round_ratios.push(h.summary().p50_us / ort_round);
                        ort_samples.extend(samples);
                    }
                    Err(e) => ort_note = Some(format!("onnxruntime skipped: {e}")),
                }
            }
            let s = tract.summary();
            tract_p50.insert((m.name.clone(), t_n), s.p50_us);
            timings.push(Timing {
                name: label("tract", m, t_n),
                latency: s,
            });
            if plain.is_some() {
                timings.push(Timing {
                    name: format!("tract {} (1 thread, own convs)", m.name),
                    latency: plain_h.summary(),
                });
                own_convolutions.push((
                    format!(
                        "{}: tract's own convolutions / direct kernels p50 at 1 thread, median of {INTERLEAVED_ROUNDS} interleaved rounds",
                        m.name
                    ),
                    median(&mut plain_ratios),
                ));
            }
            if !ort_samples.is_empty() && ort_note.is_none() {
                ort_timings.push(Timing {
                    name: label("onnxruntime", m, t_n),
                    latency: histogram_of(&ort_samples).summary(),
                });
                paired.insert((m.name.clone(), t_n), median(&mut round_ratios));
            }
        }
    }
    timings.extend(ort_timings);
    ratios.extend(own_convolutions);
    for m in models {
        let n = &m.name;
        if let (Some(a), Some(b)) = (
            tract_p50.get(&(n.clone(), 1)),
            tract_p50.get(&(n.clone(), th)),
        ) {
            ratios.push((format!("tract {n}: 1 thread / {th} threads p50"), a / b));
        }
        for t_n in [1, th] {
            if let Some(r) = paired.get(&(n.clone(), t_n)) {
                ratios.push((
                    format!(
                        "{n}: tract / onnxruntime p50 at {t_n} thread(s), median of {INTERLEAVED_ROUNDS} interleaved rounds"
                    ),
                    *r,
                ));
            }
        }
    }
    if models.len() >= 2 {
        let (a, b) = (&models[0].name, &models[1].name);
        if let (Some(x), Some(y)) = (
            tract_p50.get(&(b.clone(), 1)),
            tract_p50.get(&(a.clone(), 1)),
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
    let options = LoadOptions {
        threads: 1,
        ..LoadOptions::of(&cfg.infer)
    };
    let mut m = OnnxModel::from_bytes_with(&model.bytes, &model.path, &options)
        .map_err(|e| e.to_string())?;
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
