//! The Python side: an independent HdrHistogram implementation reads `dynamo run --hlog`
//! logs and finds the same p99 as the run's table; the Python camera-driver example
//! round-trips frames through a running pipeline. The PyPI packages of
//! tools/python/requirements.txt are installed into target/python-deps on first use.

mod common;

use common::*;
use std::path::PathBuf;
use std::process::Command;
use std::sync::Mutex;
use std::time::Duration;

static INSTALL: Mutex<()> = Mutex::new(());

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// PYTHONPATH with the requirements installed (once per target directory).
fn python_deps() -> PathBuf {
    let _guard = INSTALL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = repo().join("target/python-deps");
    let stamp = dir.join(".installed");
    let req = repo().join("tools/python/requirements.txt");
    let want = std::fs::read_to_string(&req).unwrap();
    if std::fs::read_to_string(&stamp).ok().as_deref() != Some(want.as_str()) {
        let out = Command::new("python3")
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
                "--target",
            ])
            .arg(&dir)
            .arg("-r")
            .arg(&req)
            .output()
            .expect("python3 with pip is needed for the Python tool tests");
        assert!(
            out.status.success(),
            "pip install failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::fs::write(&stamp, &want).unwrap();
    }
    dir
}

#[test]
fn independent_hdrhistogram_reads_the_same_p99() {
    let deps = python_deps();
    let iso = Isolation::new("hlog");
    let dir = std::env::temp_dir().join(format!("dynamo_hlog_{}", iso.file_prefix));
    let _ = std::fs::remove_dir_all(&dir);
    // 300 frames: p99 is the 297th value in both implementations' rank conventions.
    let mut args: Vec<String> = ["run", "--frames", "300", "--json", "--hlog"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.push(dir.display().to_string());
    args.extend(iso.args());
    args.extend(quick_scene_args());
    args.extend(["--set".into(), "pipeline.camera_rate_hz=100".into()]);
    let out = dynamo().args(&args).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let py = Command::new("python3")
        .arg(repo().join("tools/python/hlog_p99.py"))
        .arg(&dir)
        .env("PYTHONPATH", &deps)
        .output()
        .unwrap();
    assert!(
        py.status.success(),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    let p: serde_json::Value = serde_json::from_slice(&py.stdout).unwrap();
    let check = |ours: &serde_json::Value, series: &str| {
        let theirs = &p[series];
        assert_eq!(ours["count"], theirs["count"], "{series}: counts differ");
        let n = ours["count"].as_u64().unwrap();
        let a = ours["p99_us"].as_f64().unwrap();
        // Same rank convention: always equal.
        let b = theirs["p99_us_ceil_rank"].as_f64().unwrap();
        assert_eq!(
            a, b,
            "{series}: p99 {a} (dynamo) vs {b} (hdrhistogram at the same rank)"
        );
        // Each library's own p99: equal whenever 0.99 * count is an integer (no frame lost).
        let own = theirs["p99_us"].as_f64().unwrap();
        if n.is_multiple_of(100) {
            assert_eq!(
                a, own,
                "{series}: p99 {a} (dynamo) vs {own} (hdrhistogram), {n} values"
            );
        }
        eprintln!("{series}: {n} values, p99 {a} us (dynamo run) vs {own} us (PyPI hdrhistogram)");
    };
    for s in run["stages"].as_array().unwrap() {
        check(
            &s["processing"],
            &format!("{}.processing", s["name"].as_str().unwrap()),
        );
        check(
            &s["queueing"],
            &format!("{}.queueing", s["name"].as_str().unwrap()),
        );
    }
    check(&run["end_to_end"]["latency"], "end_to_end");
    let report = dynamo()
        .arg("report")
        .arg(&dir)
        .arg("--vs")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        report.status.success(),
        "{}",
        String::from_utf8_lossy(&report.stderr)
    );
    assert!(
        dir.join("latency_by_percentile.svg").exists()
            && dir.join("end_to_end_over_time.svg").exists()
    );
    let _ = std::fs::remove_dir_all(&dir);
    iso.assert_clean();
}

#[test]
fn python_camera_driver_round_trips_frames() {
    let deps = python_deps();
    let iso = Isolation::new("pycam");
    let mut args: Vec<String> = ["run", "--set", "camera.source=\"external\""]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.extend(iso.args());
    let mut g = Guard::new(spawn(&args));
    let py = Command::new("python3")
        .arg(repo().join("tools/python/camera_example.py"))
        .args([
            "--prefix",
            &iso.prefix,
            "--file-prefix",
            &iso.file_prefix,
            "--frames",
            "3",
            "--timeout",
            "60",
        ])
        .env("PYTHONPATH", &deps)
        .output()
        .unwrap();
    signal(g.child(), libc::SIGINT);
    wait_exit(g.child(), Duration::from_secs(10), "dynamo run");
    let (stdout, _) = output(g.take());
    assert!(
        py.status.success(),
        "python: {} {}",
        String::from_utf8_lossy(&py.stdout),
        String::from_utf8_lossy(&py.stderr)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&py.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3);
    for l in &lines {
        assert_ne!(
            l["status"], "rejected",
            "a valid frame from Python must not be rejected: {l}"
        );
    }
    assert!(stdout.contains("decisions:"), "{stdout}");
    iso.assert_clean();
}
