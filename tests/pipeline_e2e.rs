//! `dynamo run` end to end on synthetic scenes: every grasp decision's point lies on the
//! target (checked against the frame's own instance mask), with joint vectors and a
//! trajectory duration; `--json` carries the whole table.

mod common;

use common::*;
use dynamo_pipeline::frames::{DecisionStatus, GraspDecision};
use dynamo_rt_config::Config;
use std::time::{Duration, Instant};

const SCENES: usize = 3;

fn grasps_lie_on_target(scorer: &str) {
    let iso = Isolation::new(&format!("e2e_{scorer}"));
    let frames = 30u64;
    let sets = [
        format!("infer.scorer=\"{scorer}\""),
        format!("camera.scene_count={SCENES}"),
        "pipeline.camera_rate_hz=60".to_string(),
    ];
    // The same configuration the child uses, to regenerate its frames here.
    let mut cfg = Config::default();
    cfg.camera.scene_count = SCENES;
    let scenes: Vec<_> = (0..SCENES as u64)
        .map(|k| dynamo_synthetic::synthetic_frame(&cfg, cfg.camera.seed + k).frame)
        .collect();

    let transport = iso.transport();
    let node = transport.node("test_monitor").expect("node");
    let decisions = transport
        .subscriber::<GraspDecision>(&node)
        .expect("subscriber");
    let mut args = vec![
        "run".to_string(),
        "--frames".into(),
        frames.to_string(),
        "--json".into(),
    ];
    args.extend(iso.args());
    for s in &sets {
        args.extend(["--set".to_string(), s.clone()]);
    }
    let mut g = Guard::new(spawn(&args));
    let mut grasps = 0;
    let mut seen = 0;
    let start = Instant::now();
    while seen < frames {
        if g.child().try_wait().unwrap().is_some() {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "timed out after {seen} decisions"
        );
        decisions.wait(Duration::from_millis(50));
        while let Some(s) = decisions.next().unwrap() {
            seen += 1;
            let d = *s.payload();
            let seq = s.user_header().sequence;
            if d.status != DecisionStatus::Grasp as u32 {
                continue;
            }
            grasps += 1;
            let f = &scenes[(seq % SCENES as u64) as usize];
            let (u, v) = (
                d.candidate.pixel_u.round() as usize,
                d.candidate.pixel_v.round() as usize,
            );
            assert!(
                u < f.width as usize && v < f.height as usize,
                "pixel ({u}, {v}) outside the image"
            );
            let id = f.mask[v * f.width as usize + u];
            assert_eq!(
                id as u32, f.target_id,
                "{scorer}: frame {seq} grasp pixel ({u}, {v}) is on id {id}, target {}",
                f.target_id
            );
            assert!(d.trajectory_duration_s > 0.0 && d.trajectory_duration_s.is_finite());
            assert!(d
                .grasp_joints_rad
                .iter()
                .chain(&d.pregrasp_joints_rad)
                .all(|q| q.is_finite()));
            assert!(d.candidate.seal_score >= 0.0 && d.candidate.seal_score <= 1.0);
        }
    }
    let status = wait_exit(g.child(), Duration::from_secs(60), "dynamo run");
    let (stdout, stderr) = output(g.take());
    assert!(status.success(), "{stderr}");
    assert!(
        grasps >= 5,
        "{scorer}: only {grasps} grasp decisions of {seen}"
    );
    let v: serde_json::Value = serde_json::from_str(&stdout).expect("json report");
    let names: Vec<&str> = v["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["capture", "crop", "infer", "cluster", "reach"]);
    for s in v["stages"].as_array().unwrap() {
        for k in ["p50_us", "p90_us", "p99_us", "p999_us", "max_us", "count"] {
            assert!(s["processing"][k].is_number(), "{k} missing in {s}");
        }
        assert!(s["budget_us"].is_number() && s["misses"].is_number() && s["drops"].is_number());
    }
    let published = v["end_to_end"]["latency"]["count"].as_u64().unwrap();
    assert!(published >= v["frames"]["decided"].as_u64().unwrap(), "{v}");
    drop(decisions);
    drop(node);
    iso.assert_clean();
}

#[test]
fn seal_grasps_lie_on_the_target() {
    grasps_lie_on_target("seal");
}

#[test]
fn centroid_grasps_lie_on_the_target() {
    grasps_lie_on_target("centroid");
}

#[test]
fn shipped_model_grasps_lie_on_the_target() {
    grasps_lie_on_target("model");
}

/// In steady state no stage allocates on its hot path beyond iceoryx2 0.10's loan, which
/// allocates one `Rc` per loaned sample (iceoryx2-cal `arc_sync_policy/single_threaded.rs`,
/// reported upstream; docs/performance.md): 1.0 per frame, counted by the `dynamo` binary's
/// allocator from the first frame on. The reach stage's trajectory included (ruckig with six
/// compile-time joints). With the learned model, inference adds tract's per-run tensors.
///
/// Nor does any stage fault memory in again every frame: tract frees and allocates its ~3 MiB
/// of tensors every run, which glibc's malloc by default hands back to the kernel and faults
/// in again (~745 faults per frame on this VM); `pipeline.retain_freed_memory` (on by
/// default) keeps them mapped. Nor do the shared-memory segments: a sample slot first written
/// or read after the warm-up (a busy machine makes the publisher take another slot) would
/// fault its pages once, 256 for the 1 MiB crop tensor; the transport maps every page of
/// each segment when it is created or first received from. Fewer than one fault per frame on
/// average after the ten warm-up frames; inference with the learned model below 20: tract's
/// heap sometimes grows once more after the warm-up (64-522 fresh pages in some 300-frame runs
/// here, 0.2-1.8 per frame), which is far from the 745 per frame of the regression.
#[test]
fn no_stage_allocates_per_frame_beyond_the_loan() {
    for (scorer, exempt) in [("seal", None), ("model", Some("infer"))] {
        let iso = Isolation::new(&format!("allocs_{scorer}"));
        let mut args: Vec<String> = ["run", "--frames", "40", "--json", "--set"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        args.push(format!("infer.scorer=\"{scorer}\""));
        args.extend(iso.args());
        args.extend(quick_scene_args());
        let v = run_json(&args);
        assert_eq!(v["frames"]["unaccounted"], 0, "{v}");
        let mut seen = 0;
        for s in v["stages"].as_array().unwrap() {
            let name = s["name"].as_str().unwrap();
            let per_frame = s["allocations_per_frame"].as_f64();
            assert!(per_frame.is_some(), "{name}: allocations not counted");
            let faults = s["page_faults_per_frame"].as_f64();
            let bound = if Some(name) == exempt { 20.0 } else { 1.0 };
            assert!(
                faults.is_some_and(|f| f < bound),
                "{scorer}: stage {name} takes {faults:?} page faults per frame after warm-up"
            );
            if Some(name) == exempt {
                continue;
            }
            assert_eq!(
                per_frame,
                Some(1.0),
                "{scorer}: stage {name} allocates {per_frame:?} per frame"
            );
            seen += 1;
        }
        assert!(seen >= 4, "{v}");
        iso.assert_clean();
    }
}
