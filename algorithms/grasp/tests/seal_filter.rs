//! `cluster.seal_filter_min`: the thesis (3.4) filters a learned model's grasp points by
//! DexNet's seal and wrench quality at execution. The candidate step removes every cell whose
//! analytic seal quality (the `seal` scorer's map) is below the threshold before selection,
//! for the model's maps only.

use dynamo_contract::{CropTensor, GraspCandidate, GRID, GRID_CELLS, MAX_MAPS};
use dynamo_grasp::candidates::CandidateStep;
use dynamo_grasp::normals::NormalMap;
use dynamo_grasp::scorer::scorer_code;
use dynamo_grasp::seal::{seal_map, SealParams};
use dynamo_grasp::synthetic::surface_tensor;
use dynamo_rt_config::{Config, Scorer};

/// Focal length (px) of a camera whose grid cells (one pixel each) are 1.17 mm at 0.5 m.
const FX: f32 = 426.7;

/// A face 0.5 m away, all of it target, with a 40 mm step down the line col = 192: a cup
/// centred on the step cannot seal, one on the flat left half can.
fn stepped_face() -> Box<CropTensor> {
    surface_tensor(FX, |dx, _| Some(if dx < 64.0 / FX { 0.5 } else { 0.54 }))
}

/// Two round blobs of radius 6 cells: 0.98 centred on the step at (128, 192), 0.93 on the
/// flat half at (128, 64); 0.1 elsewhere.
fn two_blobs() -> Vec<f32> {
    let mut m = vec![0.0f32; MAX_MAPS * GRID_CELLS];
    for (cell, v) in m.iter_mut().take(GRID_CELLS).enumerate() {
        let (r, c) = ((cell / GRID) as f32, (cell % GRID) as f32);
        let within = |cr: f32, cc: f32| (r - cr).powi(2) + (c - cc).powi(2) <= 36.0;
        *v = if within(128.0, 192.0) {
            0.98
        } else if within(128.0, 64.0) {
            0.93
        } else {
            0.1
        };
    }
    m
}

fn first_candidate(cfg: &Config, scorer: Scorer, t: &CropTensor, maps: &[f32]) -> GraspCandidate {
    let mut step = CandidateStep::new(&cfg.cluster, &cfg.infer, &cfg.tool);
    let mut out = [GraspCandidate::default(); 4];
    let n = step.run(t, scorer_code(scorer), maps, 1, &mut out);
    assert!(n >= 1, "the blobs give a candidate");
    out[0]
}

/// The seal quality the filter judges by: the seal scorer's map without its optical-axis
/// limit (`any_angle`) or with it.
fn quality_map(cfg: &Config, t: &CropTensor, any_angle: bool) -> Vec<f32> {
    let mut normals = NormalMap::new();
    normals.compute(t, cfg.infer.normal_radius_m as f32);
    let mut params = SealParams::new(&cfg.infer, &cfg.tool);
    if any_angle {
        params.min_cos_optical = 0.0;
    }
    let mut map = vec![0.0f32; GRID_CELLS];
    // Every fit afresh: the reference the filter's memoised fits must match.
    seal_map(t, &normals, None, &params, &mut map);
    map
}

/// [`quality_map`]'s value at (row, col), without the optical-axis limit.
fn seal_quality(cfg: &Config, t: &CropTensor, row: usize, col: usize) -> f32 {
    quality_map(cfg, t, true)[row * GRID + col]
}

#[test]
fn the_filter_moves_the_pick_off_a_face_that_cannot_seal() {
    let t = stepped_face();
    let maps = two_blobs();
    let mut cfg = Config::default();
    let (on_step, on_flat) = (
        seal_quality(&cfg, &t, 128, 192),
        seal_quality(&cfg, &t, 128, 64),
    );
    // The flat half's quality is S_deform ~1 times the wrench resistance of a pick 75 mm off
    // the face's centre.
    assert!(
        on_step < 0.1 && on_flat > 0.3,
        "seal quality: step {on_step}, flat {on_flat}"
    );

    // Off (the default): the better-scoring blob on the step wins.
    assert_eq!(cfg.cluster.seal_filter_min, 0.0);
    let off = first_candidate(&cfg, Scorer::Model, &t, &maps);
    assert!(
        (off.cell_col - 192.0).abs() <= 1.0,
        "unfiltered pick at col {}",
        off.cell_col
    );

    // On: the step's cells are gone; the flat blob is the pick.
    cfg.cluster.seal_filter_min = 0.1;
    let on = first_candidate(&cfg, Scorer::Model, &t, &maps);
    assert!(
        (on.cell_col - 64.0).abs() <= 1.0,
        "filtered pick at col {}",
        on.cell_col
    );
    assert!(
        (on.score - 0.93).abs() < 1e-6,
        "the pick keeps the model's score, got {}",
        on.score
    );
}

#[test]
fn the_filter_leaves_the_baselines_maps_alone() {
    // The centroid baseline's one-cell map on the step is its pick with the filter on too.
    let t = stepped_face();
    let mut maps = vec![0.0f32; MAX_MAPS * GRID_CELLS];
    maps[128 * GRID + 192] = 1.0;
    let mut cfg = Config::default();
    cfg.cluster.seal_filter_min = 0.5;
    let c = first_candidate(&cfg, Scorer::Centroid, &t, &maps);
    assert_eq!((c.cell_row, c.cell_col), (128.0, 192.0));
}

#[test]
fn a_threshold_outside_0_1_fails_at_start_up() {
    let mut cfg = Config::default();
    cfg.cluster.seal_filter_min = 1.5;
    let err = cfg.validate().expect_err("1.5 is refused").to_string();
    assert!(
        err.contains("cluster.seal_filter_min") && err.contains("1.5"),
        "{err}"
    );
}

/// Every candidate of a step, as (row, col, score).
fn all_candidates(cfg: &Config, t: &CropTensor, maps: &[f32]) -> Vec<(f32, f32, f32)> {
    let mut step = CandidateStep::new(&cfg.cluster, &cfg.infer, &cfg.tool);
    let mut out = [GraspCandidate::default(); 16];
    let n = step.run(t, scorer_code(Scorer::Model), maps, 1, &mut out);
    out[..n]
        .iter()
        .map(|c| (c.cell_row, c.cell_col, c.score))
        .collect()
}

#[test]
fn scoring_only_the_cells_the_selection_uses_equals_filtering_the_whole_map() {
    // The filter scores the seal lazily; the selection must be that of the map with every
    // failing cell zeroed, which the seal scorer's full map gives here.
    let t = stepped_face();
    let mut cfg = Config::default();
    cfg.cluster.max_candidates = 16;
    let quality = quality_map(&cfg, &t, true);
    // Maps: blobs on and off the step (clusters), and a cone below the DBSCAN threshold
    // peaking next to the step (the fallback: the best cell that seals, within the
    // fallback's first SEAL_FILTER_FALLBACK_CELLS cells).
    let cone: Vec<f32> = (0..MAX_MAPS * GRID_CELLS)
        .map(|cell| {
            let (r, c) = ((cell / GRID) as f32, (cell % GRID) as f32);
            if cell < GRID_CELLS {
                0.85 - ((r - 128.0).powi(2) + (c - 185.0).powi(2)).sqrt() / 1000.0
            } else {
                0.0
            }
        })
        .collect();
    for (name, maps) in [("blobs", two_blobs()), ("cone", cone)] {
        for min in [0.1f32, 0.45] {
            let mut zeroed = maps.clone();
            for (m, &q) in zeroed.iter_mut().zip(&quality) {
                if q < min {
                    *m = 0.0;
                }
            }
            cfg.cluster.seal_filter_min = 0.0;
            let expected = all_candidates(&cfg, &t, &zeroed);
            cfg.cluster.seal_filter_min = min;
            let got = all_candidates(&cfg, &t, &maps);
            assert_eq!(got, expected, "{name}, seal_filter_min {min}");
            assert!(!got.is_empty(), "{name}, {min}: the flat half seals");
            if name == "cone" {
                // One pick, the fallback's, off the step (the cone's peak at col 185 is
                // within the cup's reach of the step and fails).
                assert_eq!(got.len(), 1, "{name}, {min}: {got:?}");
                assert!(got[0].1 < 185.0, "{name}, {min}: {got:?}");
            }
        }
    }
}

#[test]
fn the_filter_keeps_a_face_turned_beyond_the_seal_scorers_optical_axis_limit() {
    // A flat face turned 45 deg from the camera: the seal scorer (gqcnn's 30 deg check) gives
    // it 0, but it seals; the filter judges the seal alone, as the original authors' sampler
    // (the check commented out), and keeps the model's pick on it.
    let t = surface_tensor(FX, |dx, _| Some(0.5 / (1.0 - dx)));
    let mut cfg = Config::default();
    cfg.infer.wrench_mass_kg = 0.0; // the seal alone: the face's centroid is off its centre
    let centre = 128 * GRID + 128;
    assert_eq!(
        quality_map(&cfg, &t, false)[centre],
        0.0,
        "beyond 30 deg for the scorer"
    );
    let q = quality_map(&cfg, &t, true)[centre];
    assert!(q > 0.9, "a flat face seals: {q}");
    let mut maps = vec![0.0f32; MAX_MAPS * GRID_CELLS];
    for (cell, v) in maps.iter_mut().take(GRID_CELLS).enumerate() {
        let (r, c) = ((cell / GRID) as f32 - 128.0, (cell % GRID) as f32 - 128.0);
        *v = if r * r + c * c <= 36.0 { 0.95 } else { 0.1 };
    }
    let mut filtered = cfg.clone();
    filtered.cluster.seal_filter_min = 0.5;
    let c = first_candidate(&filtered, Scorer::Model, &t, &maps);
    assert!(
        (c.cell_row - 128.0).abs() <= 1.0 && (c.cell_col - 128.0).abs() <= 1.0,
        "the pick stays on the blob: ({}, {})",
        c.cell_row,
        c.cell_col
    );
}
