//! Stage benchmarks on realistic inputs: synthetic L515 frames of the default scenes.

use crate::time_n;
use dynamo_contract::*;
use dynamo_geometry::kinematics::UrKinematics;
use dynamo_grasp::candidates::CandidateStep;
use dynamo_grasp::crop::{crop, CropScratch, ImageView};
use dynamo_grasp::dbscan::GridDbscan;
use dynamo_grasp::normals::NormalMap;
use dynamo_grasp::planner::{ArmState, ReachPlanner};
use dynamo_grasp::scorer::scorer_code;
use dynamo_grasp::seal::{seal_map, RimPlanes, SealParams};
use dynamo_grasp::Decider;
use dynamo_pipeline::latency::LatencySummary;
use dynamo_rt_config::{Config, Scorer as ScorerKind};
use dynamo_synthetic::synthetic_frame;
use serde::Serialize;
use std::hint::black_box;

/// A named measurement.
#[derive(Debug, Serialize)]
pub struct Timing {
    /// What was timed.
    pub name: String,
    /// Percentiles.
    pub latency: LatencySummary,
}

/// Results plus ratios.
#[derive(Debug, Serialize)]
pub struct StageBench {
    /// Every timing.
    pub timings: Vec<Timing>,
    /// Named ratios of p50s measured in this run.
    pub ratios: Vec<(String, f64)>,
}

impl StageBench {
    /// A table for a terminal.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<48} {:>7} {:>10} {:>10} {:>10}\n",
            "timing", "count", "p50_us", "p99_us", "max_us"
        );
        for t in &self.timings {
            s.push_str(&format!(
                "{:<48} {:>7} {:>10.2} {:>10.2} {:>10.1}\n",
                t.name, t.latency.count, t.latency.p50_us, t.latency.p99_us, t.latency.max_us
            ));
        }
        for (k, v) in &self.ratios {
            s.push_str(&format!("{k}: {v:.2}\n"));
        }
        s
    }
}

/// Synthetic frames as camera-edge payloads on the heap.
pub fn synthetic_frames(cfg: &Config, count: usize) -> Vec<CameraFrameBuf> {
    (0..count as u64)
        .map(|k| {
            synthetic_frame(cfg, cfg.camera.seed + k)
                .frame
                .to_frame_buf(k, 0)
        })
        .collect()
}

/// Crop p50/p99 against a plain copy of its input and output bytes.
pub fn crop_bench(cfg: &Config, iterations: usize) -> StageBench {
    let frames = synthetic_frames(cfg, 4);
    let mut out = boxed_zeroed::<CropTensor>();
    let mut scratch = CropScratch::new();
    let mut k = 0;
    let crop_t = time_n(iterations, 5, || {
        let f = &frames[k % frames.len()];
        k += 1;
        black_box(crop(&ImageView::of_frame(f), &cfg.crop, &mut scratch, &mut out).ok());
    });
    // The floor: read the input pixels once and write the output once (memcpy both).
    let n = frames[0].pixel_count();
    let mut depth_dst = vec![0u16; n];
    let mut mask_dst = vec![0u8; n];
    let out_src = boxed_zeroed::<CropTensor>();
    let mut out_dst = boxed_zeroed::<CropTensor>();
    let mut k = 0;
    let copy_t = time_n(iterations, 5, || {
        let f = &frames[k % frames.len()];
        k += 1;
        depth_dst.copy_from_slice(f.depth_pixels());
        mask_dst.copy_from_slice(f.mask_pixels());
        out_dst.data.copy_from_slice(&out_src.data);
        out_dst.valid.copy_from_slice(&out_src.valid);
        black_box((&depth_dst, &mask_dst, &out_dst.data[0]));
    });
    let mut b = StageBench {
        timings: vec![
            Timing {
                name: format!(
                    "crop {:?} {}x{} -> 4x256x256",
                    cfg.crop.mode,
                    frames[0].meta().width,
                    frames[0].meta().height
                ),
                latency: crop_t.summary(),
            },
            Timing {
                name: "memcpy of crop input + output bytes".into(),
                latency: copy_t.summary(),
            },
        ],
        ratios: vec![],
    };
    let r = b.timings[0].latency.p50_us / b.timings[1].latency.p50_us;
    b.ratios.push(("crop p50 / memcpy floor p50".into(), r));
    b
}

/// Textbook O(n^2) DBSCAN (the reference the grid version is tested against), labels only.
fn brute_force_dbscan(points: &[(i32, i32)], eps: f32, min_samples: usize) -> usize {
    let eps2 = eps * eps;
    let n = points.len();
    let near = |i: usize, j: usize| {
        let (dr, dc) = (points[i].0 - points[j].0, points[i].1 - points[j].1);
        ((dr * dr + dc * dc) as f32) <= eps2
    };
    let core: Vec<bool> = (0..n)
        .map(|i| (0..n).filter(|&j| near(i, j)).count() >= min_samples)
        .collect();
    let mut labels = vec![-1i32; n];
    let mut clusters = 0;
    let mut stack = Vec::new();
    for i in 0..n {
        if labels[i] != -1 || !core[i] {
            continue;
        }
        stack.push(i);
        while let Some(p) = stack.pop() {
            if labels[p] == -1 {
                labels[p] = clusters;
                if core[p] {
                    stack.extend((0..n).filter(|&q| labels[q] == -1 && near(p, q)));
                }
            }
        }
        clusters += 1;
    }
    clusters as usize
}

/// Cluster stage and seal map on realistic maps, against brute-force DBSCAN.
pub fn cluster_bench(cfg: &Config, iterations: usize) -> StageBench {
    let frames = synthetic_frames(cfg, 8);
    let mut scratch = CropScratch::new();
    let seal = SealParams::from_config(cfg);
    let radius = cfg.infer.normal_radius_m as f32;
    let mut normals = NormalMap::new();
    let mut planes = RimPlanes::new();
    let mut tensors = Vec::new();
    let mut maps = Vec::new();
    for f in &frames {
        let mut t = boxed_zeroed::<CropTensor>();
        if crop(&ImageView::of_frame(f), &cfg.crop, &mut scratch, &mut t).is_ok() {
            let mut m = vec![0.0f32; GRID_CELLS];
            normals.compute(&t, radius);
            seal_map(&t, &normals, Some(&mut planes), &seal, &mut m);
            tensors.push(t);
            maps.push(m);
        }
    }
    let mut k = 0;
    let normals_t = time_n(iterations, 2, || {
        let t = &tensors[k % tensors.len()];
        k += 1;
        normals.compute(t, radius);
        black_box(&normals.has_normal);
    });
    let mut map_out = vec![0.0f32; GRID_CELLS];
    let mut k = 0;
    let seal_map_t = time_n(iterations, 2, || {
        let t = &tensors[k % tensors.len()];
        k += 1;
        normals.compute(t, radius);
        seal_map(t, &normals, Some(&mut planes), &seal, &mut map_out);
        black_box(&map_out);
    });
    // The same map with every rim fit computed afresh (no memo): what the memo saves.
    let mut k = 0;
    let seal_map_fresh_t = time_n(iterations, 2, || {
        let t = &tensors[k % tensors.len()];
        k += 1;
        normals.compute(t, radius);
        seal_map(t, &normals, None, &seal, &mut map_out);
        black_box(&map_out);
    });
    // The cluster stage's own step, with the DYNAMO-GRASP (DBSCAN) selection of model maps.
    let mut step = CandidateStep::new(&cfg.cluster, &cfg.infer, &cfg.tool);
    let model_code = scorer_code(ScorerKind::Model);
    let mut cands = [GraspCandidate::default(); MAX_CANDIDATES];
    let mut k = 0;
    let cluster_t = time_n(iterations, 5, || {
        let i = k % tensors.len();
        k += 1;
        black_box(step.run(&tensors[i], model_code, &maps[i], 1, &mut cands));
    });
    // The same with the thesis' execution-time seal filter on (`cluster.seal_filter_min`):
    // the seal quality scored at the cells the selection can use.
    let mut filtered_cfg = cfg.cluster.clone();
    filtered_cfg.seal_filter_min = 0.1;
    let mut filtered_step = CandidateStep::new(&filtered_cfg, &cfg.infer, &cfg.tool);
    let mut k = 0;
    let filtered_t = time_n(iterations, 5, || {
        let i = k % tensors.len();
        k += 1;
        black_box(filtered_step.run(&tensors[i], model_code, &maps[i], 1, &mut cands));
    });
    // Its first part alone: the selection (mask, threshold, DBSCAN, ranking).
    let mut selector = dynamo_grasp::selection::Selector::new(&cfg.cluster);
    let mut k = 0;
    let selection_t = time_n(iterations, 5, || {
        let i = k % tensors.len();
        k += 1;
        black_box(selector.rank(&maps[i], tensors[i].channel(3)).len());
    });
    // DBSCAN on two inputs: the synthetic seal map with the most cells over the threshold (as
    // the cluster stage selects them), and a model-like map with two round high-affordance
    // blobs of radius 25 cells.
    let largest: Vec<bool> = maps
        .iter()
        .zip(&tensors)
        .map(|(m, t)| {
            (0..GRID_CELLS)
                .map(|i| m[i] * t.channel(3)[i] >= cfg.cluster.threshold)
                .collect::<Vec<bool>>()
        })
        .max_by_key(|s| s.iter().filter(|&&x| x).count())
        .expect("at least one map");
    let mut blobs = vec![false; GRID_CELLS];
    for (cr, cc) in [(90i32, 90i32), (170, 160)] {
        for r in 0..GRID as i32 {
            for c in 0..GRID as i32 {
                if (r - cr).pow(2) + (c - cc).pow(2) <= 25 * 25 {
                    blobs[r as usize * GRID + c as usize] = true;
                }
            }
        }
    }
    let mut grid = GridDbscan::new(cfg.cluster.eps_px, cfg.cluster.min_samples);
    let mut timings = vec![
        Timing {
            name: "normal map (summed-area tables)".into(),
            latency: normals_t.summary(),
        },
        Timing {
            name: "seal map (normals + S_deform, all cells)".into(),
            latency: seal_map_t.summary(),
        },
        Timing {
            name: "  the same without the rim-fit memo".into(),
            latency: seal_map_fresh_t.summary(),
        },
        Timing {
            name: "cluster stage (mask, DBSCAN, candidates)".into(),
            latency: cluster_t.summary(),
        },
        Timing {
            name: "  of which the selection (mask, DBSCAN, ranking)".into(),
            latency: selection_t.summary(),
        },
        Timing {
            name: "cluster stage with seal_filter_min = 0.1".into(),
            latency: filtered_t.summary(),
        },
    ];
    let mut ratios = vec![
        (
            "seal map p50: without the rim-fit memo / with it".to_string(),
            seal_map_fresh_t.summary().p50_us / seal_map_t.summary().p50_us,
        ),
        (
            "cluster stage p50: with the seal filter / without".to_string(),
            filtered_t.summary().p50_us / cluster_t.summary().p50_us,
        ),
        (
            "seal map (all cells) p50 / cluster stage with the seal filter p50".to_string(),
            seal_map_t.summary().p50_us / filtered_t.summary().p50_us,
        ),
    ];
    for (label, sel) in [("seal map", &largest), ("model-like blobs", &blobs)] {
        let pts: Vec<(i32, i32)> = (0..GRID_CELLS)
            .filter(|&i| sel[i])
            .map(|i| ((i / GRID) as i32, (i % GRID) as i32))
            .collect();
        // As the selector calls it: the selected cells as a list.
        let cells: Vec<u32> = (0..GRID_CELLS as u32)
            .filter(|&i| sel[i as usize])
            .collect();
        let g = time_n(iterations, 5, || {
            black_box(grid.run_cells(&cells));
        });
        let bf = time_n((iterations / 20).max(3), 1, || {
            black_box(brute_force_dbscan(
                &pts,
                cfg.cluster.eps_px,
                cfg.cluster.min_samples,
            ));
        });
        ratios.push((
            format!(
                "{label} ({} points): brute-force DBSCAN p50 / grid DBSCAN p50",
                pts.len()
            ),
            bf.summary().p50_us / g.summary().p50_us,
        ));
        timings.push(Timing {
            name: format!("grid DBSCAN, {label} ({} pts)", pts.len()),
            latency: g.summary(),
        });
        timings.push(Timing {
            name: format!("brute-force DBSCAN, {label} ({} pts)", pts.len()),
            latency: bf.summary(),
        });
    }
    StageBench { timings, ratios }
}

/// IK per call and the whole reach stage per frame (including ruckig).
pub fn reach_bench(cfg: &Config, iterations: usize) -> StageBench {
    let kin = UrKinematics::new(cfg.robot.dh_params());
    let poses: Vec<_> = (0..64)
        .map(|i| {
            let q = [
                0.1 * i as f64 - 3.0,
                -1.2 + 0.01 * i as f64,
                1.3,
                -0.5,
                0.9 + 0.01 * i as f64,
                0.2,
            ];
            kin.fk(&q)
        })
        .collect();
    let mut k = 0;
    let ik_t = time_n(iterations * 10, 50, || {
        let p = &poses[k % poses.len()];
        k += 1;
        black_box(kin.ik(p, 0.0).ok());
    });
    // Candidates from the pipeline's own decision chain (seal scorer) on synthetic scenes.
    let frames = synthetic_frames(cfg, 4);
    let mut seal_cfg = cfg.clone();
    seal_cfg.infer.scorer = ScorerKind::Seal;
    let mut decider = Decider::new(&seal_cfg).expect("the seal scorer needs no model");
    let mut sets = Vec::new();
    for f in &frames {
        let view = ImageView::of_frame(f);
        let joints = f.meta().joint_positions_rad;
        let Ok(ranked) = decider.crop_and_rank(&view, &joints) else {
            continue;
        };
        let mut c = [GraspCandidate::default(); MAX_CANDIDATES];
        c[..ranked.len()].copy_from_slice(ranked);
        sets.push((c, ranked.len(), joints));
    }
    let mut planner = ReachPlanner::new(cfg);
    let state = ArmState::at_rest(cfg.robot.home_pose_rad);
    let mut decision = GraspDecision::default();
    let mut k = 0;
    let reach_t = time_n(iterations, 5, || {
        let (c, n, q) = &sets[k % sets.len()];
        k += 1;
        planner.plan(&c[..*n], q, &state, &mut decision);
        black_box(&decision);
    });
    // The same candidates with every roll checking the tool chain from its own joints.
    let mut every_roll = ReachPlanner::new(cfg);
    every_roll.set_roll_pruning(false);
    let mut k = 0;
    let every_roll_t = time_n(iterations, 5, || {
        let (c, n, q) = &sets[k % sets.len()];
        k += 1;
        every_roll.plan(&c[..*n], q, &state, &mut decision);
        black_box(&decision);
    });
    let target = cfg.robot.home_pose_rad.map(|q| q + 0.3);
    let ruckig_t = time_n(iterations, 5, || {
        black_box(planner.trajectory_to(&state, &target).ok());
    });
    // The whole decision on one thread, as `dynamo score` and `dynamo eval` run it (seal
    // scorer): the compute the pipeline spreads over its stages, without transport.
    let mut k = 0;
    let decide_t = time_n(iterations.div_ceil(4), 2, || {
        let f = &frames[k % frames.len()];
        k += 1;
        black_box(decider.decide_frame(f, &state, &mut decision).ok());
    });
    let reach_p50 = reach_t.summary().p50_us;
    let decide_p50 = decide_t.summary().p50_us;
    StageBench {
        timings: vec![
            Timing {
                name: "IK, all solutions".into(),
                latency: ik_t.summary(),
            },
            Timing {
                name: "reach stage per frame (all checks + ruckig)".into(),
                latency: reach_t.summary(),
            },
            Timing {
                name: "reach stage, tool chain checked at every roll".into(),
                latency: every_roll_t.summary(),
            },
            Timing {
                name: "ruckig calculate + 65 limit samples".into(),
                latency: ruckig_t.summary(),
            },
            Timing {
                name: "whole decision, one thread (Decider, seal scorer)".into(),
                latency: decide_t.summary(),
            },
        ],
        ratios: vec![
            (
                "whole decision p50 / reach stage p50".into(),
                decide_p50 / reach_p50,
            ),
            (
                "reach stage p99, tool chain at every roll / once per candidate".into(),
                every_roll_t.summary().p99_us / reach_t.summary().p99_us,
            ),
        ],
    }
}
