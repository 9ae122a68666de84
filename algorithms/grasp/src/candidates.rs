//! Candidate geometry: ranked picks ([`crate::selection`]) become grasp candidates. For each
//! pick, in rank order: p = the cell's point (or the nearest valid target cell, when the pick
//! falls on a hole), v = minus the surface normal fitted over the normal radius
//! ([`crate::normals`]), and the seal score S_deform at p ([`crate::seal`]); picks without a
//! surface or normal and candidates below `min_seal_score` are dropped, order kept. With a
//! GRASP-OPT model's roll and pitch maps and `cluster.approach = "predicted"`, v is minus
//! the normal turned by the predicted angles where they are confident ([`crate::approach`]),
//! and S_deform is measured along that v; each turned candidate is repeated with the normal
//! approach after all others (while there is room), so the reach stage falls back to
//! DYNAMO-GRASP's approach where a turned one cannot be executed.
//!
//! With `cluster.seal_filter_min` on, a learned model's map first loses the cells whose
//! analytic seal quality is below it (the thesis' DexNet filter at execution; `SealFilter`
//! scores only the cells the selection can use).

use crate::approach::{predicted_approach, AngleLimits};
use crate::normals::{normal_at, NormalMap};
use crate::scorer::scorer_code;
use crate::seal::{
    seal_quality, seal_score, seal_score_along, target_centroid, RimPlanes, SealParams,
};
use crate::selection::{selection_for, RankedPick, Selector};
use dynamo_contract::{CropTensor, GraspCandidate, GRID, GRID_CELLS};
use dynamo_rt_config::{
    ApproachSource, ClusterConfig, InferConfig, Scorer as ScorerKind, ToolConfig,
};

/// How far (cells) to look for a valid target cell when a candidate falls on a hole.
const HOLE_SEARCH_CELLS: i32 = 6;

fn is_target_surface(t: &CropTensor, cell: usize) -> bool {
    t.valid[cell] != 0 && t.data[3 * GRID_CELLS + cell] > 0.5
}

/// The nearest valid target cell to (row, col) within a few cells (ring search).
pub fn nearest_surface_cell(t: &CropTensor, row: usize, col: usize) -> Option<(usize, usize)> {
    if is_target_surface(t, row * GRID + col) {
        return Some((row, col));
    }
    let mut best: Option<(i32, usize, usize)> = None;
    for dr in -HOLE_SEARCH_CELLS..=HOLE_SEARCH_CELLS {
        for dc in -HOLE_SEARCH_CELLS..=HOLE_SEARCH_CELLS {
            let (r, c) = (row as i32 + dr, col as i32 + dc);
            if r < 0 || c < 0 || r >= GRID as i32 || c >= GRID as i32 {
                continue;
            }
            let d = dr * dr + dc * dc;
            if is_target_surface(t, r as usize * GRID + c as usize)
                && best.is_none_or(|(bd, _, _)| d < bd)
            {
                best = Some((d, r as usize, c as usize));
            }
        }
    }
    best.map(|(_, r, c)| (r, c))
}

/// A GRASP-OPT model's roll and pitch maps (radians, [`GRID_CELLS`] each) and when to trust
/// them.
#[derive(Clone, Copy)]
pub struct AngleMaps<'a> {
    /// Roll offsets from the normal approach.
    pub roll: &'a [f32],
    /// Pitch offsets from the normal approach.
    pub pitch: &'a [f32],
    /// Confidence limits.
    pub limits: AngleLimits,
}

/// Turn ranked picks into candidates (p, v, seal score), dropping those without a surface or
/// normal and those below the seal threshold; v from `angles` where given and confident (and
/// its seal score passes), else minus the normal, and the turned candidates once more with
/// the normal at the end. Returns the number written.
pub fn candidates_from_picks(
    t: &CropTensor,
    picks: &[RankedPick],
    cfg: &ClusterConfig,
    seal: &SealParams,
    normal_radius_m: f32,
    angles: Option<&AngleMaps>,
    out: &mut [GraspCandidate],
) -> usize {
    let mut n = 0;
    let limit = cfg.max_candidates.min(out.len());
    // Which of out[..64] carry a turned approach (the candidate edge holds 16).
    let mut turned_mask = 0u64;
    for pick in picks {
        if n >= limit {
            break;
        }
        let Some((r, c)) = nearest_surface_cell(t, pick.row, pick.col) else {
            continue;
        };
        let Some(normal) = normal_at(t, r, c, normal_radius_m) else {
            continue;
        };
        let p = t.point(r * GRID + c);
        let normal_approach = [-normal[0], -normal[1], -normal[2]];
        let turned = angles.and_then(|a| {
            predicted_approach(t, a.roll, a.pitch, r, c, normal_approach, &a.limits).ok()
        });
        let along = turned
            .map(|v| (v, seal_score_along(t, p, v, seal)))
            .filter(|&(_, s)| s >= cfg.min_seal_score);
        let (approach, s) =
            along.unwrap_or_else(|| (normal_approach, seal_score(t, p, normal, seal)));
        if s < cfg.min_seal_score {
            continue;
        }
        if along.is_some() && n < 64 {
            turned_mask |= 1 << n;
        }
        let (u, v) = t.grid_to_pixel.pixel(r as f32, c as f32);
        out[n] = GraspCandidate {
            pixel_u: u,
            pixel_v: v,
            cell_row: r as f32,
            cell_col: c as f32,
            point_m: p,
            approach,
            score: pick.score,
            seal_score: s,
            cluster_size: pick.size,
            reserved: 0,
        };
        n += 1;
    }
    let turned_count = n;
    for i in 0..turned_count {
        if n >= limit {
            break;
        }
        if turned_mask & (1 << i) == 0 {
            continue;
        }
        let mut c = out[i];
        let (r, col) = (c.cell_row as usize, c.cell_col as usize);
        let Some(normal) = normal_at(t, r, col, normal_radius_m) else {
            continue;
        };
        let s = seal_score(t, c.point_m, normal, seal);
        if s < cfg.min_seal_score {
            continue;
        }
        c.approach = [-normal[0], -normal[1], -normal[2]];
        c.seal_score = s;
        out[n] = c;
        n += 1;
    }
    n
}

/// The selection step of a decision: an affordance map and the tensor it was computed from
/// in, ranked candidates out ([`Selector`] then [`candidates_from_picks`]), preallocated.
pub struct CandidateStep {
    selector: Selector,
    cfg: ClusterConfig,
    seal: SealParams,
    normal_radius_m: f32,
    seal_filter: Option<SealFilter>,
}

/// Most cells below the DBSCAN threshold the seal filter scores, best first, looking for the
/// one the selection falls back to when no cell at or above the threshold seals: a bound on
/// the cluster stage's time (each costs one S_deform, about 1 us).
pub const SEAL_FILTER_FALLBACK_CELLS: usize = 2048;

/// `cluster.seal_filter_min`: a learned model's map without the cells whose analytic seal
/// quality (the `seal` scorer's value, [`seal_quality`], without its limit on the angle to
/// the optical axis) is below the threshold, scored lazily.
///
/// The limit is gqcnn's suction sampler check, which the original authors' copy has
/// commented out; kept, it would drop every pick on a face turned more than
/// `infer.max_approach_angle_deg` from the camera, which the model ranks on the push's
/// outcome (docs/results/seal-filter/).
///
/// The selection only ever uses the cells at or above `cluster.threshold` (the DBSCAN
/// input) or, when none of those survives, the best surviving cell; so only those are
/// scored, which gives the selection of the fully filtered map at a fraction of the seal
/// map's cost. Buffers are allocated at start-up when the filter is on.
struct SealFilter {
    min_quality: f32,
    /// The seal scorer's parameters, any approach towards the camera allowed.
    seal: SealParams,
    normals: NormalMap,
    /// The rim fits shared by neighbouring cells' cups.
    planes: RimPlanes,
    filtered: Vec<f32>,
    /// Target cells below the threshold, sorted best first for the fallback.
    below: Vec<u32>,
}

impl SealFilter {
    fn new(min_quality: f32, seal: SealParams) -> Self {
        Self {
            min_quality,
            seal: SealParams {
                min_cos_optical: 0.0,
                ..seal
            },
            normals: NormalMap::new(),
            planes: RimPlanes::new(),
            filtered: vec![0.0; GRID_CELLS],
            below: Vec::with_capacity(GRID_CELLS),
        }
    }

    /// The map `map` (target cells of `t`) with the cells that fail the filter set to 0.
    fn apply(
        &mut self,
        t: &CropTensor,
        map: &[f32],
        threshold: f32,
        normal_radius_m: f32,
    ) -> &[f32] {
        self.normals.compute_tables(t);
        let com = target_centroid(&self.normals);
        let (normals, planes, seal, min_quality) = (
            &self.normals,
            &mut self.planes,
            &self.seal,
            self.min_quality,
        );
        let mut passes = |cell: usize| {
            normals
                .fit_normal(t, cell, normal_radius_m)
                .is_some_and(|n| {
                    seal_quality(t, normals, Some(&mut *planes), cell, n, com, seal) >= min_quality
                })
        };
        self.filtered.fill(0.0);
        self.below.clear();
        let mut any_above = false;
        for (cell, &score) in map.iter().enumerate().take(GRID_CELLS) {
            if score <= 0.0 || !is_target_surface(t, cell) {
                continue;
            }
            if score >= threshold {
                if passes(cell) {
                    self.filtered[cell] = score;
                    any_above = true;
                }
            } else {
                self.below.push(cell as u32);
            }
        }
        if !any_above {
            // Best first, ties in row-major order (the selection's argmax rule); only the
            // best SEAL_FILTER_FALLBACK_CELLS are scored, so only they are sorted (the rest
            // set apart in O(n), in place).
            let best_first =
                |&a: &u32, &b: &u32| map[b as usize].total_cmp(&map[a as usize]).then(a.cmp(&b));
            if self.below.len() > SEAL_FILTER_FALLBACK_CELLS {
                self.below
                    .select_nth_unstable_by(SEAL_FILTER_FALLBACK_CELLS - 1, best_first);
                self.below.truncate(SEAL_FILTER_FALLBACK_CELLS);
            }
            self.below.sort_unstable_by(best_first);
            if let Some(&cell) = self.below.iter().find(|&&cell| passes(cell as usize)) {
                self.filtered[cell as usize] = map[cell as usize];
            }
        }
        &self.filtered
    }
}

impl CandidateStep {
    /// Preallocate the selector; the seal model and normal radius are the scorer's.
    pub fn new(cfg: &ClusterConfig, infer: &InferConfig, tool: &ToolConfig) -> Self {
        Self {
            selector: Selector::new(cfg),
            cfg: cfg.clone(),
            seal: SealParams::new(infer, tool),
            normal_radius_m: infer.normal_radius_m as f32,
            seal_filter: (cfg.seal_filter_min > 0.0)
                .then(|| SealFilter::new(cfg.seal_filter_min, SealParams::new(infer, tool))),
        }
    }

    /// At most this many candidates per decision (`cluster.max_candidates`).
    pub fn max_candidates(&self) -> usize {
        self.cfg.max_candidates
    }

    /// Rank the affordance map (the first of `map_count` maps in `maps`) of scorer `scorer`
    /// ([`crate::scorer::scorer_code`]) over tensor `t` and write at most
    /// `min(max_candidates, out.len())` candidates; returns how many. Three maps carry roll
    /// and pitch (GRASP-OPT), used per `cluster.approach`.
    pub fn run(
        &mut self,
        t: &CropTensor,
        scorer: u32,
        maps: &[f32],
        map_count: u32,
        out: &mut [GraspCandidate],
    ) -> usize {
        let mut map = &maps[..GRID_CELLS];
        if let Some(filter) = self.seal_filter.as_mut() {
            if scorer == scorer_code(ScorerKind::Model) {
                map = filter.apply(t, map, self.cfg.threshold, self.normal_radius_m);
            }
        }
        let picks = self
            .selector
            .rank_with(selection_for(&self.cfg, scorer), map, t.channel(3));
        let angles = (map_count >= 3
            && maps.len() >= 3 * GRID_CELLS
            && self.cfg.approach == ApproachSource::Predicted)
            .then(|| AngleMaps {
                roll: &maps[GRID_CELLS..2 * GRID_CELLS],
                pitch: &maps[2 * GRID_CELLS..3 * GRID_CELLS],
                limits: AngleLimits {
                    spread_max_rad: self.cfg.angle_spread_max_deg.to_radians(),
                    max_tilt_rad: self.cfg.max_approach_tilt_deg.to_radians(),
                },
            });
        candidates_from_picks(
            t,
            picks,
            &self.cfg,
            &self.seal,
            self.normal_radius_m,
            angles.as_ref(),
            out,
        )
    }
}
