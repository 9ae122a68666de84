//! The Python side: an independent HdrHistogram implementation reads `dynamo run --hlog`
//! logs and finds the same p99 as the run's table; the Python camera-driver example
//! round-trips frames through a running pipeline; the Table 3.4 order analysis
//! (tools/train/order_power.py) gives the known chances of made-up tables. The PyPI packages of
//! tools/python/requirements.txt are installed into target/python-deps on first use.

mod common;

use common::*;
use std::process::Command;
use std::time::Duration;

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

/// The RTDE emulator read by an independent RTDE implementation (PyPI ur-rtde): every joint
/// value it receives is the emulator's motion at the package's own timestamp.
#[test]
fn ur_rtde_reads_the_emulators_stream() {
    let deps = python_deps();
    // ur_rtde connects to port 30004 only.
    let mut emu = Guard::new(spawn(&[
        "robot".into(),
        "emulate".into(),
        "--bind".into(),
        "127.0.0.1:30004".into(),
        "--motion".into(),
        "sine".into(),
        "--amplitude-rad".into(),
        "0.2".into(),
        "--frequency-hz".into(),
        "0.5".into(),
    ]));
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(emu.child().stdout.as_mut().unwrap()),
        &mut line,
    )
    .unwrap();
    assert_eq!(
        line.trim(),
        "listening on 127.0.0.1:30004",
        "emulator: {line:?}"
    );
    let out = Command::new("python3")
        .arg(repo().join("tools/python/ur_rtde_reader.py"))
        .args(["--samples", "300"])
        .env("PYTHONPATH", &deps)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "ur_rtde reader: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let home = dynamo_rt_config::Config::default().robot.home_pose_rad;
    let rows: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 300);
    for r in &rows {
        let t = r["timestamp"].as_f64().unwrap();
        for k in 0..6 {
            let q = r["actual_q"][k].as_f64().unwrap();
            let want = dynamo_rtde::emulator::sine_position(home[k], k, 0.2, 0.5, t);
            assert!(
                (q - want).abs() < 1e-12,
                "joint {k} at t {t}: {q} vs {want}"
            );
        }
        assert_eq!(r["robot_mode"], 7, "running");
        assert_eq!(r["safety_mode"], 1, "normal");
    }
    signal(emu.child(), libc::SIGTERM);
    let st = wait_exit(emu.child(), Duration::from_secs(10), "emulator");
    assert!(st.success());
}

/// Read one line from a child's stdout.
fn first_line(child: &mut std::process::Child) -> String {
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.stdout.as_mut().unwrap()),
        &mut line,
    )
    .unwrap();
    line.trim().to_string()
}

/// PyPI pymodbus, an independent Modbus RTU implementation, as the master against the
/// emulated EPick (`dynamo robot emulate --epick`): activation, the status, a grip with
/// nothing under the cup, an address the gripper lacks; our client then reads the same
/// settled registers.
#[test]
fn pymodbus_drives_the_emulated_epick() {
    let deps = python_deps();
    let (mut emu, _, addr) = spawn_emulators();
    let port = addr.rsplit(':').next().unwrap();
    let run = Command::new("python3")
        .arg(repo().join("tools/python/epick_reference.py"))
        .args(["client", port])
        .env("PYTHONPATH", &deps)
        .output()
        .expect("python3 runs");
    assert!(
        run.status.success(),
        "pymodbus client: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    let rows: Vec<serde_json::Value> = String::from_utf8_lossy(&run.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let regs = |step: &str| -> [u16; 3] {
        let r = rows.iter().find(|r| r["step"] == step).unwrap();
        std::array::from_fn(|k| r["registers"][k].as_u64().unwrap() as u16)
    };
    let activated = dynamo_epick::EpickStatus::from_registers(&regs("activated"));
    assert!(activated.is_operational(), "{activated:?}");
    assert_eq!(activated.pressure_kpa, 100);
    let gripping = dynamo_epick::EpickStatus::from_registers(&regs("gripping"));
    assert_eq!(gripping.pressure_request_kpa, 40);
    assert_eq!(gripping.actuator, dynamo_epick::Actuator::Gripping);
    assert_eq!(gripping.object, dynamo_epick::ObjectDetection::Regulating);
    let bad = rows.iter().find(|r| r["step"] == "bad_address").unwrap();
    assert_eq!(bad["exception"], 2, "illegal data address: {bad}");
    // Our client reads what pymodbus read once the pressure settled.
    let mut c = dynamo_epick::EpickClient::connect(&addr, 9, Duration::from_secs(1)).unwrap();
    let ours = c.status().unwrap();
    assert_eq!(
        ours,
        dynamo_epick::EpickStatus::from_registers(&regs("settled"))
    );
    assert_eq!(ours.pressure_kpa, 98, "{ours:?}");
    signal(emu.child(), libc::SIGTERM);
    let st = wait_exit(emu.child(), Duration::from_secs(10), "emulator");
    assert!(st.success());
}

/// Our EPick client against a gripper that pymodbus serves (RTU frames over TCP, slave 9,
/// status echoing the action registers): the activation handshake and a grip request
/// decoded by an independent implementation.
#[test]
fn our_epick_client_drives_a_pymodbus_gripper() {
    let deps = python_deps();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut server = Guard::new(
        Command::new("python3")
            .arg(repo().join("tools/python/epick_reference.py"))
            .args(["gripper", &port.to_string()])
            .env("PYTHONPATH", &deps)
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    assert!(first_line(server.child()).contains("listening"));
    let addr = format!("127.0.0.1:{port}");
    let t0 = std::time::Instant::now();
    let mut c = loop {
        match dynamo_epick::EpickClient::connect(&addr, 9, Duration::from_secs(1)) {
            Ok(c) => break c,
            Err(e) if t0.elapsed() < Duration::from_secs(10) => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => panic!("{e}"),
        }
    };
    let s = c.status().unwrap();
    assert!(!s.is_operational(), "{s:?}");
    let s = c.activate(Duration::from_secs(3)).unwrap();
    assert!(
        s.is_operational() && s.mode == dynamo_epick::registers::Mode::Advanced,
        "{s:?}"
    );
    c.request(&dynamo_epick::EpickRequest::grip(60.0, 15.0, 2.0))
        .unwrap();
    let s = c.status().unwrap();
    assert!(s.regulating, "{s:?}");
    assert_eq!((s.pressure_request_kpa, s.pressure_kpa), (40, 40), "{s:?}");
    signal(server.child(), libc::SIGTERM);
    let _ = wait_exit(server.child(), Duration::from_secs(10), "pymodbus gripper");
}

/// `dynamo bench pipeline --vs-python`: both sides run on the shared sample, every stage has
/// its Python counterpart's numbers, and the Python stack (sklearn DBSCAN) picks the same grasp
/// cells from our map as our selection does: the comparison times the same work.
#[test]
fn bench_pipeline_vs_python_times_both_stacks_on_the_same_frame() {
    let deps = python_deps();
    let iso = Isolation::new("vspy");
    let sample = shared_dir().join("data/dynamo-grasp-samples/single");
    let args = iso.with(&[
        "bench",
        "pipeline",
        "--vs-python",
        "--frames",
        "15",
        "--json",
        "--sample",
        sample.to_str().unwrap(),
    ]);
    let v = run_json_env(
        &args,
        &[
            ("PYTHONPATH", deps.as_os_str()),
            ("DYNAMO_PYTHON", "python3".as_ref()),
        ],
    );
    let rows = v["rows"].as_array().unwrap();
    for stage in ["crop", "infer", "cluster", "reach", "end to end"] {
        let r = rows
            .iter()
            .find(|r| r["stage"].as_str().unwrap().starts_with(stage))
            .unwrap_or_else(|| panic!("no row {stage}: {v}"));
        assert!(r["pipeline_p50_us"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["python_p50_us"].as_f64().unwrap() > 0.0, "{r}");
    }
    assert_eq!(v["pipeline"]["frames"]["unaccounted"], 0, "{v}");
    // The Python loop is paced as the pipeline's replay is: a frame every 1/30 s.
    assert_eq!(v["python"]["rate_hz"].as_f64(), Some(30.0), "{v}");
    let ours = &v["our_cells_on_pipeline_map"];
    let theirs: Vec<&serde_json::Value> = v["python"]["cluster_on_pipeline_maps"]["candidates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| &c["cell"])
        .collect();
    assert!(!theirs.is_empty(), "{v}");
    assert_eq!(&ours[0], theirs[0], "best grasp cell: ours vs sklearn's");
    let solution = v["python"]["first_frame"]["ik"].as_array();
    assert_eq!(
        solution.map(|s| s.len()),
        Some(6),
        "ur-analytic-ik solved: {v}"
    );
    iso.assert_clean();
}

/// Writes an eval-scenes.csv with the five Table 3.4 methods' successes per scene (the
/// columns `tools/train/order_power.py` reads; `dynamo eval` writes more).
fn write_scenes_csv(path: &std::path::Path, rows: &[[u32; 5]]) {
    let methods = ["model", "model-msr", "model-no-penalty", "seal", "centroid"];
    let mut text = String::from("index,seed");
    for m in methods {
        text.push_str(&format!(",{m}_successes"));
    }
    text.push('\n');
    for (i, r) in rows.iter().enumerate() {
        text.push_str(&format!("{i},{}", 9_000_000 + i));
        for k in r {
            text.push_str(&format!(",{k}"));
        }
        text.push('\n');
    }
    std::fs::write(path, text).unwrap();
}

/// The standard normal's distribution function (Abramowitz and Stegun 7.1.26, |error| below
/// 1.5e-7).
fn normal_cdf(z: f64) -> f64 {
    let x = z.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x);
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-x * x).exp();
    0.5 * (1.0 + erf.copysign(z))
}

fn order_power(args: &[&std::ffi::OsStr]) -> std::process::Output {
    Command::new("python3")
        .arg(repo().join("tools/train/order_power.py"))
        .args(args)
        .output()
        .expect("python3 runs")
}

/// order_power.py's JSON for the table `csv` with the further arguments `args`; it must
/// succeed.
fn order_power_json(csv: &std::path::Path, args: &[&str]) -> serde_json::Value {
    let mut all: Vec<&std::ffi::OsStr> = vec![csv.as_os_str(), "--json".as_ref()];
    all.extend(args.iter().map(std::ffi::OsStr::new));
    let out = order_power(&all);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The order's chance for methods that are exchangeable (every scene's results appear under
/// all 120 orderings of the methods): each strict order of five is equally likely, 1/120,
/// and each pair is a coin toss. Methods that differ by whole grasps on every scene (no
/// scene-to-scene spread in the differences) show their order always.
#[test]
fn order_power_matches_exchangeable_and_certain_orders() {
    let dir = std::env::temp_dir().join(format!("dynamo_order_power_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let base: [[u32; 5]; 4] = [
        [5, 4, 3, 1, 0],
        [2, 2, 5, 4, 1],
        [5, 5, 5, 0, 3],
        [1, 0, 4, 4, 2],
    ];
    let mut perms = Vec::new();
    for code in 0..5u32.pow(5) {
        let p: Vec<usize> = (0..5).map(|i| (code / 5u32.pow(i) % 5) as usize).collect();
        let mut seen = [false; 5];
        if p.iter().all(|&i| !std::mem::replace(&mut seen[i], true)) {
            perms.push(p);
        }
    }
    assert_eq!(perms.len(), 120);
    let exchangeable: Vec<[u32; 5]> = base
        .iter()
        .flat_map(|b| perms.iter().map(move |p| std::array::from_fn(|j| b[p[j]])))
        .collect();
    let csv = dir.join("exchangeable.csv");
    write_scenes_csv(&csv, &exchangeable);
    let v = order_power_json(&csv, &["--set-scenes", "260", "--bootstrap", "3000"]);
    let measured = &v["hypotheses"]["measured"]["sets"]["260"];
    let one = measured["one_set"].as_f64().unwrap();
    // 100 000 draws: the estimate's standard error at 1/120 is 0.0003.
    assert!(
        (one - 1.0 / 120.0).abs() < 0.0015,
        "P(order) {one}, expected 1/120: {v}"
    );
    for p in measured["pairs"].as_array().unwrap() {
        let p = p.as_f64().unwrap();
        assert!(
            (p - 0.5).abs() < 1e-9,
            "a pair of exchangeable methods: {p}, expected 0.5"
        );
    }
    // The thesis' rates on the same (wide) spread: every gap positive, far more likely than
    // chance but not certain.
    let thesis = v["hypotheses"]["thesis"]["sets"]["260"]["one_set"]
        .as_f64()
        .unwrap();
    assert!(
        thesis > 10.0 * one && thesis < 0.9,
        "P(order | thesis' rates) {thesis}"
    );
    // Resampled sets agree with the normal approximation: 3 000 sets give a standard error of
    // 0.0017 at 1/120 and 0.008 at the thesis' rates.
    let boot = |h: &str| {
        v["hypotheses"][h]["sets"]["260"]["one_set_bootstrap"]
            .as_f64()
            .unwrap()
    };
    assert!(
        (boot("measured") - 1.0 / 120.0).abs() < 0.007,
        "bootstrap P(order) {}",
        boot("measured")
    );
    assert!(
        (boot("thesis") - thesis).abs() < 0.04,
        "bootstrap {} against normal {thesis}",
        boot("thesis")
    );
    // Each pair's chance is the normal one of a 260-scene mean of the per-scene
    // differences: Full - MSR's gap 1.30 points over its standard error.
    let d: Vec<f64> = exchangeable
        .iter()
        .map(|r| (r[0] as f64 - r[1] as f64) / 5.0)
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (d.len() - 1) as f64;
    let z = (0.8805 - 0.8675) / (var / 260.0).sqrt();
    let expected = normal_cdf(z);
    let pair = v["hypotheses"]["thesis"]["sets"]["260"]["pairs"][0]
        .as_f64()
        .unwrap();
    assert!(
        (pair - expected).abs() < 1e-4,
        "P(Full > MSR | thesis' rates) {pair}, expected {expected}"
    );

    // Method j scores 4 - j grasps more than the last on every scene: certain.
    let ordered: Vec<[u32; 5]> = (0..40)
        .map(|i| std::array::from_fn(|j| (i % 2) + 4 - j as u32))
        .collect();
    let csv = dir.join("ordered.csv");
    write_scenes_csv(&csv, &ordered);
    let v = order_power_json(&csv, &["--bootstrap", "50"]);
    for n in ["260", "2000"] {
        let set = &v["hypotheses"]["measured"]["sets"][n];
        assert_eq!(set["one_set"].as_f64(), Some(1.0), "{n} scenes: {v}");
        assert_eq!(
            set["two_disjoint_sets"].as_f64(),
            Some(1.0),
            "{n} scenes: {v}"
        );
        assert_eq!(
            set["one_set_bootstrap"].as_f64(),
            Some(1.0),
            "{n} scenes: {v}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A table without one of the five methods, or a count above the grasps per scene, is
/// refused with the column and value named, not analysed.
#[test]
fn order_power_refuses_bad_tables() {
    let dir = std::env::temp_dir().join(format!("dynamo_order_power_bad_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join("too_many.csv");
    write_scenes_csv(&csv, &[[5, 4, 3, 2, 1], [7, 4, 3, 2, 1]]);
    let out = order_power(&[csv.as_os_str()]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("model_successes 7 outside 0..5"), "{err}");
    let csv = dir.join("no_centroid.csv");
    std::fs::write(&csv, "index,seed,model_successes,model-msr_successes,model-no-penalty_successes,seal_successes\n0,1,5,5,5,5\n").unwrap();
    let out = order_power(&[csv.as_os_str()]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no column centroid_successes"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
