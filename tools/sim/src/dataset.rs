//! Sharded, deterministic dataset generation and the merge step.
//!
//! Scene `i` of a dataset with seed `S` is drawn from seed `S + i`, so a dataset covers the
//! seed range `[S, S + scenes)` and held-out evaluation seeds are easy to keep disjoint.
//! Shard `I/K` generates the scenes with `i % K == I`; a scene's files depend only on `S`
//! and `i` (never on the shard, the thread or the time), so shards run as independent
//! processes anywhere (a Slurm array, a Kubernetes Indexed Job; see docs/simulator.md) and
//! a rerun reproduces them byte for byte.
//!
//! Layout of `OUT`:
//! - `scenes/NNNNNN.input.npy`: float32 4x256x256, the pipeline's crop tensor (x, y, z, mask);
//! - `scenes/NNNNNN.label.npy`: float32 256x256, grasp score in [0, 1] at candidate cells,
//!   -100 elsewhere;
//! - `scenes/NNNNNN.angle.npy` (only with `sim.angle_every` > 0): float32 3x256x256, GRASP-OPT's
//!   labels at the cells given angle trials: the best trial's score, its roll and its pitch
//!   offset from the normal approach (radians), -100 elsewhere;
//! - `manifest-III-of-KKK.json`: one per shard (parameters, and per scene the seed, objects,
//!   target, and every grasp with its outcome and reason);
//! - `manifest.json`: written by `dynamo sim merge OUT` once every shard is there.

use crate::config::SimConfig;
use crate::episode::{prepare, Episode};
use crate::grasp::Outcome;
use crate::label::{
    outcome_counts, refusal_counts, touch_counts, LabelledGrasp, Labeller, ANGLE_LABEL_CHANNELS,
};
use dynamo_contract::{GRID, GRID_CELLS, TENSOR_CHANNELS, TENSOR_CHANNELS_RGB};
use dynamo_grasp::crop::CropScratch;
use dynamo_grasp::planner::ReachPlanner;
use dynamo_io::npy::write_npy_f32;
use dynamo_rt_config::Config;
use dynamo_synthetic::scene::Shape;
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Format tag in every manifest.
pub const FORMAT: &str = "dynamo-sim-dataset/2";

/// Shard `index` of `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// 0-based index.
    pub index: usize,
    /// Number of shards.
    pub count: usize,
}

impl Shard {
    /// The whole dataset.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Parse `I/K` (0 <= I < K).
    pub fn parse(s: &str) -> Result<Self, String> {
        let err = || format!("--shard {s:?}: expected I/K with 0 <= I < K, e.g. 0/4");
        let (i, k) = s.split_once('/').ok_or_else(err)?;
        let (index, count): (usize, usize) = (
            i.trim().parse().map_err(|_| err())?,
            k.trim().parse().map_err(|_| err())?,
        );
        if count == 0 || index >= count {
            return Err(err());
        }
        Ok(Self { index, count })
    }

    /// The scene indices of this shard.
    pub fn scenes(&self, total: usize) -> Vec<usize> {
        (self.index..total).step_by(self.count).collect()
    }

    /// This shard's manifest file name.
    pub fn manifest_name(&self) -> String {
        format!("manifest-{:03}-of-{:03}.json", self.index, self.count)
    }
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct GenPlan {
    /// Scenes in the whole dataset.
    pub scenes: usize,
    /// Dataset seed: scene i uses seed + i.
    pub seed: u64,
    /// This process's shard.
    pub shard: Shard,
    /// Output directory.
    pub out: PathBuf,
    /// Worker threads in this process.
    pub jobs: usize,
}

#[derive(Serialize)]
struct ObjectEntry {
    id: u8,
    name: &'static str,
    shape: &'static str,
    /// Full extents (cuboid x, y, z) or (radius, height), metres.
    size_m: Vec<f32>,
    position_m: [f32; 3],
    rotation_xyzw: [f32; 4],
    mass_kg: f32,
    friction: f32,
}

#[derive(Serialize)]
struct SceneEntry<'a> {
    index: usize,
    seed: u64,
    scene_seed: u64,
    rejected_draws: &'a [String],
    settle_steps: usize,
    target_id: u32,
    objects: Vec<ObjectEntry>,
    input: String,
    label: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    angle: Option<String>,
    labelled: usize,
    successes: usize,
    outcomes: serde_json::Map<String, Value>,
    grasps: &'a [LabelledGrasp],
}

/// One scene's result, serialised (kept as JSON so shards merge without a schema).
pub struct SceneRecord {
    /// Scene index.
    pub index: usize,
    /// The manifest entry.
    pub entry: Value,
    /// Grasps labelled.
    pub labelled: usize,
    /// Outcome counts, [`Outcome::ALL`] order.
    pub outcomes: [u64; 8],
    /// Reach refusals by reason.
    pub refusals: BTreeMap<String, u64>,
    /// First touches of the approach sweeps that ended an attempt.
    pub touches: BTreeMap<String, u64>,
    /// GRASP-OPT's angle trials.
    pub angles: AngleTally,
}

/// What GRASP-OPT's angle trials found (`sim.angle_every` > 0).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AngleTally {
    /// Points tried at every angle.
    pub points: u64,
    /// ... of which the normal approach succeeded ...
    pub normal_successes: u64,
    /// ... and at least one of the five trials succeeded ...
    pub any_successes: u64,
    /// ... and the best trial is a tilt (strictly better than the normal).
    pub tilted_best: u64,
    /// Outcomes of the tilted trials, [`Outcome::ALL`] order.
    pub tilted_outcomes: [u64; 8],
}

impl AngleTally {
    fn of(grasps: &[LabelledGrasp]) -> Self {
        let mut t = Self::default();
        for g in grasps.iter().filter(|g| !g.angle_trials.is_empty()) {
            t.points += 1;
            let normal_ok = g.result.outcome == Outcome::Success;
            t.normal_successes += normal_ok as u64;
            let tilt_ok = g.angle_trials.iter().any(|a| a.outcome == Outcome::Success);
            t.any_successes += (normal_ok || tilt_ok) as u64;
            let best_tilt = g
                .angle_trials
                .iter()
                .map(|a| a.score)
                .fold(f32::MIN, f32::max);
            t.tilted_best += (best_tilt > g.result.score) as u64;
            for a in &g.angle_trials {
                let i = Outcome::ALL
                    .iter()
                    .position(|&o| o == a.outcome)
                    .expect("listed");
                t.tilted_outcomes[i] += 1;
            }
        }
        t
    }

    fn add(&mut self, o: &Self) {
        self.points += o.points;
        self.normal_successes += o.normal_successes;
        self.any_successes += o.any_successes;
        self.tilted_best += o.tilted_best;
        for (a, b) in self.tilted_outcomes.iter_mut().zip(o.tilted_outcomes) {
            *a += b;
        }
    }
}

fn scene_entry(
    index: usize,
    ep: &Episode,
    grasps: &[LabelledGrasp],
    counts: &[u64; 8],
    angles: bool,
) -> Value {
    let objects = ep
        .settled
        .scene
        .objects
        .iter()
        .zip(&ep.settled.props)
        .map(|(o, p)| {
            let (shape, size_m) = match o.shape {
                Shape::Cuboid { half } => ("cuboid", (half * 2.0).to_array().to_vec()),
                Shape::Cylinder {
                    radius,
                    half_height,
                } => ("cylinder", vec![radius, half_height * 2.0]),
            };
            ObjectEntry {
                id: o.id,
                name: o.name,
                shape,
                size_m,
                position_m: o.position.to_array(),
                rotation_xyzw: glam::Quat::from_mat3(&o.rotation).normalize().to_array(),
                mass_kg: p.mass_kg,
                friction: p.friction,
            }
        })
        .collect();
    let outcomes = Outcome::ALL
        .iter()
        .zip(counts.iter().copied())
        .map(|(o, n)| (o.name().to_string(), Value::from(n)))
        .collect();
    serde_json::to_value(SceneEntry {
        index,
        seed: ep.seed,
        scene_seed: ep.scene_seed,
        rejected_draws: &ep.rejected,
        settle_steps: ep.settled.settle_steps,
        target_id: ep.frame.target_id,
        objects,
        input: format!("scenes/{index:06}.input.npy"),
        label: format!("scenes/{index:06}.label.npy"),
        angle: angles.then(|| format!("scenes/{index:06}.angle.npy")),
        labelled: grasps.len(),
        successes: counts[0] as usize,
        outcomes,
        grasps,
    })
    .expect("plain data serialises")
}

/// Generate and write one scene.
fn generate_scene_files(
    cfg: &Config,
    sim: &SimConfig,
    plan: &GenPlan,
    index: usize,
    planner: &mut ReachPlanner,
    scratch: &mut CropScratch,
    labeller: &mut Labeller,
) -> Result<SceneRecord, String> {
    let seed = plan.seed.wrapping_add(index as u64);
    let ep = prepare(cfg, sim, planner, scratch, seed).map_err(|e| e.to_string())?;
    let (grasps, labels, angles) = labeller.label(&ep, sim, planner);
    let dir = plan.out.join("scenes");
    let input = dir.join(format!("{index:06}.input.npy"));
    let label = dir.join(format!("{index:06}.label.npy"));
    // With camera.colour the input carries r, g, b after x, y, z, mask (7 channels).
    let channels = if ep.tensor.colour == 1 {
        TENSOR_CHANNELS_RGB
    } else {
        TENSOR_CHANNELS
    };
    write_npy_f32(
        &input,
        &[channels as u64, GRID as u64, GRID as u64],
        &ep.tensor.data[..channels * GRID_CELLS],
    )
    .map_err(|e| e.to_string())?;
    write_npy_f32(&label, &[GRID as u64, GRID as u64], &labels).map_err(|e| e.to_string())?;
    if let Some(angles) = &angles {
        let path = dir.join(format!("{index:06}.angle.npy"));
        let shape = [ANGLE_LABEL_CHANNELS as u64, GRID as u64, GRID as u64];
        write_npy_f32(&path, &shape, angles).map_err(|e| e.to_string())?;
    }
    let outcomes = outcome_counts(grasps.iter().map(|g| &g.result));
    Ok(SceneRecord {
        index,
        entry: scene_entry(index, &ep, &grasps, &outcomes, angles.is_some()),
        labelled: grasps.len(),
        outcomes,
        refusals: refusal_counts(grasps.iter().map(|g| &g.result)),
        touches: touch_counts(grasps.iter().map(|g| &g.result)),
        angles: AngleTally::of(&grasps),
    })
}

/// Progress as scenes finish: (scenes done, grasps labelled so far).
pub type Progress<'a> = &'a (dyn Fn(usize, usize) + Sync);

/// Totals of a generation run.
#[derive(Debug, Clone, Default)]
pub struct GenSummary {
    /// Scenes written.
    pub scenes: usize,
    /// Grasps simulated.
    pub grasps: usize,
    /// Outcome counts, [`Outcome::ALL`] order.
    pub outcomes: [u64; 8],
    /// Reach refusals by reason (`collision tool_body/floor`, `joint_limit`, ...).
    pub refusals: BTreeMap<String, u64>,
    /// First touches of the approach sweeps that ended an attempt (`collision
    /// tool_body/side_+y`, `collision cup/object`, ...).
    pub touches: BTreeMap<String, u64>,
    /// GRASP-OPT's angle trials.
    pub angles: AngleTally,
}

/// Generate this process's shard with `plan.jobs` threads and write its manifest.
pub fn generate(
    cfg: &Config,
    sim: &SimConfig,
    plan: &GenPlan,
    progress: Progress,
) -> Result<GenSummary, String> {
    sim.validate().map_err(|e| e.to_string())?;
    if plan.scenes == 0 {
        return Err("--scenes 0: nothing to generate".into());
    }
    std::fs::create_dir_all(plan.out.join("scenes"))
        .map_err(|e| format!("{}: {e}", plan.out.display()))?;
    let indices = plan.shard.scenes(plan.scenes);
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let grasps = AtomicUsize::new(0);
    let jobs = plan.jobs.clamp(1, 64);
    let mut results: Vec<Result<SceneRecord, String>> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..jobs)
            .map(|_| {
                s.spawn(|| {
                    let mut planner = ReachPlanner::new(cfg);
                    let mut scratch = CropScratch::new();
                    let mut labeller = Labeller::new(cfg);
                    let mut mine = Vec::new();
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some(&index) = indices.get(k) else { break };
                        let r = generate_scene_files(
                            cfg,
                            sim,
                            plan,
                            index,
                            &mut planner,
                            &mut scratch,
                            &mut labeller,
                        );
                        if let Ok(rec) = &r {
                            grasps.fetch_add(rec.labelled, Ordering::Relaxed);
                        }
                        let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                        progress(d, grasps.load(Ordering::Relaxed));
                        mine.push(r);
                    }
                    mine
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().expect("generation worker panicked"))
            .collect()
    });
    let mut records = Vec::with_capacity(results.len());
    for r in results.drain(..) {
        records.push(r?);
    }
    records.sort_by_key(|r| r.index);
    let mut summary = GenSummary {
        scenes: records.len(),
        ..GenSummary::default()
    };
    for r in &records {
        summary.grasps += r.labelled;
        for (a, b) in summary.outcomes.iter_mut().zip(r.outcomes) {
            *a += b;
        }
        for (k, n) in &r.refusals {
            *summary.refusals.entry(k.clone()).or_insert(0) += n;
        }
        for (k, n) in &r.touches {
            *summary.touches.entry(k.clone()).or_insert(0) += n;
        }
        summary.angles.add(&r.angles);
    }
    let manifest = serde_json::json!({
        "format": FORMAT,
        "seed": plan.seed,
        "scenes": plan.scenes,
        "seed_range": [plan.seed, plan.seed.wrapping_add(plan.scenes as u64)],
        "shard": [plan.shard.index, plan.shard.count],
        "sim": sim,
        "crop": cfg.crop,
        "cell": cfg.cell,
        "tool": cfg.tool,
        "camera": cfg.camera,
        "infer": cfg.infer,
        "reach": cfg.reach,
        "robot_model": cfg.robot.model,
        "unlabelled": crate::label::UNLABELLED,
        "entries": records.into_iter().map(|r| r.entry).collect::<Vec<_>>(),
    });
    let path = plan.out.join(plan.shard.manifest_name());
    write_json(&path, &manifest)?;
    Ok(summary)
}

fn write_json(path: &Path, v: &Value) -> Result<(), String> {
    let mut text = serde_json::to_string_pretty(v).expect("JSON values serialise");
    text.push('\n');
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text).map_err(|e| format!("{}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))
}

/// Merge every shard manifest in `dir` into `dir/manifest.json`. Fails naming the problem
/// when shards disagree on parameters or some shard is missing.
pub fn merge(dir: &Path) -> Result<(usize, usize), String> {
    let mut shards: Vec<(usize, usize, Value)> = Vec::new();
    let rd = std::fs::read_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    for entry in rd {
        let entry = entry.map_err(|e| e.to_string())?;
        let name = entry.file_name().to_string_lossy().to_string();
        if !(name.starts_with("manifest-") && name.ends_with(".json")) {
            continue;
        }
        let text = std::fs::read_to_string(entry.path()).map_err(|e| format!("{name}: {e}"))?;
        let v: Value = serde_json::from_str(&text).map_err(|e| format!("{name}: not JSON: {e}"))?;
        if v["format"] != FORMAT {
            return Err(format!(
                "{name}: format = {}, expected {FORMAT:?}",
                v["format"]
            ));
        }
        let i = v["shard"][0]
            .as_u64()
            .ok_or(format!("{name}: no shard index"))? as usize;
        let k = v["shard"][1]
            .as_u64()
            .ok_or(format!("{name}: no shard count"))? as usize;
        shards.push((i, k, v));
    }
    if shards.is_empty() {
        return Err(format!(
            "{}: no manifest-*-of-*.json shard manifests",
            dir.display()
        ));
    }
    shards.sort_by_key(|s| s.0);
    let count = shards[0].1;
    let reference = &shards[0].2;
    for key in [
        "seed", "scenes", "sim", "crop", "cell", "tool", "camera", "infer", "reach",
    ] {
        for (i, _, v) in &shards {
            if v[key] != reference[key] {
                return Err(format!(
                    "shard {i}: {key} differs from shard {}'s: shards of one dataset must share every parameter",
                    shards[0].0
                ));
            }
        }
    }
    let present: Vec<usize> = shards
        .iter()
        .filter(|s| s.1 == count)
        .map(|s| s.0)
        .collect();
    if shards.iter().any(|s| s.1 != count) {
        return Err(format!(
            "shard manifests of different shard counts in {}",
            dir.display()
        ));
    }
    let missing: Vec<usize> = (0..count).filter(|i| !present.contains(i)).collect();
    if !missing.is_empty() {
        return Err(format!("missing shards {missing:?} of {count}"));
    }
    let mut entries: Vec<Value> = shards
        .iter()
        .flat_map(|s| s.2["entries"].as_array().cloned().unwrap_or_default())
        .collect();
    entries.sort_by_key(|e| e["index"].as_u64().unwrap_or(u64::MAX));
    let grasps: usize = entries
        .iter()
        .map(|e| e["labelled"].as_u64().unwrap_or(0) as usize)
        .sum();
    let mut merged = reference.clone();
    merged["shard"] = serde_json::json!([0, 1]);
    merged["merged_from"] = Value::from(count);
    let n = entries.len();
    merged["entries"] = Value::Array(entries);
    write_json(&dir.join("manifest.json"), &merged)?;
    Ok((n, grasps))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_scenes() {
        assert_eq!(Shard::parse("1/3").unwrap().scenes(7), vec![1, 4]);
        let all: Vec<usize> = (0..3)
            .flat_map(|i| Shard { index: i, count: 3 }.scenes(10))
            .collect();
        let mut sorted = all.clone();
        sorted.sort();
        assert_eq!(sorted, (0..10).collect::<Vec<_>>());
        for bad in ["3/3", "a/2", "1", "0/0"] {
            assert!(Shard::parse(bad).is_err(), "{bad}");
        }
    }
}
