//! The simulator as a user runs it: deterministic sharded datasets, merge, `sim show`,
//! `eval` outputs, and start-up errors that name the problem.

mod common;

use common::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn tmpdir(name: &str) -> TempDir {
    TempDir::new("sim", name)
}

fn run_ok(args: &[&str]) -> String {
    let out = dynamo().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Run a command that must be refused at start-up (exit 2); its stderr.
fn refused(args: &[&str]) -> String {
    let out = dynamo().args(args).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{args:?}");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `dynamo sim gen --scenes N --seed S --quiet --out OUT` plus `extra` arguments.
fn gen(out: &Path, scenes: usize, seed: u64, extra: &[&str]) {
    let (n, s) = (scenes.to_string(), seed.to_string());
    let mut args = vec!["sim", "gen", "--scenes", &n, "--seed", &s, "--quiet"];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--out", out.to_str().unwrap()]);
    run_ok(&args);
}

/// FNV-1a of every file under `dir` by relative path (byte-level determinism check).
fn hashes(dir: &Path) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let mut h: u64 = 0xcbf2_9ce4_8422_2325;
                for b in std::fs::read(&p).unwrap() {
                    h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
                }
                out.insert(p.strip_prefix(dir).unwrap().display().to_string(), h);
            }
        }
    }
    out
}

#[test]
fn same_seed_and_shard_give_byte_identical_datasets_and_shards_merge_to_the_whole() {
    let root = tmpdir("determinism");
    let (a, b, whole) = (root.join("a"), root.join("b"), root.join("whole"));
    for d in [&a, &b] {
        for shard in ["0/2", "1/2"] {
            gen(d, 4, 77, &["--shard", shard, "--jobs", "2"]);
        }
    }
    let (ha, hb) = (hashes(&a), hashes(&b));
    assert_eq!(ha.len(), 2 + 4 * 2, "{ha:?}");
    assert_eq!(ha, hb, "two runs of the same seed and shards differ");
    // One process, one thread, no shards: the same scene files and, once merged, the same
    // entries.
    gen(&whole, 4, 77, &["--jobs", "1"]);
    let hw = hashes(&whole);
    for (k, v) in &hw {
        if k.starts_with("scenes") {
            assert_eq!(
                ha.get(k),
                Some(v),
                "{k} differs between sharded and whole runs"
            );
        }
    }
    let merged = run_ok(&["sim", "merge", a.to_str().unwrap()]);
    assert!(merged.contains("4 scenes"), "{merged}");
    let read = |p: PathBuf| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    let (m_a, m_w) = (
        read(a.join("manifest.json")),
        read(whole.join("manifest.json")),
    );
    assert_eq!(m_a["entries"], m_w["entries"]);
    assert_eq!(m_a["seed_range"], serde_json::json!([77, 81]));
    // Labels: -100 except at the grasps listed, which hold their scores.
    let entry = &m_w["entries"][0];
    let label = whole.join(entry["label"].as_str().unwrap());
    let bytes = std::fs::read(label).unwrap();
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize + 10;
    let vals: Vec<f32> = bytes[header_len..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(vals.len(), 256 * 256);
    let labelled = vals.iter().filter(|&&v| v != -100.0).count();
    let grasps = entry["grasps"].as_array().unwrap();
    assert_eq!(labelled, grasps.len());
    for g in grasps {
        let (r, c) = (
            g["cell"][0].as_u64().unwrap(),
            g["cell"][1].as_u64().unwrap(),
        );
        let v = vals[(r * 256 + c) as usize];
        assert!((v as f64 - g["score"].as_f64().unwrap()).abs() < 1e-6);
        assert!((0.0..=1.0).contains(&v));
        assert_eq!(v > 0.0, g["outcome"] == "success");
    }
    // A missing shard is named.
    std::fs::remove_file(b.join("manifest-001-of-002.json")).unwrap();
    let out = dynamo()
        .args(["sim", "merge", b.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing shards [1] of 2"));
    let _ = std::fs::remove_dir_all(root);
}

#[test]
fn bad_simulator_parameters_and_shards_fail_before_any_scene() {
    let root = tmpdir("badargs");
    let sim = root.join("sim.toml");
    std::fs::write(&sim, "[sim]\npush_gain_n_s_per_m = 0.0\n").unwrap();
    let out = dynamo()
        .args(["sim", "gen", "--scenes", "2", "--out"])
        .arg(root.join("ds"))
        .arg("--sim")
        .arg(&sim)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("sim.push_gain_n_s_per_m = 0"), "{err}");
    assert!(!root.join("ds").exists(), "nothing may be written");
    let out = dynamo()
        .args(["sim", "gen", "--scenes", "2", "--shard", "2/2", "--out"])
        .arg(root.join("ds"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--shard \"2/2\""));
    // Evaluation seeds overlapping a training dataset are refused.
    gen(&root.join("train"), 1, 500, &[]);
    let ev = root.join("ev");
    let train = root.join("train");
    let err = refused(&[
        "eval",
        "--scenes",
        "3",
        "--seed",
        "499",
        "--train-dataset",
        train.to_str().unwrap(),
        "--out",
        ev.to_str().unwrap(),
    ]);
    assert!(err.contains("overlap the training seeds 500..501"), "{err}");
    // A model method with a broken model fails before any scene.
    let bad = root.join("bad.onnx");
    std::fs::write(&bad, b"not a model").unwrap();
    let err = refused(&[
        "eval",
        "--scenes",
        "3",
        "--methods",
        "seal,model",
        "--model",
        bad.to_str().unwrap(),
        "--out",
        ev.to_str().unwrap(),
    ]);
    assert!(
        err.contains("method model") && err.contains("bad.onnx"),
        "{err}"
    );
    // So does an ablation given a broken file; a file for a method without a model, or
    // without its method, is refused too.
    let ablation = format!("model-msr={}", bad.display());
    for (args, expected) in [
        (
            vec!["--methods", "seal,model-msr", "--model-file", &ablation],
            "method model-msr",
        ),
        (
            vec!["--model-file", "seal=x.onnx"],
            "\"seal\" runs no learned model",
        ),
        (vec!["--model-file", "model-msr"], "expected METHOD=PATH"),
    ] {
        let mut all = vec!["eval", "--scenes", "3", "--out", ev.to_str().unwrap()];
        all.extend(args);
        let err = refused(&all);
        assert!(err.contains(expected), "{all:?}: {err}");
    }
    let _ = std::fs::remove_dir_all(root);
}

/// `dynamo eval` of `methods` on 3 scenes from `seed`, 2 grasps each, into `out`; its
/// stdout.
fn eval_3_scenes(methods: &str, seed: &str, extra: &[&str], out: &Path) -> String {
    let mut args = vec![
        "eval",
        "--scenes",
        "3",
        "--grasps",
        "2",
        "--methods",
        methods,
    ];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--seed", seed, "--quiet", "--out", out.to_str().unwrap()]);
    run_ok(&args)
}

/// Per method, every attempt's (scene, attempt, pixel, outcome) in `eval-attempts.jsonl`.
fn attempts_by_method(out: &Path) -> BTreeMap<String, Vec<String>> {
    let text = std::fs::read_to_string(out.join("eval-attempts.jsonl")).unwrap();
    let mut by: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for line in text.lines() {
        let j: serde_json::Value = serde_json::from_str(line).unwrap();
        let key = format!(
            "{} {} {} {}",
            j["scene"], j["attempt"], j["pixel"], j["result"]["outcome"]
        );
        by.entry(j["method"].as_str().unwrap().to_string())
            .or_default()
            .push(key);
    }
    by
}

#[test]
fn model_file_replaces_an_ablations_model_on_the_same_scenes_and_noise() {
    // model-msr given the shipped Dyn(Full) file decides and scores exactly as `model`
    // (the built-in Dyn(Full)); another network, the built-in w/o PEN beside them, picks
    // other pixels on the same scenes, so the equality says the file was used.
    let root = tmpdir("model-file");
    let out = root.join("ev");
    let full = repo().join("models/dynamo_grasp_fast.onnx");
    let file = format!("model-msr={}", full.display());
    let text = eval_3_scenes(
        "model,model-msr,model-no-penalty",
        "9000000",
        &["--model-file", &file],
        &out,
    );
    assert!(
        text.contains(&format!(
            "`model-msr` runs the model in `{}`",
            full.display()
        )),
        "{text}"
    );
    let by = attempts_by_method(&out);
    assert_eq!(by["model"].len(), 6);
    assert_eq!(by["model-msr"], by["model"]);
    assert_ne!(by["model-no-penalty"], by["model"]);
    let _ = std::fs::remove_dir_all(root);
}

#[test]
fn the_seal_filter_is_stated_in_the_table_and_leaves_the_baselines_picks_alone() {
    // `cluster.seal_filter_min` filters a learned model's map only: centroid decides and
    // scores exactly as without it, and eval.md names the setting (and names none without).
    let root = tmpdir("seal-filter");
    let (plain, filtered) = (root.join("plain"), root.join("filtered"));
    let text = eval_3_scenes("centroid,model", "9000000", &[], &plain);
    assert!(!text.contains("Settings other than"), "{text}");
    let text = eval_3_scenes(
        "centroid,model",
        "9000000",
        &["--set", "cluster.seal_filter_min=0.1"],
        &filtered,
    );
    assert!(
        text.contains(
            "Settings other than the built-in defaults: `cluster.seal_filter_min = 0.1`."
        ),
        "{text}"
    );
    let md = std::fs::read_to_string(filtered.join("eval.md")).unwrap();
    assert!(md.contains("`cluster.seal_filter_min = 0.1`"), "{md}");
    let (a, b) = (attempts_by_method(&plain), attempts_by_method(&filtered));
    assert_eq!(a["centroid"].len(), 6);
    assert_eq!(a["centroid"], b["centroid"]);
    let _ = std::fs::remove_dir_all(root);
}

#[test]
fn eval_writes_the_table_csv_and_chart_and_show_draws_an_attempt() {
    let root = tmpdir("eval");
    let out = root.join("ev");
    // Scenes 206-208 of the default evaluation set: centroid's picks alone have reach
    // refusals and tool collisions (whatever the shipped model picks), for the causes
    // below the table.
    let text = eval_3_scenes("centroid,seal,model", "9000206", &[], &out);
    for m in ["centroid", "seal", "model"] {
        assert!(text.contains(&format!("| {m} |")), "{text}");
    }
    let csv = std::fs::read_to_string(out.join("eval.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 4, "{csv}");
    let first_rate: f64 = rows[1].split(',').nth(6).unwrap().parse().unwrap();
    for (i, row) in rows[1..].iter().enumerate() {
        let f: Vec<&str> = row.split(',').collect();
        assert_eq!(f[4], "6", "3 scenes x 2 grasps: {row}");
        let rate: f64 = f[6].parse().unwrap();
        let successes: f64 = f[5].parse().unwrap();
        assert!((rate - successes / 6.0).abs() < 1e-6, "{row}");
        // The paired difference against the first method is the difference of the means
        // (same scenes); the first method has none.
        if i == 0 {
            assert_eq!((f[9], f[10]), ("", ""), "{row}");
        } else {
            let diff: f64 = f[9].parse().unwrap();
            assert!((diff - (rate - first_rate)).abs() < 1e-5, "{row}");
            assert!(f[10].parse::<f64>().unwrap() >= 0.0, "{row}");
        }
        // Outcome counts add up to the picks.
        let sum: u64 = f[11..].iter().map(|x| x.parse::<u64>().unwrap()).sum();
        assert_eq!(sum, 6, "{row}");
    }
    // The causes listed under the table account for every refusal and collision.
    let md = std::fs::read_to_string(out.join("eval.md")).unwrap();
    let (mut all_reach, mut all_sweep) = (0, 0);
    for row in &rows[1..] {
        let f: Vec<&str> = row.split(',').collect();
        let column = |i: usize| f[i].parse::<u64>().unwrap();
        let (collision, unreachable, arm_collision) = (column(12), column(13), column(14));
        let causes = md
            .lines()
            .find_map(|l| l.strip_prefix(&format!("- {}: ", f[0])))
            .unwrap_or_else(|| panic!("no causes line for {}: {md}", f[0]));
        let (mut reach, mut sweep_collisions) = (0, 0);
        for cause in causes.split(", ").filter(|c| !c.is_empty()) {
            let (what, n) = cause.rsplit_once(' ').unwrap();
            let n: u64 = n.parse().unwrap();
            if what.starts_with("reach: ") {
                reach += n;
            } else if what.starts_with("sweep: collision ") {
                sweep_collisions += n;
            }
        }
        assert_eq!(reach, unreachable + arm_collision, "{row}: {causes}");
        assert_eq!(sweep_collisions, collision, "{row}: {causes}");
        (all_reach, all_sweep) = (all_reach + reach, all_sweep + sweep_collisions);
    }
    assert!(all_reach > 0 && all_sweep > 0, "{md}");
    let png = std::fs::read(out.join("eval.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert_eq!(
        std::fs::read_to_string(out.join("eval-scenes.csv"))
            .unwrap()
            .lines()
            .count(),
        4
    );
    // One grasp as a picture, at the first labelled pixel of a one-scene dataset whose
    // attempt reached the physics (a push to trace).
    gen(&root.join("ds"), 1, 42, &[]);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("ds/manifest.json")).unwrap())
            .unwrap();
    let g = m["entries"][0]["grasps"]
        .as_array()
        .unwrap()
        .iter()
        .find(|g| g["steps"].as_u64().unwrap() > 0)
        .expect("a pushed grasp in scene 42");
    let (u, v) = (
        g["pixel"][0].as_f64().unwrap(),
        g["pixel"][1].as_f64().unwrap(),
    );
    let png_path = root.join("show.png");
    let (u, v) = (format!("{u}"), format!("{v}"));
    let j = show_json("42", (&u, &v), &[], &png_path);
    assert_eq!(j["cell"], g["cell"], "the pixel maps back to its cell");
    assert_eq!(
        j["result"]["outcome"], g["outcome"],
        "show replays the labelled attempt"
    );
    // The push at 60 Hz: every 4th 240 Hz step, in time order, with the target's position.
    let traced = j["steps_traced"].as_u64().unwrap() as usize;
    let trace = j["trace_60hz"].as_array().unwrap();
    assert!(traced > 0, "{j}");
    assert_eq!(trace.len(), traced.div_ceil(4), "{j}");
    for w in trace.windows(2) {
        let dt = w[1]["t_s"].as_f64().unwrap() - w[0]["t_s"].as_f64().unwrap();
        assert!((dt - 1.0 / 60.0).abs() < 1e-4, "60 Hz samples: dt {dt}");
    }
    for s in trace {
        let sd = s["s_deform"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&sd), "{s}");
        assert!(s["force_n"].as_f64().unwrap() >= 0.0, "{s}");
        assert_eq!(s["target_position_m"].as_array().unwrap().len(), 3, "{s}");
    }
    assert_eq!(&std::fs::read(&png_path).unwrap()[1..4], b"PNG");
    let _ = std::fs::remove_dir_all(root);
}

/// `sim show --json` of one grasp of scene `seed` at pixel (u, v), with `extra` arguments.
fn show_json(seed: &str, (u, v): (&str, &str), extra: &[&str], png: &Path) -> serde_json::Value {
    let mut args = vec!["sim", "show", "--seed", seed, "--point", u, v, "--json"];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--out", png.to_str().unwrap()]);
    serde_json::from_str(&run_ok(&args)).unwrap()
}

#[test]
fn the_originals_first_contact_judgement_fails_a_push_that_only_seals_later() {
    // A grasp of the 50-scene mix (docs/simulator.md, deviations): the cup first touches
    // where nothing seals (S_deform 0) and the contact becomes sealable as the push goes on.
    // The thesis' continuous judgement seals it; the original's, from the first contact
    // only, never asks for a force it can reach and times out.
    let root = tmpdir("judgement");
    let sim = root.join("first-contact.toml");
    std::fs::write(&sim, "[sim]\nseal_judgement = \"first-contact\"\n").unwrap();
    let png = root.join("show.png");
    let point = ("320.26678", "295.88168");
    let continuous = show_json("3000000", point, &[], &png);
    let first = show_json("3000000", point, &["--sim", sim.to_str().unwrap()], &png);
    let trace = |j: &serde_json::Value| j["trace_60hz"].as_array().unwrap().clone();
    let s_at = |j: &serde_json::Value, i: usize| trace(j)[i]["s_deform"].as_f64().unwrap();
    assert_eq!(continuous["result"]["outcome"], "success", "{continuous}");
    assert_eq!(first["result"]["outcome"], "timeout", "{first}");
    assert!(
        s_at(&continuous, 0) <= 0.1 && s_at(&first, 0) <= 0.1,
        "the first contact cannot seal"
    );
    // Continuous: it sealed on a sealable contact. First contact: no force was ever asked.
    assert!(
        continuous["result"]["s_deform"].as_f64().unwrap() > 0.1,
        "{continuous}"
    );
    assert!(trace(&first)
        .iter()
        .all(|t| t["required_n"].as_f64().unwrap() == 0.0));
    assert!(
        trace(&first)
            .iter()
            .any(|t| t["s_deform"].as_f64().unwrap() > 0.1),
        "the contact does become sealable under the frozen judgement too"
    );
    let _ = std::fs::remove_dir_all(root);
}

#[test]
fn angle_trials_label_the_best_approach_and_show_draws_the_predicted_one() {
    let root = tmpdir("angles");
    let sim = root.join("sim.toml");
    std::fs::write(&sim, "[sim]\nangle_every = 6\nangle_tilt_deg = 15.0\n").unwrap();
    let ds = root.join("ds");
    gen(&ds, 1, 42, &["--sim", sim.to_str().unwrap()]);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("manifest.json")).unwrap()).unwrap();
    let e = &m["entries"][0];
    let (shape, angle) =
        dynamo_io::npy::read_npy_f32(&ds.join(e["angle"].as_str().unwrap())).unwrap();
    assert_eq!(shape, [3, 256, 256]);
    let (_, label) = dynamo_io::npy::read_npy_f32(&ds.join(e["label"].as_str().unwrap())).unwrap();
    let grasps = e["grasps"].as_array().unwrap();
    let cells = 256 * 256;
    let (mut tried, mut tilted_best) = (0, 0);
    for (k, g) in grasps.iter().enumerate() {
        let cell =
            g["cell"][0].as_u64().unwrap() as usize * 256 + g["cell"][1].as_u64().unwrap() as usize;
        let score = g["score"].as_f64().unwrap() as f32;
        assert_eq!(label[cell], score, "the label map keeps the normal's score");
        let Some(trials) = g["angle_trials"].as_array() else {
            assert_eq!(angle[cell], -100.0, "grasp {k}: no trials, no angle label");
            continue;
        };
        tried += 1;
        assert_eq!(trials.len(), 4, "four tilts beside the normal");
        let tilt = 15f32.to_radians();
        let mut best = (score, 0.0f32, 0.0f32);
        for t in trials {
            let (r, p) = (
                t["roll_rad"].as_f64().unwrap() as f32,
                t["pitch_rad"].as_f64().unwrap() as f32,
            );
            assert!(((r.abs() + p.abs()) - tilt).abs() < 1e-6, "{t}");
            let s = t["score"].as_f64().unwrap() as f32;
            if s > best.0 {
                best = (s, r, p);
            }
        }
        tilted_best += ((best.1, best.2) != (0.0, 0.0)) as usize;
        assert_eq!(
            (angle[cell], angle[cells + cell], angle[2 * cells + cell]),
            best,
            "grasp {k}: the best trial, the normal winning ties"
        );
    }
    let expect = grasps.len().div_ceil(6);
    assert_eq!(tried, expect, "every 6th of {} candidates", grasps.len());
    println!("{tried} points tried at 5 angles, {tilted_best} best with a tilt");
    let labelled = angle[..cells].iter().filter(|&&v| v != -100.0).count();
    assert_eq!(labelled, tried);

    // The shipped GRASP-OPT model's approach drawn and executed at a labelled point.
    let g = &grasps[0];
    let png = root.join("show.png");
    let (u, v) = (g["pixel"][0].to_string(), g["pixel"][1].to_string());
    let show_predicted = |extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = ["sim", "show", "--seed", "42", "--point", &u, &v]
            .iter()
            .map(|s| s.to_string())
            .collect();
        a.extend(["--approach", "predicted", "--out", png.to_str().unwrap()].map(String::from));
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let args = show_predicted(&["--set", "infer.builtin_model=\"grasp-opt\"", "--json"]);
    let shown = run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let j: serde_json::Value = serde_json::from_str(&shown).unwrap();
    let tilt = j["approach_tilt_deg"].as_f64().unwrap();
    match j["approach_fallback"].as_str() {
        None => assert!(tilt > 0.0 && tilt <= 30.0, "{j}"),
        Some(why) => assert!(tilt == 0.0 && ["spread", "tilt"].contains(&why), "{j}"),
    }
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    // A one-map model has no angles to show.
    let args = show_predicted(&[]);
    let err = refused(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("no roll and pitch maps"), "{err}");
    let _ = std::fs::remove_dir_all(root);
}
