//! Selection: the affordance map becomes ranked grasp candidates, exactly as the original
//! DYNAMO-GRASP post-processing does (FACTS.md section 1, `dynamo_grasp_policy.py`):
//!
//! 1. multiply the map by the target mask;
//! 2. if its maximum is below `argmax_below` (0.7): the argmax cell (first in row-major order)
//!    is the only candidate;
//! 3. else DBSCAN (eps 1.5 px, min_samples 5, [`crate::dbscan`]) over the cells scoring at least
//!    `threshold` (0.9); noise is ignored; clusters are ranked by mean score (ties: the earlier
//!    cluster), and each cluster's grasp cell is its mean coordinate, truncated to integers as
//!    the original's `astype(np.int16)` does;
//! 4. if DBSCAN finds no cluster: the mean coordinate of all cells holding the maximum (the
//!    original's fallback);
//! 5. ([`crate::candidates`]) for each pick: p = the cell's point (or the nearest valid target cell, when the
//!    mean falls on a hole), v = minus the surface normal fitted over the normal radius, and
//!    the seal score S_deform at p; candidates below `min_seal_score` are dropped, order kept.
//!
//! A map whose maximum is 0 on the target yields no candidate (the original would return an
//! arbitrary pixel).
//!
//! The `seal` scorer's maps (the DexNet 3.0 stand-in) are ranked as DexNet 3.0's policy ranks
//! its grasps instead (`cluster.seal_selection = "best-first"`, the default): every target
//! cell by score, best first, skipping cells within `best_first_separation_cells` of one
//! already taken. The DBSCAN rule is DYNAMO-GRASP's post-processing of its own map; applied
//! to a seal map, whose flat faces score ~1 everywhere, it yields one candidate per face.

use crate::dbscan::GridDbscan;
use crate::scorer::scorer_code;
use dynamo_contract::{GRID, GRID_CELLS};
use dynamo_rt_config::{ClusterConfig, Scorer as ScorerKind, Selection};

/// Most picks the best-first ranking returns (the candidates edge holds 16; the evaluation
/// ranks 32 before its reach filter).
pub const BEST_FIRST_PICKS: usize = 64;

/// The selection a map of the scorer with wire code `scorer`
/// ([`dynamo_contract::AffordanceMaps::scorer`]) gets: `cluster.seal_selection` for the seal scorer, the DYNAMO-GRASP clusters otherwise.
pub fn selection_for(cfg: &ClusterConfig, scorer: u32) -> Selection {
    if scorer == scorer_code(ScorerKind::Seal) {
        cfg.seal_selection
    } else {
        Selection::Clusters
    }
}

/// One ranked cluster before geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RankedPick {
    /// Grasp cell row.
    pub row: usize,
    /// Grasp cell column.
    pub col: usize,
    /// Mean score (or the max value).
    pub score: f32,
    /// Cells in the cluster.
    pub size: u32,
    /// Cluster label (DBSCAN order); breaks ties in the ranking.
    pub label: u32,
}

/// A cell of the map on the target: map x mask, 0 where that is not finite.
#[inline]
fn masked_cell(map: f32, mask: f32) -> f32 {
    let v = map * mask;
    if v.is_finite() {
        v
    } else {
        0.0
    }
}

/// One row of [`masked_cell`]s into `out`; returns the row's maximum. 16 running maxima, one
/// per lane, so that the loop vectorises (a single running maximum is a serial dependency the
/// compiler may not reorder).
fn masked_row(map: &[f32], mask: &[f32], out: &mut [f32; GRID]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 16];
    for (o, (a, b)) in out
        .chunks_exact_mut(16)
        .zip(map.chunks_exact(16).zip(mask.chunks_exact(16)))
    {
        for j in 0..16 {
            let v = masked_cell(a[j], b[j]);
            o[j] = v;
            lanes[j] = lanes[j].max(v);
        }
    }
    lanes.iter().fold(f32::NEG_INFINITY, |x, &y| x.max(y))
}

/// The post-processing with its preallocated buffers.
pub struct Selector {
    cfg: ClusterConfig,
    dbscan: GridDbscan,
    /// One row of the masked map (the pass works a row at a time in L1, writing nothing
    /// the size of the grid).
    row: [f32; GRID],
    selected: Vec<u32>,
    sums: Vec<(f64, f64, f64, u32)>,
    order: Vec<(f32, u32)>,
    picks: Vec<RankedPick>,
}

impl Selector {
    /// Preallocate.
    pub fn new(cfg: &ClusterConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            dbscan: GridDbscan::new(cfg.eps_px, cfg.min_samples),
            row: [0.0; GRID],
            selected: Vec::with_capacity(GRID_CELLS),
            sums: Vec::with_capacity(GRID_CELLS),
            order: Vec::with_capacity(GRID_CELLS),
            picks: Vec::with_capacity(GRID_CELLS),
        }
    }

    /// Rank with `selection` ([`Selector::rank`] or [`Selector::rank_best_first`]).
    pub fn rank_with(&mut self, selection: Selection, map: &[f32], mask: &[f32]) -> &[RankedPick] {
        match selection {
            Selection::Clusters => self.rank(map, mask),
            Selection::BestFirst => self.rank_best_first(map, mask),
        }
    }

    /// Rank target cells by score, best first (ties: row-major order), each at least
    /// `best_first_separation_cells` from every better cell taken; at most
    /// [`BEST_FIRST_PICKS`]. Cells scoring 0 are never taken.
    pub fn rank_best_first(&mut self, map: &[f32], mask: &[f32]) -> &[RankedPick] {
        self.picks.clear();
        self.order.clear();
        self.dbscan.clear();
        for i in 0..GRID_CELLS {
            let v = map[i] * mask[i];
            if v.is_finite() && v > 0.0 {
                self.order.push((v, i as u32));
            }
        }
        self.order
            .sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let sep2 = self.cfg.best_first_separation_cells.powi(2);
        for &(v, i) in &self.order {
            if self.picks.len() >= BEST_FIRST_PICKS {
                break;
            }
            let (row, col) = (i as usize / GRID, i as usize % GRID);
            let far = self.picks.iter().all(|p| {
                let (dr, dc) = (p.row as f32 - row as f32, p.col as f32 - col as f32);
                dr * dr + dc * dc >= sep2
            });
            if far {
                let label = self.picks.len() as u32;
                self.picks.push(RankedPick {
                    row,
                    col,
                    score: v,
                    size: 1,
                    label,
                });
            }
        }
        &self.picks
    }

    /// DBSCAN labels of the last run (per cell; see [`crate::dbscan`] for the codes).
    pub fn labels(&self) -> &[i32] {
        &self.dbscan.labels
    }

    /// Rank grasp cells for a map and a mask (both 256x256, row-major). Returns the picks,
    /// best first (all clusters, not yet truncated to `max_candidates`).
    pub fn rank(&mut self, map: &[f32], mask: &[f32]) -> &[RankedPick] {
        self.picks.clear();
        self.dbscan.clear();
        self.selected.clear();
        // One pass, a row at a time: the masked row (vectorised, into a row buffer), its
        // maximum, and only in a row that reaches the threshold the cells that do (ascending,
        // as DBSCAN wants them). Reads the map and the mask once, writes nothing grid-sized.
        let threshold = self.cfg.threshold;
        let mut max = f32::NEG_INFINITY;
        let mut max_row = 0;
        for (r, (m, k)) in map
            .chunks_exact(GRID)
            .zip(mask.chunks_exact(GRID))
            .enumerate()
        {
            let row_max = masked_row(m, k, &mut self.row);
            if row_max > max {
                (max, max_row) = (row_max, r);
            }
            if row_max >= threshold {
                let base = (r * GRID) as u32;
                self.selected.extend(
                    self.row
                        .iter()
                        .enumerate()
                        .filter(|(_, &v)| v >= threshold)
                        .map(|(c, _)| base + c as u32),
                );
            }
        }
        // NaN-safe: a map that is nowhere positive on the target has no candidate.
        if max.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            return &self.picks;
        }
        if max < self.cfg.argmax_below {
            // The first cell holding the maximum, row-major: in the first row that has it.
            let cells = max_row * GRID..(max_row + 1) * GRID;
            masked_row(&map[cells.clone()], &mask[cells], &mut self.row);
            let i = max_row * GRID + self.row.iter().position(|&v| v == max).expect("max exists");
            self.picks.push(RankedPick {
                row: i / GRID,
                col: i % GRID,
                score: max,
                size: 1,
                label: 0,
            });
            return &self.picks;
        }
        let n = self.dbscan.run_cells(&self.selected);
        self.sums.clear();
        self.sums.resize(n, (0.0, 0.0, 0.0, 0));
        for &cell in &self.selected {
            let i = cell as usize;
            let l = self.dbscan.labels[i];
            if l >= 0 {
                let s = &mut self.sums[l as usize];
                s.0 += (i / GRID) as f64;
                s.1 += (i % GRID) as f64;
                s.2 += masked_cell(map[i], mask[i]) as f64;
                s.3 += 1;
            }
        }
        for (label, s) in self.sums.iter().enumerate() {
            let k = s.3 as f64;
            self.picks.push(RankedPick {
                row: (s.0 / k) as usize,
                col: (s.1 / k) as usize,
                score: (s.2 / k) as f32,
                size: s.3,
                label: label as u32,
            });
        }
        // Equal means keep cluster order (the original's strict '>' keeps the first); the
        // unstable sort with the label as tie-break needs no scratch allocation.
        self.picks
            .sort_unstable_by(|a, b| b.score.total_cmp(&a.score).then(a.label.cmp(&b.label)));
        if self.picks.is_empty() {
            let (mut sr, mut sc, mut k) = (0f64, 0f64, 0u32);
            for (i, v) in map
                .iter()
                .zip(mask)
                .map(|(&a, &b)| masked_cell(a, b))
                .enumerate()
            {
                if v == max {
                    sr += (i / GRID) as f64;
                    sc += (i % GRID) as f64;
                    k += 1;
                }
            }
            self.picks.push(RankedPick {
                row: (sr / k as f64) as usize,
                col: (sc / k as f64) as usize,
                score: max,
                size: k,
                label: 0,
            });
        }
        &self.picks
    }
}
