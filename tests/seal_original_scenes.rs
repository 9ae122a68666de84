//! S_deform against the original DYNAMO-GRASP simulator's own measurements.
//!
//! The shared scenes 0 and 1 (`../shared/data/dynamo-grasp-samples/scene*`) record, per
//! executed grasp, the pixel and the `suction_deformation_score` the original measured with
//! its gripper camera, looking along the gripper's axis at that moment: on arrival at the
//! first pre-grasp the gripper points along the back camera's optical axis; on arrival at the
//! second it has turned by the recorded `grasp_angle` (the normal it measured), re-measures,
//! and pushes. A grasp whose force trace shows a push (above 1 N) was therefore last measured
//! along the turned axis, one without a push (scene 0's four timeouts at 0.2 N) along the
//! optical axis. Our S_deform (`dynamo_grasp::seal::seal_score_along`), on the crop stage's
//! tensor of the same noisy depth frame and along the same axis, must agree: within 0.03
//! where the original recorded more than 0.9 (scene 1's face, turned 2.5 deg, 0.998), at most
//! 0.85 where it recorded less than 0.8 (scene 0's face, turned 8 deg: 0.76-0.79, and one 0).

use dynamo_grasp::crop::crop;
use dynamo_grasp::crop::CropScratch;
use dynamo_grasp::seal::{seal_score_along, SealParams};
use dynamo_io::recording::{MetaOverrides, Recording};
use dynamo_pipeline::frames::{boxed_zeroed, CropTensor, GRID};
use dynamo_rt_config::Config;

mod common;

struct Recorded {
    pixel: (f32, f32),
    target: u32,
    score: f32,
    /// The gripper axis of the last measurement, camera optical frame.
    axis: [f32; 3],
}

/// The gripper axis after turning by the original's `grasp_angle` (XYZ Euler angles in its
/// camera frame: x forward, y left, z up), in our optical frame (x right, y down, z forward).
fn turned_axis(angles: [f64; 3]) -> [f32; 3] {
    // Rx(a) Ry(b) Rz(c) applied to x = (cos b cos c, .., ..) with a = 0 as recorded.
    let (b, c) = (angles[1], angles[2]);
    let isaac = [b.cos() * c.cos(), c.sin(), -b.sin() * c.cos()];
    [-isaac[1] as f32, -isaac[2] as f32, isaac[0] as f32]
}

fn recorded(dir: &std::path::Path) -> Vec<Recorded> {
    let mut out = Vec::new();
    for f in common::original_grasp_files(dir) {
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&f).unwrap())
            .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let g = &v["grasp point"];
        let pushed = v["force_array"]
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f.as_f64().unwrap() > 1.0);
        let a = &v["grasp_angle"];
        let angles = [0, 1, 2].map(|i| a[i].as_f64().unwrap());
        out.push(Recorded {
            pixel: (g[0].as_f64().unwrap() as f32, g[1].as_f64().unwrap() as f32),
            target: v["object_id"].as_u64().unwrap() as u32,
            score: v["suction_deformation_score"].as_f64().unwrap() as f32,
            axis: if pushed {
                turned_axis(angles)
            } else {
                [0.0, 0.0, 1.0]
            },
        });
    }
    assert_eq!(out.len(), 5, "{}: five recorded grasps", dir.display());
    out
}

/// Our S_deform at each recorded grasp of a scene, along the optical axis.
fn ours(scene: &str) -> Vec<(Recorded, f32)> {
    let dir = common::shared_dir()
        .join("data/dynamo-grasp-samples")
        .join(scene);
    assert!(dir.exists(), "sample data missing at {}", dir.display());
    let grasps = recorded(&dir);
    let cfg = Config::default();
    let rec = Recording::open(&dir, MetaOverrides::dynamo_grasp()).expect("open scene");
    let f = rec.load(0).expect("load scene");
    assert_eq!(f.meta.target_id, grasps[0].target);
    let view = common::metres_view(&f);
    let mut t: Box<CropTensor> = boxed_zeroed();
    crop(&view, &cfg.crop, &mut CropScratch::new(), &mut t).expect("crop");
    let params = SealParams::from_config(&cfg);
    grasps
        .into_iter()
        .map(|g| {
            let (row, col) = t.grid_to_pixel.cell(g.pixel.0, g.pixel.1);
            let cell = row.round() as usize * GRID + col.round() as usize;
            assert!(
                t.valid[cell] != 0,
                "{scene}: grasp {:?} has no depth",
                g.pixel
            );
            let s = seal_score_along(&t, t.point(cell), g.axis, &params);
            (g, s)
        })
        .collect()
}

#[test]
fn s_deform_matches_the_originals_recorded_scores() {
    for scene in ["scene0", "scene1"] {
        for (g, s) in ours(scene) {
            eprintln!(
                "{scene} pixel {:?} axis {:?}: recorded {:.4}, ours {s:.4}",
                g.pixel, g.axis, g.score
            );
            if g.score > 0.9 {
                assert!(
                    (s - g.score).abs() <= 0.03,
                    "{scene} {:?}: ours {s} vs recorded {}",
                    g.pixel,
                    g.score
                );
            } else if g.score < 0.8 {
                assert!(
                    s <= 0.85,
                    "{scene} {:?}: ours {s} but the original recorded {}",
                    g.pixel,
                    g.score
                );
            }
        }
    }
}
