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

/// `stages.<name>.warm_up`: the inference stage runs the learned model once on scratch data
/// shortly before each frame is due. That changes no decision (every frame both runs decided
/// is decided the same, field for field), takes nothing from the system allocator, and the
/// stages with nothing to warm (all the others, asked too) run none.
#[test]
fn a_warm_up_before_each_frame_changes_no_decision() {
    let mut decided = Vec::new();
    for warm in [false, true] {
        let iso = Isolation::new(&format!("warm_up_{warm}"));
        let dir = TempDir::new("warm_up", &warm.to_string());
        let log = dir.join("decisions.jsonl");
        let mut args: Vec<String> = ["run", "--frames", "40", "--json", "--decisions"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        args.push(log.display().to_string());
        for stage in ["crop", "infer", "cluster", "reach"] {
            args.extend(["--set".into(), format!("stages.{stage}.warm_up={warm}")]);
        }
        args.extend(iso.args());
        args.extend(quick_scene_args());
        let v = run_json(&args);
        assert_eq!(v["frames"]["unaccounted"], 0, "{v}");
        for s in v["stages"].as_array().unwrap() {
            let name = s["name"].as_str().unwrap();
            let warm_ups = s["warm_ups"].as_u64().unwrap();
            if warm && name == "infer" {
                // The first frames teach the arrival predictor the rate.
                assert!(warm_ups >= 20, "{warm_ups} warm-ups in 40 frames");
                assert_eq!(s["allocations_per_frame"].as_f64(), Some(0.0), "{s}");
            } else {
                assert_eq!(warm_ups, 0, "warm_up = {warm}: stage {name}");
            }
        }
        let text = std::fs::read_to_string(&log).expect("decision log");
        let by_sequence: std::collections::BTreeMap<u64, String> = text
            .lines()
            .map(|line| {
                let v: serde_json::Value = serde_json::from_str(line).expect("JSON line");
                (v["sequence"].as_u64().expect("sequence"), line.to_string())
            })
            .collect();
        decided.push(by_sequence);
        iso.assert_clean();
    }
    let (cold, warm) = (&decided[0], &decided[1]);
    let mut compared = 0;
    for (sequence, line) in cold {
        if let Some(other) = warm.get(sequence) {
            assert_eq!(
                line, other,
                "frame {sequence}: without and with the warm-up"
            );
            compared += 1;
        }
    }
    assert!(
        compared >= 30,
        "only {compared} frames decided in both runs"
    );
}

/// In steady state no stage's hot path reaches the system allocator: what the libraries
/// allocate inside their calls (iceoryx2 0.10 one `Rc` per loaned sample, tract its per-run
/// tensors; docs/performance.md) is served by the stage thread's hot-path pool
/// (`pipeline/src/pool_alloc.rs`), counted apart: 1.0 per frame on every stage, more on
/// inference with the learned model. A stage without a pool (`pool_kib = 0`, here the
/// cluster stage) shows the loan reaching the system allocator again, counted by the same
/// `dynamo` binary's allocator from the first frame on.
///
/// Nor does any stage fault memory in again every frame: tract frees and allocates its ~3 MiB
/// of tensors every run, which glibc's malloc by default hands back to the kernel and faults
/// in again (~745 faults per frame on this VM); the pool (and `pipeline.retain_freed_memory`
/// for the system allocator) keeps them mapped. Nor do the shared-memory segments: a sample
/// slot first written or read after the warm-up (a busy machine makes the publisher take
/// another slot) would fault its pages once, 256 for the 1 MiB crop tensor; the transport maps
/// every page of each segment when it is created or first received from. Fewer than one
/// fault per frame on average after the ten warm-up frames; inference with the learned model
/// below 20 (tract's heap grew once more after the warm-up in some runs before the pool:
/// 64-522 fresh pages in 300 frames), far from the 745 per frame of the regression.
#[test]
fn no_stage_reaches_the_system_allocator_per_frame() {
    for (scorer, learned) in [("seal", None), ("model", Some("infer"))] {
        let iso = Isolation::new(&format!("allocs_{scorer}"));
        let mut args: Vec<String> = ["run", "--frames", "40", "--json", "--set"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        args.push(format!("infer.scorer=\"{scorer}\""));
        args.extend(["--set".to_string(), "stages.cluster.pool_kib=0".to_string()]);
        args.extend(iso.args());
        args.extend(quick_scene_args());
        let v = run_json(&args);
        assert_eq!(v["frames"]["unaccounted"], 0, "{v}");
        let mut seen = 0;
        for s in v["stages"].as_array().unwrap() {
            let name = s["name"].as_str().unwrap();
            let system = s["allocations_per_frame"].as_f64();
            let pooled = s["pooled_allocations_per_frame"].as_f64();
            let faults = s["page_faults_per_frame"].as_f64();
            let bound = if Some(name) == learned { 20.0 } else { 1.0 };
            assert!(
                faults.is_some_and(|f| f < bound),
                "{scorer}: stage {name} takes {faults:?} page faults per frame after warm-up"
            );
            let (want_system, pooled_ok): (f64, fn(f64) -> bool) = if name == "cluster" {
                (1.0, |p| p == 0.0)
            } else if Some(name) == learned {
                (0.0, |p| p > 10.0)
            } else {
                (0.0, |p| p == 1.0)
            };
            assert_eq!(
                system,
                Some(want_system),
                "{scorer}: stage {name} makes {system:?} system allocations per frame (pooled {pooled:?})"
            );
            assert!(
                pooled.is_some_and(pooled_ok),
                "{scorer}: stage {name}: pooled allocations per frame {pooled:?}"
            );
            seen += 1;
        }
        assert!(seen >= 5, "{v}");
        iso.assert_clean();
    }
}
