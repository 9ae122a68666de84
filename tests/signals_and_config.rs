//! `dynamo run` stops promptly on SIGINT / SIGTERM with the final table and exit 0; bad
//! configurations exit 2 naming key and value before any stage starts; two runs at once with
//! different prefixes do not interfere.

mod common;

use common::*;
use dynamo_pipeline::frames::GraspDecision;
use std::time::{Duration, Instant};

fn stops_on(sig: i32) {
    let iso = Isolation::new(&format!("sig{sig}"));
    let transport = iso.transport();
    let node = transport.node("test_monitor").expect("node");
    let decisions = transport
        .subscriber::<GraspDecision>(&node)
        .expect("subscriber");
    let mut args = vec!["run".to_string()];
    args.extend(iso.args());
    args.extend(quick_scene_args());
    let mut g = Guard::new(spawn(&args));
    // Wait until frames flow, so the signal hits a running pipeline.
    let start = Instant::now();
    let mut seen = 0;
    while seen < 5 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "no decisions from dynamo run"
        );
        decisions.wait(Duration::from_millis(50));
        while decisions.next().unwrap().is_some() {
            seen += 1;
        }
    }
    let t = Instant::now();
    signal(g.child(), sig);
    let status = wait_exit(g.child(), Duration::from_secs(10), "dynamo run");
    let stop_s = t.elapsed().as_secs_f64();
    let (stdout, stderr) = output(g.take());
    eprintln!("signal {sig}: exited after {stop_s:.3} s");
    assert!(status.success(), "exit status {status}; stderr: {stderr}");
    assert!(
        stop_s < 2.0,
        "took {stop_s:.3} s to stop (goal: within 1 s)"
    );
    assert!(
        stdout.contains("end_to_end"),
        "final table missing: {stdout}"
    );
    assert!(stdout.contains("frames: produced"), "{stdout}");
    drop(decisions);
    drop(node);
    iso.assert_clean();
}

#[test]
fn sigint_stops_run_with_table_and_exit_0() {
    stops_on(libc::SIGINT);
}

#[test]
fn sigterm_stops_run_with_table_and_exit_0() {
    stops_on(libc::SIGTERM);
}

fn config_error(toml_text: &str, expect: &[&str]) {
    let iso = Isolation::new("badcfg");
    let dir = std::env::temp_dir().join(format!(
        "dynamo_badcfg_{}_{}",
        std::process::id(),
        iso.file_prefix
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("bad.toml");
    std::fs::write(&file, toml_text).unwrap();
    // Only the file prefix is overridden: the file under test may set the service prefix.
    let mut args = vec![
        "run".to_string(),
        "--frames".into(),
        "10".into(),
        "--config".into(),
        file.display().to_string(),
    ];
    args.extend([
        "--set".to_string(),
        format!("pipeline.iceoryx2_file_prefix=\"{}\"", iso.file_prefix),
    ]);
    let out = dynamo().args(&args).output().expect("run dynamo");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "exit status for {toml_text:?}: {stderr}"
    );
    for e in expect {
        assert!(
            stderr.contains(e),
            "message for {toml_text:?} should name {e:?}: {stderr}"
        );
    }
    assert!(
        out.stdout.is_empty(),
        "nothing may run: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(
        iso.leftover_files().is_empty(),
        "a stage started despite the bad config"
    );
    iso.remove_global_segment();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_configs_exit_2_naming_key_and_value() {
    config_error("[stages.crop]\nbudget_uss = 5000\n", &["budget_uss"]);
    config_error(
        "[stages.infer]\nbudget_us = 0\n",
        &["stages.infer.budget_us", "= 0"],
    );
    config_error(
        "[stages.reach]\ncore = 4096\n",
        &["stages.reach.core", "4096"],
    );
    config_error(
        "[pipeline]\nprefix = \"/\"\n",
        &["pipeline.prefix", "\"/\""],
    );
    config_error("[pipeline]\ncell = \"\"\n", &["pipeline.cell"]);
    config_error("[infer]\nscorer = \"magic\"\n", &["magic"]);
}

#[test]
fn config_print_round_trips_through_check() {
    let out = dynamo().args(["config", "print"]).output().unwrap();
    assert!(out.status.success());
    let dir = std::env::temp_dir().join(format!("dynamo_cfgprint_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("printed.toml");
    std::fs::write(&file, &out.stdout).unwrap();
    let check = dynamo()
        .args(["config", "check", file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn two_runs_at_once_do_not_interfere() {
    let a = Isolation::new("parallel_a");
    let b = Isolation::new("parallel_b");
    let run = |iso: &Isolation, frames: u64| {
        let mut args = vec![
            "run".to_string(),
            "--frames".into(),
            frames.to_string(),
            "--json".into(),
        ];
        args.extend(iso.args());
        args.extend(quick_scene_args());
        Guard::new(spawn(&args))
    };
    let mut ga = run(&a, 40);
    let mut gb = run(&b, 25);
    wait_exit(ga.child(), Duration::from_secs(120), "run a");
    wait_exit(gb.child(), Duration::from_secs(120), "run b");
    for (g, frames, iso) in [(&mut ga, 40u64, &a), (&mut gb, 25, &b)] {
        let (stdout, stderr) = output(g.take());
        let v: serde_json::Value =
            serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout} {stderr}"));
        let f = &v["frames"];
        assert_eq!(f["produced"], frames, "{f}");
        assert_eq!(f["unaccounted"], 0, "{f}");
        let decided = f["decided"].as_u64().unwrap();
        let dropped = f["dropped"].as_u64().unwrap();
        assert_eq!(
            decided + dropped,
            frames,
            "each run sees only its own frames: {f}"
        );
        iso.assert_clean();
    }
}
