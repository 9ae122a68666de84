//! GRASP-OPT in the cluster stage's candidate step: with three maps the approach is minus the
//! normal turned by the predicted roll and pitch where the maps are confident, the normal where
//! they are not, and always the normal with `cluster.approach = "normal"` or one map.

use dynamo_contract::{boxed_zeroed, CropTensor, GraspCandidate, GRID, GRID_CELLS, MAX_MAPS};
use dynamo_grasp::approach::{angle_between_rad, tilted};
use dynamo_grasp::candidates::CandidateStep;
use dynamo_grasp::normals::normal_at;
use dynamo_grasp::scorer::scorer_code;
use dynamo_rt_config::{ApproachSource, Config, Scorer};

/// A plane sloping in x (z = 0.5 + 0.3 x, metres, camera frame) over a 0.3 m window, all of
/// it target.
fn sloped_plane() -> Box<CropTensor> {
    let mut t: Box<CropTensor> = boxed_zeroed();
    for r in 0..GRID {
        for c in 0..GRID {
            let cell = r * GRID + c;
            let x = (c as f32 - 127.5) * 0.3 / 256.0;
            let y = (r as f32 - 127.5) * 0.3 / 256.0;
            t.data[cell] = x;
            t.data[GRID_CELLS + cell] = y;
            t.data[2 * GRID_CELLS + cell] = 0.5 + 0.3 * x;
            t.data[3 * GRID_CELLS + cell] = 1.0;
            t.valid[cell] = 1;
        }
    }
    t.target_id = 1;
    t.target_cells = GRID_CELLS as u32;
    t
}

/// Affordance: a round blob of radius 12 cells at (128, 128); roll and pitch as given.
fn maps(roll: impl Fn(usize) -> f32, pitch: impl Fn(usize) -> f32) -> Vec<f32> {
    let mut m = vec![0.0f32; MAX_MAPS * GRID_CELLS];
    for cell in 0..GRID_CELLS {
        let (r, c) = ((cell / GRID) as f32 - 128.0, (cell % GRID) as f32 - 128.0);
        m[cell] = if r * r + c * c <= 144.0 { 0.95 } else { 0.1 };
        m[GRID_CELLS + cell] = roll(cell);
        m[2 * GRID_CELLS + cell] = pitch(cell);
    }
    m
}

fn first_candidate(cfg: &Config, t: &CropTensor, maps: &[f32], map_count: u32) -> GraspCandidate {
    let mut step = CandidateStep::new(&cfg.cluster, &cfg.infer, &cfg.tool);
    let mut out = [GraspCandidate::default(); 4];
    let n = step.run(t, scorer_code(Scorer::Model), maps, map_count, &mut out);
    assert!(n >= 1, "the blob gives a candidate");
    out[0]
}

fn normal_approach(cfg: &Config, t: &CropTensor, c: &GraspCandidate) -> [f32; 3] {
    let n = normal_at(
        t,
        c.cell_row as usize,
        c.cell_col as usize,
        cfg.infer.normal_radius_m as f32,
    )
    .expect("the plane has a normal");
    [-n[0], -n[1], -n[2]]
}

#[test]
fn confident_angle_maps_turn_the_approach_by_the_predicted_roll_and_pitch() {
    let cfg = Config::default();
    let t = sloped_plane();
    let m = maps(|_| 0.2, |_| -0.1);
    let c = first_candidate(&cfg, &t, &m, 3);
    let v0 = normal_approach(&cfg, &t, &c);
    let want = tilted(v0, 0.2, -0.1);
    assert!(
        angle_between_rad(c.approach, want) < 1e-4,
        "approach {:?}, want {want:?}",
        c.approach
    );
    let turn = angle_between_rad(c.approach, v0).to_degrees();
    assert!(turn > 10.0 && turn < 14.0, "turned {turn} deg");
    // The same point follows with the normal approach, for the reach stage to fall back on.
    let mut step = CandidateStep::new(&cfg.cluster, &cfg.infer, &cfg.tool);
    let mut out = [GraspCandidate::default(); 8];
    let n = step.run(&t, scorer_code(Scorer::Model), &m, 3, &mut out);
    let turned: Vec<_> = out[..n]
        .iter()
        .filter(|c| angle_between_rad(c.approach, normal_approach(&cfg, &t, c)) > 1e-3)
        .collect();
    let normal: Vec<_> = out[..n]
        .iter()
        .filter(|c| angle_between_rad(c.approach, normal_approach(&cfg, &t, c)) <= 1e-6)
        .collect();
    assert!(
        !turned.is_empty() && turned.len() == normal.len(),
        "{n} candidates"
    );
    for (a, b) in turned.iter().zip(&normal) {
        assert_eq!((a.cell_row, a.cell_col), (b.cell_row, b.cell_col));
    }
    let first_normal = out[..n]
        .iter()
        .position(|c| angle_between_rad(c.approach, normal_approach(&cfg, &t, c)) <= 1e-6)
        .unwrap();
    assert_eq!(
        first_normal,
        turned.len(),
        "every turned candidate comes first"
    );
}

#[test]
fn the_normal_is_kept_with_one_map_with_approach_normal_and_where_the_maps_disagree() {
    let t = sloped_plane();
    let m = maps(|_| 0.2, |_| -0.1);
    let mut cfg = Config::default();
    for (map_count, approach) in [(1, ApproachSource::Predicted), (3, ApproachSource::Normal)] {
        cfg.cluster.approach = approach;
        let c = first_candidate(&cfg, &t, &m, map_count);
        let v0 = normal_approach(&cfg, &t, &c);
        assert!(
            angle_between_rad(c.approach, v0) < 1e-6,
            "{map_count} maps, {approach:?}"
        );
    }
    // Roll alternating +-0.2 rad cell by cell: the 3x3 spread (0.4 rad) exceeds 10 deg.
    cfg.cluster.approach = ApproachSource::Predicted;
    let noisy = maps(|cell| if cell % 2 == 0 { 0.2 } else { -0.2 }, |_| 0.0);
    let c = first_candidate(&cfg, &t, &noisy, 3);
    assert!(angle_between_rad(c.approach, normal_approach(&cfg, &t, &c)) < 1e-6);
    // Confident but 38 deg from the normal: beyond max_approach_tilt_deg (30).
    let far = maps(|_| 0.7, |_| 0.0);
    let c = first_candidate(&cfg, &t, &far, 3);
    assert!(angle_between_rad(c.approach, normal_approach(&cfg, &t, &c)) < 1e-6);
    cfg.cluster.max_approach_tilt_deg = 45.0;
    let c = first_candidate(&cfg, &t, &far, 3);
    let v0 = normal_approach(&cfg, &t, &c);
    assert!(angle_between_rad(c.approach, tilted(v0, 0.7, 0.0)) < 1e-4);
    assert!(angle_between_rad(c.approach, v0).to_degrees() > 30.0);
}
