//! The selector (one vectorised pass a row at a time) against a plain transcription of the
//! original post-processing (a full-grid mask pass, the argmax, the cells over the threshold,
//! DBSCAN, clusters ranked by mean score, the fallback) on random maps that take every path:
//! the DBSCAN clusters, the argmax below 0.7, the fallback when no cluster forms, NaN and
//! infinite cells, an empty target.

use dynamo_contract::{GRID, GRID_CELLS};
use dynamo_grasp::dbscan::GridDbscan;
use dynamo_grasp::selection::{RankedPick, Selector};
use dynamo_rt_config::ClusterConfig;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn reference(cfg: &ClusterConfig, map: &[f32], mask: &[f32]) -> Vec<RankedPick> {
    let masked: Vec<f32> = (0..GRID_CELLS)
        .map(|i| {
            let v = map[i] * mask[i];
            if v.is_finite() {
                v
            } else {
                0.0
            }
        })
        .collect();
    let max = masked.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if max.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return vec![];
    }
    let pick = |i: usize, score: f32, size: u32| RankedPick {
        row: i / GRID,
        col: i % GRID,
        score,
        size,
        label: 0,
    };
    if max < cfg.argmax_below {
        let i = masked.iter().position(|&v| v == max).unwrap();
        return vec![pick(i, max, 1)];
    }
    let selected: Vec<bool> = masked.iter().map(|&v| v >= cfg.threshold).collect();
    let mut dbscan = GridDbscan::new(cfg.eps_px, cfg.min_samples);
    let n = dbscan.run(&selected);
    let mut picks = Vec::new();
    for label in 0..n as i32 {
        let cells: Vec<usize> = (0..GRID_CELLS)
            .filter(|&i| selected[i] && dbscan.labels[i] == label)
            .collect();
        let k = cells.len() as f64;
        let rows: f64 = cells.iter().map(|&i| (i / GRID) as f64).sum();
        let cols: f64 = cells.iter().map(|&i| (i % GRID) as f64).sum();
        let score: f64 = cells.iter().map(|&i| masked[i] as f64).sum();
        picks.push(RankedPick {
            row: (rows / k) as usize,
            col: (cols / k) as usize,
            score: (score / k) as f32,
            size: cells.len() as u32,
            label: label as u32,
        });
    }
    // A stable sort keeps cluster order on equal means, as the original's strict '>' does.
    picks.sort_by(|a, b| b.score.total_cmp(&a.score));
    if picks.is_empty() {
        let at_max: Vec<usize> = (0..GRID_CELLS).filter(|&i| masked[i] == max).collect();
        let k = at_max.len() as f64;
        let r = at_max.iter().map(|&i| (i / GRID) as f64).sum::<f64>() / k;
        let c = at_max.iter().map(|&i| (i % GRID) as f64).sum::<f64>() / k;
        return vec![RankedPick {
            row: r as usize,
            col: c as usize,
            score: max,
            size: at_max.len() as u32,
            label: 0,
        }];
    }
    picks
}

/// A map with `blobs` round blobs peaking at `peak`, noise below, and a few bad cells; a mask
/// covering a random rectangle.
fn random_case(rng: &mut ChaCha8Rng, blobs: usize, peak: f32) -> (Vec<f32>, Vec<f32>) {
    let mut map: Vec<f32> = (0..GRID_CELLS).map(|_| rng.random::<f32>() * 0.5).collect();
    for _ in 0..blobs {
        let (cr, cc) = (rng.random_range(10..246i32), rng.random_range(10..246i32));
        let radius = rng.random_range(2..12i32);
        for r in (cr - radius).max(0)..(cr + radius).min(GRID as i32) {
            for c in (cc - radius).max(0)..(cc + radius).min(GRID as i32) {
                let d2 = ((r - cr).pow(2) + (c - cc).pow(2)) as f32;
                if d2 <= (radius * radius) as f32 {
                    map[r as usize * GRID + c as usize] =
                        peak - 0.08 * d2 / (radius * radius) as f32 + rng.random::<f32>() * 0.02;
                }
            }
        }
    }
    for _ in 0..rng.random_range(0..4) {
        let i = rng.random_range(0..GRID_CELLS);
        map[i] = if rng.random::<bool>() {
            f32::NAN
        } else {
            f32::INFINITY
        };
    }
    let (r0, c0) = (rng.random_range(0..128), rng.random_range(0..128));
    let (r1, c1) = (r0 + rng.random_range(1..128), c0 + rng.random_range(1..128));
    let mask: Vec<f32> = (0..GRID_CELLS)
        .map(|i| {
            let (r, c) = (i / GRID, i % GRID);
            ((r0..r1).contains(&r) && (c0..c1).contains(&c)) as u8 as f32
        })
        .collect();
    (map, mask)
}

#[test]
fn selector_matches_the_plain_post_processing_on_every_path() {
    let cfg = ClusterConfig::default();
    let mut selector = Selector::new(&cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut paths = [0usize; 4]; // clusters, argmax, fallback, none
    for case in 0..160 {
        let peak = [1.0, 0.95, 0.65, 0.92][case % 4];
        let (map, mask) = random_case(&mut rng, 1 + case % 5, peak);
        let want = reference(&cfg, &map, &mask);
        let got = selector.rank(&map, &mask).to_vec();
        assert_eq!(got.len(), want.len(), "case {case}: {got:?} vs {want:?}");
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(
                (g.row, g.col, g.size, g.score.to_bits()),
                (w.row, w.col, w.size, w.score.to_bits()),
                "case {case}"
            );
        }
        let path = match want.first() {
            None => 3,
            Some(p) if p.score < cfg.argmax_below => 1,
            Some(_) => 0,
        };
        paths[path] += 1;
    }
    // An empty target (mask all zero) and a map below the threshold everywhere but over 0.7:
    // the fallback, the mean of the cells holding the maximum.
    let empty = vec![0.0f32; GRID_CELLS];
    assert!(selector.rank(&vec![1.0; GRID_CELLS], &empty).is_empty());
    paths[3] += 1;
    let mut map = vec![0.2f32; GRID_CELLS];
    map[100 * GRID + 40] = 0.8;
    map[102 * GRID + 44] = 0.8;
    let got = selector.rank(&map, &vec![1.0; GRID_CELLS]).to_vec();
    let want = reference(&cfg, &map, &vec![1.0; GRID_CELLS]);
    assert_eq!(got.len(), 1);
    assert_eq!((got[0].row, got[0].col, got[0].size), (101, 42, 2));
    assert_eq!((want[0].row, want[0].col, want[0].size), (101, 42, 2));
    paths[2] += 1;
    assert!(paths[0] > 20 && paths[1] > 20, "paths taken: {paths:?}");
}
