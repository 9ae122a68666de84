//! Labelling one scene: candidate grasps and their simulated outcomes (thesis chapter 3.5).
//!
//! Candidates are the visible target surface on an 8 mm grid (the camera-frame x, y of each
//! target cell, binned at `grid_spacing_m`; the cell nearest each bin's centre stands for
//! it), plus the `seal_candidates` best cells of the analytic seal map (the pipeline's
//! scorer) at least one grid spacing apart. Each is checked for reachability with the reach
//! stage's planner, then executed in physics. The label map is -100 (unlabelled) except at
//! candidate cells, which hold the grasp score in [0, 1].
//!
//! GRASP-OPT's angle labels (`sim.angle_every` > 0): every `angle_every`-th candidate is
//! tried again with its approach turned by `sim.angle_tilt_deg` each way about the camera's
//! x axis (roll) and y axis (pitch) ([`dynamo_grasp::approach`]); the angle map holds, at
//! those cells, the best trial's score, roll and pitch (the normal wins ties), and -100
//! elsewhere. The label map keeps the normal approach's score, so a depth model trained on
//! the same dataset learns what it always did.

use crate::config::SimConfig;
use crate::episode::{command_of, grasp_at_cell, reachable, CellGrasp, Episode};
use crate::grasp::{execute, GraspResult, GraspRig, Outcome};
use dynamo_contract::{GRID, GRID_CELLS};
use dynamo_grasp::approach::{best_trial, tilted, trial_offsets};
use dynamo_grasp::normals::NormalMap;
use dynamo_grasp::planner::ReachPlanner;
use dynamo_grasp::seal::{seal_map, RimPlanes, SealParams};
use dynamo_rt_config::Config;
use serde::Serialize;
use std::collections::BTreeMap;

/// The value of unlabelled pixels (PyTorch's ignore index, as in the original dataset).
pub const UNLABELLED: f32 = -100.0;

/// Where a candidate came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CandidateSource {
    /// The 8 mm surface grid.
    Grid,
    /// The analytic seal scorer's best points.
    Seal,
}

/// One labelled grasp.
#[derive(Debug, Clone, Serialize)]
pub struct LabelledGrasp {
    /// Grid cell (row, col).
    pub cell: [u16; 2],
    /// Camera pixel (u, v) of the cell centre (what `dynamo sim show --point` takes).
    pub pixel: [f32; 2],
    /// Where it came from.
    pub source: CandidateSource,
    /// Analytic seal score at the cell.
    pub seal_score: f32,
    /// Base-frame grasp point, metres.
    pub point_m: [f32; 3],
    /// Base-frame approach.
    pub approach: [f32; 3],
    /// Camera-frame approach (minus the normal), what the roll and pitch offsets turn.
    pub approach_camera: [f32; 3],
    /// The simulated attempt.
    #[serde(flatten)]
    pub result: GraspResult,
    /// GRASP-OPT's tilted trials at this point (none unless `sim.angle_every` picked it).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub angle_trials: Vec<AngleTrial>,
}

/// One tilted attempt at a labelled point.
#[derive(Debug, Clone, Serialize)]
pub struct AngleTrial {
    /// Roll offset from the normal approach, radians (about the camera's x axis).
    pub roll_rad: f32,
    /// Pitch offset, radians (about the camera's y axis).
    pub pitch_rad: f32,
    /// How it ended.
    pub outcome: crate::grasp::Outcome,
    /// Its label score.
    pub score: f32,
}

/// Channels of the angle label map: the best trial's score, roll and pitch.
pub const ANGLE_LABEL_CHANNELS: usize = 3;

/// Scratch reused across scenes.
pub struct Labeller {
    rig: GraspRig,
    normals: NormalMap,
    planes: RimPlanes,
    seal: Vec<f32>,
    params: SealParams,
    normal_radius_m: f32,
}

impl Labeller {
    /// For the pipeline configuration's seal and normal settings.
    pub fn new(cfg: &Config) -> Self {
        Self {
            rig: GraspRig::from_config(cfg),
            normals: NormalMap::new(),
            planes: RimPlanes::new(),
            seal: vec![0.0; GRID_CELLS],
            params: SealParams::from_config(cfg),
            normal_radius_m: cfg.infer.normal_radius_m as f32,
        }
    }

    /// The candidate cells of an episode, deterministic order (grid first, then seal).
    pub fn candidates(
        &mut self,
        ep: &Episode,
        sim: &SimConfig,
    ) -> Vec<(usize, CandidateSource, f32)> {
        let t = &*ep.tensor;
        self.normals.compute(t, self.normal_radius_m);
        seal_map(
            t,
            &self.normals,
            Some(&mut self.planes),
            &self.params,
            &mut self.seal,
        );
        let g = sim.grid_spacing_m;
        // Bin -> (distance to the bin centre, cell).
        let mut bins: BTreeMap<(i32, i32), (f32, usize)> = BTreeMap::new();
        for cell in 0..GRID_CELLS {
            if t.valid[cell] == 0 || t.data[3 * GRID_CELLS + cell] < 0.5 {
                continue;
            }
            let [x, y, _] = t.point(cell);
            let key = ((x / g).floor() as i32, (y / g).floor() as i32);
            let (cx, cy) = ((key.0 as f32 + 0.5) * g, (key.1 as f32 + 0.5) * g);
            let d = (x - cx).hypot(y - cy);
            let e = bins.entry(key).or_insert((f32::INFINITY, cell));
            if d < e.0 {
                *e = (d, cell);
            }
        }
        let mut grid: Vec<usize> = bins.values().map(|&(_, c)| c).collect();
        let budget = sim
            .max_candidates
            .saturating_sub(sim.seal_candidates)
            .max(1);
        if grid.len() > budget {
            let stride = grid.len() as f64 / budget as f64;
            grid = (0..budget)
                .map(|k| grid[(k as f64 * stride) as usize])
                .collect();
        }
        let mut out: Vec<(usize, CandidateSource, f32)> = grid
            .iter()
            .map(|&c| (c, CandidateSource::Grid, self.seal[c]))
            .collect();
        // Seal's best cells, at least a grid spacing from each other and from grid cells.
        let mut order: Vec<usize> = (0..GRID_CELLS).filter(|&c| self.seal[c] > 0.0).collect();
        order.sort_by(|&a, &b| self.seal[b].total_cmp(&self.seal[a]).then(a.cmp(&b)));
        let mut chosen: Vec<usize> = Vec::new();
        for c in order {
            if chosen.len() >= sim.seal_candidates {
                break;
            }
            let p = t.point(c);
            let far = chosen.iter().all(|&o| {
                let q = t.point(o);
                (p[0] - q[0]).hypot(p[1] - q[1]) >= g
            });
            if far && !grid.contains(&c) {
                chosen.push(c);
            }
        }
        out.extend(
            chosen
                .iter()
                .map(|&c| (c, CandidateSource::Seal, self.seal[c])),
        );
        out
    }

    /// Label an episode: every candidate executed; returns the grasps, the label map and,
    /// with `sim.angle_every` > 0, the angle label map ([`ANGLE_LABEL_CHANNELS`] x 256 x 256).
    pub fn label(
        &mut self,
        ep: &Episode,
        sim: &SimConfig,
        planner: &mut ReachPlanner,
    ) -> (Vec<LabelledGrasp>, Vec<f32>, Option<Vec<f32>>) {
        let cands = self.candidates(ep, sim);
        let mut labels = vec![UNLABELLED; GRID_CELLS];
        let mut angles =
            (sim.angle_every > 0).then(|| vec![UNLABELLED; ANGLE_LABEL_CHANNELS * GRID_CELLS]);
        let mut grasps = Vec::with_capacity(cands.len());
        let target = ep.frame.target_id as u8;
        for (k, (cell, source, seal_score)) in cands.into_iter().enumerate() {
            let Some(g) = grasp_at_cell(ep, cell, self.normal_radius_m, seal_score) else {
                continue;
            };
            let result = attempt(
                ep,
                &g,
                sim,
                &self.rig,
                planner,
                target,
                attempt_seed(ep.scene_seed, cell as u64),
                false,
            );
            labels[cell] = result.score;
            let mut angle_trials = Vec::new();
            if let Some(map) = angles.as_mut().filter(|_| k % sim.angle_every == 0) {
                angle_trials = self.angle_trials(ep, &g, sim, planner, target);
                let scores: Vec<f32> = std::iter::once(result.score)
                    .chain(angle_trials.iter().map(|a| a.score))
                    .collect();
                let best = best_trial(&scores).expect("the normal trial is there");
                let (roll, pitch) = match best {
                    0 => (0.0, 0.0),
                    i => (angle_trials[i - 1].roll_rad, angle_trials[i - 1].pitch_rad),
                };
                map[cell] = scores[best];
                map[GRID_CELLS + cell] = roll;
                map[2 * GRID_CELLS + cell] = pitch;
            }
            grasps.push(LabelledGrasp {
                cell: [(cell / GRID) as u16, (cell % GRID) as u16],
                pixel: [g.candidate.pixel_u, g.candidate.pixel_v],
                source,
                seal_score,
                point_m: g.command.point_m.to_array(),
                approach: g.command.approach.to_array(),
                approach_camera: g.candidate.approach,
                result,
                angle_trials,
            });
        }
        (grasps, labels, angles)
    }

    /// The tilted trials at one point (the normal's own attempt is the label's), each with
    /// its own noise seed.
    fn angle_trials(
        &self,
        ep: &Episode,
        g: &CellGrasp,
        sim: &SimConfig,
        planner: &mut ReachPlanner,
        target: u8,
    ) -> Vec<AngleTrial> {
        trial_offsets(sim.angle_tilt_deg.to_radians())
            .iter()
            .enumerate()
            .skip(1)
            .map(|(j, &(roll_rad, pitch_rad))| {
                let mut candidate = g.candidate;
                candidate.approach = tilted(g.candidate.approach, roll_rad, pitch_rad);
                let trial = CellGrasp {
                    cell: g.cell,
                    candidate,
                    command: command_of(ep, &candidate),
                };
                let seed = attempt_seed(ep.scene_seed, g.cell as u64 + ((j as u64) << 20));
                let r = attempt(ep, &trial, sim, &self.rig, planner, target, seed, false);
                AngleTrial {
                    roll_rad,
                    pitch_rad,
                    outcome: r.outcome,
                    score: r.score,
                }
            })
            .collect()
    }
}

/// The noise seed of an attempt on a scene: labels use the cell index as `k`, so `sim show`
/// replays a labelled attempt exactly; the evaluation uses `1_000_000 + attempt`.
pub fn attempt_seed(scene_seed: u64, k: u64) -> u64 {
    scene_seed
        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(k.wrapping_mul(0xbf58_476d_1ce4_e5b9))
        ^ 0x0067_7261_7370
}

/// Reachability, then physics.
#[allow(clippy::too_many_arguments)]
pub fn attempt(
    ep: &Episode,
    g: &CellGrasp,
    sim: &SimConfig,
    rig: &GraspRig,
    planner: &mut ReachPlanner,
    target: u8,
    seed: u64,
    trace: bool,
) -> GraspResult {
    if let Err((outcome, refusal)) = reachable(planner, ep, &g.candidate) {
        return GraspResult::from_refusal(outcome, refusal);
    }
    execute(&ep.settled, target, &g.command, sim, rig, seed, trace)
}

/// Reach refusals of a set of grasps by reason (`collision tool_body/floor`, `joint_limit`, ...).
pub fn refusal_counts<'a>(results: impl Iterator<Item = &'a GraspResult>) -> BTreeMap<String, u64> {
    let mut n = BTreeMap::new();
    for r in results {
        if let Some(refusal) = &r.reach_refusal {
            *n.entry(refusal.label()).or_insert(0) += 1;
        }
    }
    n
}

/// What the tool touched first in the approach sweeps that ended an attempt, by outcome,
/// part and wall or object (`collision tool_body/side_+y`, `missed_target tool_rod/object`).
pub fn touch_counts<'a>(results: impl Iterator<Item = &'a GraspResult>) -> BTreeMap<String, u64> {
    let mut n = BTreeMap::new();
    for r in results {
        if let Some(t) = &r.first_touch {
            *n.entry(format!("{} {}", r.outcome.name(), t.label()))
                .or_insert(0) += 1;
        }
    }
    n
}

/// `key count, ...`, the largest count first (ties by key), for summaries.
pub fn counts_line(counts: &BTreeMap<String, u64>) -> String {
    let mut v: Vec<(&String, &u64)> = counts.iter().collect();
    v.sort_by(|a, b| b.1.cmp(a.1).then(a.0.cmp(b.0)));
    let line: Vec<String> = v.iter().map(|(k, n)| format!("{k} {n}")).collect();
    line.join(", ")
}

/// Outcome counts of a set of grasps, in [`Outcome::ALL`] order.
pub fn outcome_counts<'a>(results: impl Iterator<Item = &'a GraspResult>) -> [u64; 8] {
    let mut n = [0u64; 8];
    for r in results {
        let i = Outcome::ALL
            .iter()
            .position(|&o| o == r.outcome)
            .expect("listed");
        n[i] += 1;
    }
    n
}
