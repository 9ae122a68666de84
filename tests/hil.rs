//! `dynamo hil`: passes when every decision meets its deadline and every frame is accounted
//! for; fails, naming the stage, when a stage is artificially slowed past the deadline.
//! (The deadline here is generous so the test checks the harness, not this VM's timing; the
//! 30 Hz / 33 ms run is reported from `dynamo hil --duration 60`.)

mod common;

use common::*;

fn hil(extra: &[&str]) -> (bool, serde_json::Value) {
    hil_for("3", extra)
}

/// Executing on the RTDE emulator (both opt-ins), with a deadline generous enough for the
/// debug build on a loaded machine.
const EXECUTING: [&str; 7] = [
    "--robot",
    "rtde-emulator",
    "--execute",
    "--set",
    "robot.execute=true",
    "--set",
    "pipeline.end_to_end_budget_us=500000",
];

/// [`EXECUTING`] with more arguments.
fn executing(extra: &[&str]) -> Vec<String> {
    EXECUTING
        .iter()
        .chain(extra)
        .map(|s| s.to_string())
        .collect()
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn hil_for(seconds: &str, extra: &[&str]) -> (bool, serde_json::Value) {
    let iso = Isolation::new("hil");
    let mut args: Vec<String> = ["hil", "--duration", seconds, "--json"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.extend(iso.args());
    args.extend(quick_scene_args());
    args.extend(extra.iter().map(|s| s.to_string()));
    let out = dynamo().args(&args).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{e}: {} {}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    iso.assert_clean();
    (out.status.success(), v)
}

#[test]
fn hil_passes_with_a_generous_deadline() {
    let (ok, v) = hil(&["--set", "pipeline.end_to_end_budget_us=500000"]);
    assert!(ok, "{v}");
    assert_eq!(v["passed"], true);
    let c = &v["controller"];
    assert!(c["cycles"].as_u64().unwrap() > 1000, "500 Hz for 3 s: {c}");
    assert!(c["decisions"].as_u64().unwrap() > 30, "{c}");
    assert_eq!(c["late"], 0);
    assert_eq!(
        v["run"]["frames"]["unaccounted"], 0,
        "{}",
        v["run"]["frames"]
    );
}

#[test]
fn hil_fails_naming_the_slow_stage() {
    let (ok, v) = hil(&[
        "--set",
        "pipeline.end_to_end_budget_us=100000",
        "--set",
        "stages.cluster.inject_delay_us=150000",
    ]);
    assert!(!ok, "{v}");
    assert_eq!(v["passed"], false);
    let failures = v["failures"].as_array().unwrap();
    let msg = failures
        .iter()
        .map(|f| f.as_str().unwrap())
        .collect::<Vec<_>>()
        .join("; ");
    assert!(msg.contains("deadline missed"), "{msg}");
    assert!(msg.contains("stage cluster"), "{msg}");
    assert_eq!(
        v["run"]["frames"]["unaccounted"], 0,
        "frames are still accounted: {}",
        v["run"]["frames"]
    );
}

#[test]
fn top_shows_every_stage_of_a_running_pipeline() {
    let iso = Isolation::new("top");
    let mut args = vec!["run".to_string()];
    args.extend(iso.args());
    args.extend(quick_scene_args());
    let mut g = Guard::new(spawn(&args));
    let mut top_args: Vec<String> = ["top", "--count", "4", "--plain"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    top_args.extend(iso.args());
    let out = dynamo().args(&top_args).output().unwrap();
    signal(g.child(), libc::SIGINT);
    wait_exit(g.child(), std::time::Duration::from_secs(10), "dynamo run");
    drop(g);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let last = text.rsplit("dynamo top").next().unwrap();
    for stage in ["capture", "crop", "infer", "cluster", "reach", "end_to_end"] {
        let line = last
            .lines()
            .find(|l| l.starts_with(stage))
            .unwrap_or_else(|| panic!("no {stage} row: {text}"));
        let fields: Vec<&str> = line.split_whitespace().collect();
        assert!(
            fields.len() >= 9,
            "{stage} row has no numbers after 4 refreshes: {line}"
        );
        let rate: f64 = fields[1].parse().unwrap();
        assert!(rate > 1.0, "{stage} rate {rate}");
    }
    iso.assert_clean();
}

#[test]
fn doctor_reports_and_fails_on_what_is_missing() {
    let out = dynamo().args(["doctor", "--json"]).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let whats: Vec<&str> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["what"].as_str().unwrap())
        .collect();
    for w in [
        "SCHED_FIFO",
        "memory locking",
        "malloc keeps freed memory",
        "shared memory mapped up front",
        "CPUs",
        "CPU isolation",
        "inference convolutions",
        "/dev/shm",
    ] {
        assert!(
            whats.iter().any(|x| x.contains(w)),
            "no {w} check: {whats:?}"
        );
    }
}

/// The convolution check follows the CPU, `infer.direct_convolutions`, `winograd` and
/// `avx512`: off is a warning naming tract's plan wherever the kernels could run.
#[test]
fn doctor_says_which_convolutions_inference_runs() {
    use dynamo_grasp::direct_conv::Lanes;
    let cpu = dynamo_grasp::direct_conv::cpu_supported();
    let cpu_avx512 = Lanes::detect(true) == Lanes::Avx512;
    for (direct, winograd, avx512) in [
        (true, true, true),
        (true, false, true),
        (false, true, true),
        (true, true, false),
    ] {
        let v = run_json(&[
            "doctor".into(),
            "--json".into(),
            "--set".into(),
            format!("infer.direct_convolutions={direct}"),
            "--set".into(),
            format!("infer.winograd={winograd}"),
            "--set".into(),
            format!("infer.avx512={avx512}"),
        ]);
        let check = v
            .as_array()
            .unwrap()
            .iter()
            .find(|c| {
                c["what"]
                    .as_str()
                    .unwrap()
                    .contains("inference convolutions")
            })
            .expect("the check is there")
            .clone();
        let found = check["found"].as_str().unwrap();
        let runs_direct = cpu && direct;
        assert_eq!(found.contains(": direct kernels"), runs_direct, "{check}");
        assert_eq!(
            found.contains("Winograd"),
            runs_direct && winograd,
            "{check}"
        );
        assert_eq!(
            found.contains("products in AVX-512 registers"),
            runs_direct && avx512 && cpu_avx512,
            "{check}"
        );
        assert_eq!(
            check["status"],
            if runs_direct { "ok" } else { "warn" },
            "{check}"
        );
    }
}

/// The robot over RTDE: the bridge reads the RTDE emulator's stream (the real protocol, over
/// TCP) onto robot_state, and the decisions plan from it.
#[test]
fn hil_over_rtde_plans_from_the_controllers_stream() {
    let (ok, v) = hil(&[
        "--robot",
        "rtde-emulator",
        "--set",
        "pipeline.end_to_end_budget_us=500000",
    ]);
    assert!(ok, "{v}");
    let b = &v["bridge"];
    assert_eq!(b["connections"], 1, "{b}");
    assert!(b["packages"].as_u64().unwrap() > 500, "500 Hz for 3 s: {b}");
    assert_eq!(b["published"], b["packages"], "{b}");
    assert_eq!(b["faults"], serde_json::json!([]), "{b}");
    let decisions = &v["run"]["decisions"];
    assert!(decisions["grasp"].as_u64().unwrap_or(0) > 0, "{decisions}");
    assert!(decisions.get("robot_state_stale").is_none(), "{decisions}");
}

/// No controller: every decision says the state is stale (no plan from a guessed pose), the
/// pipeline keeps deciding, the bridge keeps retrying, and the run fails naming why.
#[test]
fn hil_without_a_controller_decides_robot_state_stale() {
    let (ok, v) = hil(&[
        "--robot",
        "rtde://127.0.0.1:1",
        "--set",
        "pipeline.end_to_end_budget_us=500000",
    ]);
    assert!(!ok, "{v}");
    let decided = v["run"]["frames"]["decided"].as_u64().unwrap();
    assert!(decided > 30, "{v}");
    assert_eq!(
        v["run"]["decisions"]["robot_state_stale"], decided,
        "{}",
        v["run"]["decisions"]
    );
    let b = &v["bridge"];
    assert_eq!(b["connections"], 0, "{b}");
    assert!(
        b["faults"][0][0] == "connect" && b["faults"][0][1].as_u64().unwrap() >= 2,
        "{b}"
    );
    let failures = v["failures"].to_string();
    assert!(failures.contains("robot_state_stale"), "{failures}");
}

/// Execution, opt-in: the bridge streams the motion to the pre-grasp as servo targets that
/// the emulated arm follows, every 2 ms sample within the joint limits.
#[test]
fn hil_executes_decisions_to_the_pregrasp_within_the_joint_limits() {
    let (ok, v) = hil(&EXECUTING);
    assert!(ok, "{v}");
    let x = &v["bridge"]["execution"];
    assert!(x["reached_pregrasp"].as_u64().unwrap() >= 1, "{x}");
    assert_eq!(x["targets_outside_limits"], 0, "{x}");
    assert!(
        x["capture_to_first_target_us"][0].as_f64().unwrap() > 0.0,
        "{x}"
    );
    let e = &v["emulator"];
    assert!(e["servo_cycles"].as_u64().unwrap() > 100, "{e}");
    // Every servo cycle's joint positions within the configured limits (the verdict checks
    // the same and would have failed the run).
    let cfg = dynamo_rt_config::Config::default();
    let (lo, hi) = cfg.robot.position_limits_rad();
    for k in 0..6 {
        assert!(e["servo_q_min"][k].as_f64().unwrap() >= lo[k], "{e}");
        assert!(e["servo_q_max"][k].as_f64().unwrap() <= hi[k], "{e}");
    }
}

/// The DYNAMO-GRASP push against the emulated arm and EPick: force mode along v from the
/// pre-grasp, f_c while the object slides, the ramp once it rests, the seal when the push
/// reaches the emulated cup's seal force, the retract with the object, the release; every
/// pick's outcome in the picks log, joined to its decision by sequence number.
#[test]
fn hil_pushes_until_the_seal_and_logs_each_picks_outcome() {
    let dir = TempDir::new("hil", "push");
    let picks = dir.join("picks.jsonl");
    let args = executing(&[
        "--gripper",
        "epick-emulator",
        "--picks",
        picks.to_str().unwrap(),
    ]);
    let (ok, v) = hil_for("7", &strs(&args));
    assert!(ok, "{v}");
    let x = &v["bridge"]["execution"];
    assert!(x["pushes"].as_u64().unwrap() >= 1, "{x}");
    assert_eq!(x["targets_outside_limits"], 0, "{x}");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&picks)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(
        lines.len() as u64,
        v["bridge"]["picks_logged"].as_u64().unwrap(),
        "{x}"
    );
    assert_eq!(v["bridge"]["picks_lost"], 0);
    let held: Vec<_> = lines.iter().filter(|p| p["outcome"] == "held").collect();
    assert!(!held.is_empty(), "{lines:?}");
    let cfg = dynamo_rt_config::Config::default();
    let contact = dynamo_rtde::emulator::ContactModel::default();
    let seal = dynamo_epick::emulator::EmulatorConfig::default().seal_force_n;
    for p in held {
        // The cup met the object at the pre-grasp's standoff (plus the spring's give at the
        // contact threshold), the object slid its distance, the seal came at the cup's seal
        // force within the ramp's limit, at the requested vacuum.
        let c = p["contact_travel_m"].as_f64().unwrap();
        assert!((c - cfg.reach.pregrasp_distance_m).abs() < 2e-3, "{p}");
        let moved = p["moved_m"].as_f64().unwrap();
        assert!((moved - contact.slide_m).abs() < 3e-3, "{p}");
        let f = p["seal_force_n"].as_f64().unwrap();
        assert!(f >= seal && f <= cfg.robot.push.max_force_n, "{p}");
        assert!(
            p["vacuum_kpa"].as_f64().unwrap() >= cfg.robot.push.hold_vacuum_kpa,
            "{p}"
        );
        assert!(p["decision_sequence"].as_u64().is_some(), "{p}");
    }
    let e = &v["emulator"];
    assert!(e["push_cycles"].as_u64().unwrap() > 100, "{e}");
    assert!(
        e["max_push_force_n"].as_f64().unwrap() <= 1.5 * cfg.robot.push.max_force_n,
        "{e}"
    );
    let g = &v["gripper_emulator"];
    assert!(g["seals"].as_u64().unwrap() >= 1, "{g}");
    let link = &v["bridge"]["gripper"];
    assert!(link["polls"].as_u64().unwrap() > 50, "{link}");
    assert_eq!(link["faults"], serde_json::json!([]), "{link}");
}

/// A gripper fault (over-temperature, 1 s) early in the run: the push it meets aborts as
/// `gripper_fault` (or, while idle, the decision waits as `gripper_not_ready`); afterwards
/// picks resume.
#[test]
fn a_gripper_fault_is_a_named_abort_and_picks_resume() {
    let args = executing(&[
        "--gripper",
        "epick-emulator",
        "--fault",
        "gripper-fault:8@0.8",
    ]);
    let (_, v) = hil_for("7", &strs(&args));
    let x = &v["bridge"]["execution"];
    let named = x["aborted"].to_string().contains("gripper_fault")
        || x["refused"].to_string().contains("gripper_not_ready");
    assert!(named, "{x}");
    assert!(x["outcomes"].to_string().contains("held"), "{x}");
    assert_eq!(
        v["run"]["frames"]["unaccounted"], 0,
        "{}",
        v["run"]["frames"]
    );
}

/// Nothing moves the arm without both opt-ins, and never without RTDE; a refused command
/// starts nothing (no emulated controller, no service left behind).
#[test]
fn execution_needs_the_flag_and_the_switch() {
    let iso = Isolation::new("optin");
    for (args, needle) in [
        (
            vec!["--robot", "rtde-emulator", "--execute"],
            "robot.execute = false",
        ),
        (
            vec!["--robot", "rtde-emulator", "--set", "robot.execute=true"],
            "--execute not given",
        ),
        (
            vec!["--execute", "--set", "robot.execute=true"],
            "needs --robot rtde://",
        ),
        (
            vec!["--robot", "rtde-emulator", "--picks", "/tmp/never.jsonl"],
            "--picks: records executed picks; it needs --execute",
        ),
    ] {
        let out = dynamo()
            .args(["hil", "--duration", "1"])
            .args(&args)
            .args(iso.args())
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    iso.assert_clean();
}

/// Faults of the controller mid-run: a protective stop makes decisions robot_not_ready and
/// stops a motion, a dropped connection makes them robot_state_stale until the bridge has
/// reconnected; the pipeline keeps deciding every frame and execution resumes.
#[test]
fn controller_faults_end_in_named_statuses_and_the_run_recovers() {
    let args = executing(&["--fault", "protective-stop:300@1", "--fault", "drop@2"]);
    let (_, v) = hil(&strs(&args));
    let d = &v["run"]["decisions"];
    assert!(d["robot_not_ready"].as_u64().unwrap_or(0) > 0, "{d}");
    assert!(d["robot_state_stale"].as_u64().unwrap_or(0) > 0, "{d}");
    assert!(d["grasp"].as_u64().unwrap_or(0) > 0, "{d}");
    assert_eq!(
        v["run"]["frames"]["unaccounted"], 0,
        "{}",
        v["run"]["frames"]
    );
    let b = &v["bridge"];
    assert!(b["connections"].as_u64().unwrap() >= 2, "reconnected: {b}");
    let faults = b["faults"].to_string();
    assert!(
        faults.contains("io") || faults.contains("closed"),
        "{faults}"
    );
    let x = &b["execution"];
    assert!(
        x["started"].as_u64().unwrap() >= 2,
        "execution resumed: {x}"
    );
    let failures = v["failures"].to_string();
    assert!(
        failures.contains("robot_not_ready") && failures.contains("robot_state_stale"),
        "{failures}"
    );
}

/// `dynamo robot state` reads a controller's stream: here `dynamo robot emulate`'s, as a
/// separate process over TCP.
#[test]
fn robot_state_reads_an_emulator_process() {
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let bind = format!("127.0.0.1:{port}");
    let mut emu = Guard::new(spawn(&[
        "robot".into(),
        "emulate".into(),
        "--bind".into(),
        bind.clone(),
        "--drift-ppm".into(),
        "50".into(),
    ]));
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(emu.child().stdout.as_mut().unwrap()),
        &mut line,
    )
    .unwrap();
    assert_eq!(line.trim(), format!("listening on {bind}"));
    let v = run_json(&[
        "robot".into(),
        "state".into(),
        format!("rtde://{bind}"),
        "--samples".into(),
        "1500".into(),
        "--json".into(),
    ]);
    assert_eq!(v["controller"], "5.15.0.0", "{v}");
    assert_eq!(v["robot_mode"], "running");
    assert_eq!(v["safety_status"], "normal");
    // The controller's clock runs 50 ppm fast: the host's runs -50 ppm against it.
    let drift = v["clock_drift_ppm"].as_f64().unwrap();
    assert!((drift + 50.0).abs() < 25.0, "drift {drift} ppm");
    let home = dynamo_rt_config::Config::default().robot.home_pose_rad;
    for k in 0..6 {
        assert!(
            (v["actual_q"][k].as_f64().unwrap() - home[k]).abs() < 1e-12,
            "{v}"
        );
    }
    signal(emu.child(), libc::SIGTERM);
    assert!(wait_exit(emu.child(), std::time::Duration::from_secs(10), "emulator").success());
}

/// The deployment path end to end, over the real protocols: `dynamo run` executing against
/// a separate controller-and-gripper emulator process (RTDE on one port, the EPick's Modbus
/// RTU on another), recording the run and logging each pick; then `dynamo robot dataset`
/// joins picks and recorded frames by sequence number into a `dynamo sim gen` dataset with
/// one labelled cell per pick.
#[test]
fn executed_picks_become_a_labelled_dataset() {
    let (mut emu, arm, epick) = spawn_emulators();
    let dir = TempDir::new("hil", "dataset");
    let (picks, mcap) = (dir.join("picks.jsonl"), dir.join("run.mcap"));
    let iso = Isolation::new("dataset");
    let run = dynamo()
        .args(["run", "--frames", "240"])
        .args(iso.args())
        .args(quick_scene_args())
        .args(["--robot", &format!("rtde://{arm}"), "--execute"])
        .args(["--set", "robot.execute=true"])
        .args(["--gripper", &format!("epick://{epick}")])
        .arg("--picks")
        .arg(&picks)
        .arg("--record")
        .arg(&mcap)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    iso.assert_clean();
    signal(emu.child(), libc::SIGTERM);
    assert!(wait_exit(emu.child(), std::time::Duration::from_secs(10), "emulator").success());
    let logged: Vec<serde_json::Value> = std::fs::read_to_string(&picks)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(logged.iter().any(|p| p["outcome"] == "held"), "{logged:?}");
    let ds = dir.join("ds");
    let made = dynamo()
        .args(["robot", "dataset", "--picks"])
        .arg(&picks)
        .arg("--recording")
        .arg(&mcap)
        .arg("--out")
        .arg(&ds)
        .output()
        .unwrap();
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["format"], "dynamo-sim-dataset/2");
    let entries = m["entries"].as_array().unwrap();
    let held = logged
        .iter()
        .filter(|p| p["outcome"] == "held" && p["abort"].is_null());
    assert_eq!(entries.len(), held.count(), "{m}");
    for e in entries {
        let seq = e["decision_sequence"].as_u64().unwrap();
        let pick = logged
            .iter()
            .find(|p| p["decision_sequence"] == seq)
            .unwrap();
        let label = dynamo_io::npy::read_npy_f32(&ds.join(e["label"].as_str().unwrap())).unwrap();
        let labelled: Vec<(usize, f32)> = label
            .1
            .iter()
            .copied()
            .enumerate()
            .filter(|(_, v)| *v != -100.0)
            .collect();
        assert_eq!(labelled.len(), 1, "one cell per pick");
        let (cell, score) = labelled[0];
        let want_cell = (pick["cell"][0].as_f64().unwrap().round() as usize) * 256
            + pick["cell"][1].as_f64().unwrap().round() as usize;
        assert_eq!(cell, want_cell);
        let moved = pick["moved_m"].as_f64().unwrap();
        assert!(
            (score as f64 - (1.0 - moved)).abs() < 1e-6,
            "{score} vs {moved}"
        );
        let input = dynamo_io::npy::read_npy_f32(&ds.join(e["input"].as_str().unwrap())).unwrap();
        assert_eq!(input.0, vec![4, 256, 256]);
        // The crop found the target again: its mask channel is not empty.
        let target_cells = input.1[3 * 65536..].iter().filter(|m| **m == 1.0).count();
        assert!(target_cells > 100, "{target_cells} target cells");
    }
}
