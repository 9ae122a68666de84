//! The offline commands as a user runs them: fk/ik cross-checks, scene + replay through the
//! pipeline, cluster on .npy files, score on the DYNAMO-GRASP sample, busy-poll and wait modes.

mod common;

use common::*;

fn tmpdir(name: &str) -> TempDir {
    TempDir::new("cli", name)
}

fn json_of(args: &[&str]) -> serde_json::Value {
    let out = dynamo().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{args:?}: {e}"))
}

#[test]
fn fk_zero_pose_and_ik_round_trip() {
    let v = json_of(&["fk", "0", "0", "0", "0", "0", "0", "--json"]);
    let xyz: Vec<f64> = v["xyz_m"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    for (a, b) in xyz.iter().zip([-0.8384, -0.2907, 0.06085]) {
        assert!((a - b).abs() < 1e-9, "{xyz:?}");
    }
    let q = ["0.3", "-1.2", "1.4", "-0.7", "1.1", "0.5"];
    let mut args = vec!["fk"];
    args.extend(q);
    args.push("--json");
    let v = json_of(&args);
    let pose: Vec<String> = v["xyz_m"]
        .as_array()
        .unwrap()
        .iter()
        .chain(v["rotvec_rad"].as_array().unwrap())
        .map(|x| x.to_string())
        .collect();
    let mut ik_args = vec!["ik", "--pose"];
    ik_args.extend(pose.iter().map(|s| s.as_str()));
    ik_args.push("--json");
    let v = json_of(&ik_args);
    let sols = v["solutions"].as_array().unwrap();
    assert!(!sols.is_empty());
    let found = sols.iter().any(|s| {
        s.as_array()
            .unwrap()
            .iter()
            .zip(q)
            .all(|(a, b)| (a.as_f64().unwrap() - b.parse::<f64>().unwrap()).abs() < 1e-6)
    });
    assert!(found, "{sols:?}");
    let v = json_of(&["ik", "--pose", "3", "0", "0.2", "0", "1", "0", "--json"]);
    assert_eq!(v["solutions"].as_array().unwrap().len(), 0);
    assert_eq!(v["failure"], "OutOfReach");
}

#[test]
fn scene_then_replay_through_the_pipeline() {
    let dir = tmpdir("scene");
    let out = dynamo()
        .args(["scene", "--seed", "5", "--out", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "frame_000000.json",
        "frame_000000_depth.png",
        "frame_000000_mask.png",
        "frame_000000_preview.png",
        "scene.json",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    let iso = Isolation::new("replay");
    let mut args: Vec<String> = [
        "run",
        "--frames",
        "12",
        "--json",
        "--set",
        "camera.source=\"replay\"",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend([
        "--set".to_string(),
        format!("camera.replay_dir=\"{}\"", dir.display()),
    ]);
    args.extend(iso.args());
    let v = run_json(&args);
    assert_eq!(v["frames"]["produced"], 12);
    assert_eq!(v["frames"]["unaccounted"], 0);
    iso.assert_clean();
}

#[test]
fn cluster_command_on_npy_files() {
    let dir = tmpdir("cluster");
    let mut map = vec![0.0f32; 256 * 256];
    let mut mask = vec![0.0f32; 256 * 256];
    for r in 0..256usize {
        for c in 0..256usize {
            let d2 = (r as f32 - 100.0).powi(2) + (c as f32 - 60.0).powi(2);
            map[r * 256 + c] = (-d2 / 200.0).exp();
            let d2b = (r as f32 - 200.0).powi(2) + (c as f32 - 200.0).powi(2);
            map[r * 256 + c] += 0.95 * (-d2b / 100.0).exp();
            mask[r * 256 + c] = if c < 240 { 1.0 } else { 0.0 };
        }
    }
    let (mp, kp, lp) = (
        dir.join("map.npy"),
        dir.join("mask.npy"),
        dir.join("labels.npy"),
    );
    dynamo_io::npy::write_npy_f32(&mp, &[256, 256], &map).unwrap();
    dynamo_io::npy::write_npy_f32(&kp, &[256, 256], &mask).unwrap();
    let v = json_of(&[
        "cluster",
        "--map",
        mp.to_str().unwrap(),
        "--mask",
        kp.to_str().unwrap(),
        "--labels",
        lp.to_str().unwrap(),
        "--json",
    ]);
    let c = v["candidates"].as_array().unwrap();
    assert_eq!(c.len(), 2, "{v}");
    // The higher blob (peak 1.0) ranks first; its mean sits at its centre.
    assert_eq!(
        (c[0]["row"].as_u64().unwrap(), c[0]["col"].as_u64().unwrap()),
        (100, 60),
        "{v}"
    );
    assert_eq!(
        (c[1]["row"].as_u64().unwrap(), c[1]["col"].as_u64().unwrap()),
        (200, 200),
        "{v}"
    );
    let (shape, labels) = dynamo_io::npy::read_npy_f32(&lp).unwrap();
    assert_eq!(shape, [256, 256]);
    assert_eq!(labels[100 * 256 + 60], 0.0);
    assert_eq!(labels[0], -2.0);
}

#[test]
fn score_on_the_dynamo_grasp_sample() {
    let sample = shared_dir().join("data/dynamo-grasp-samples/single");
    assert!(
        sample.exists(),
        "sample data missing at {} (set DYNAMO_SHARED_DIR)",
        sample.display()
    );
    for method in ["seal", "centroid"] {
        let v = json_of(&[
            "score",
            sample.to_str().unwrap(),
            "--preset",
            "dynamo-grasp",
            "--target",
            "49",
            "--method",
            method,
            "--json",
        ]);
        assert_eq!(v["on_target"], true, "{method}: {v}");
        assert_eq!(v["target_id"], 49);
        let s = v["s_deform"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&s));
        if method == "seal" {
            assert!(s > 0.5, "the seal scorer's pick seals: {v}");
        }
    }
}

#[test]
fn busy_and_wait_poll_stages_run_the_same_pipeline() {
    // The default wake-up is the hybrid wait (every other pipeline test runs it); the two
    // others, mixed.
    let iso = Isolation::new("busy");
    let mut args: Vec<String> = [
        "run",
        "--frames",
        "20",
        "--json",
        "--set",
        "stages.crop.poll=\"busy\"",
        "--set",
        "stages.infer.poll=\"wait\"",
        "--set",
        "stages.reach.poll=\"busy\"",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(iso.args());
    args.extend(quick_scene_args());
    let v = run_json(&args);
    assert_eq!(v["frames"]["produced"], 20);
    assert_eq!(v["frames"]["unaccounted"], 0);
    iso.assert_clean();
}
