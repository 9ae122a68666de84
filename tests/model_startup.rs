//! The learned-model scorer fails at start-up, before any frame, with a message naming the
//! problem (missing, corrupt or truncated file, wrong input shape, wrong output shape), and a
//! valid model runs in the pipeline. The fixtures are tiny convolution models made by
//! tools/models/make_test_models.py.

mod common;

use common::*;
use std::path::PathBuf;

fn model(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/models")
        .join(name)
}

fn run_with_model(
    path: &std::path::Path,
    frames: &str,
) -> (Option<i32>, String, String, Isolation) {
    let iso = Isolation::new("model");
    let mut args: Vec<String> = [
        "run",
        "--frames",
        frames,
        "--json",
        "--set",
        "infer.scorer=\"model\"",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend([
        "--set".to_string(),
        format!("infer.model_path=\"{}\"", path.display()),
    ]);
    args.extend(iso.args());
    args.extend(quick_scene_args());
    let out = dynamo().args(&args).output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
        iso,
    )
}

fn fails_at_startup(path: &std::path::Path, expect: &[&str]) {
    let (code, stdout, stderr, iso) = run_with_model(path, "10");
    assert_ne!(code, Some(0), "{stderr}");
    for e in expect {
        assert!(stderr.contains(e), "message should contain {e:?}: {stderr}");
    }
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stdout.is_empty(), "no frame may be processed: {stdout}");
    iso.assert_clean();
}

#[test]
fn corrupt_truncated_and_missing_models_fail_at_startup() {
    let dir = std::env::temp_dir().join(format!("dynamo_models_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = std::fs::read(model("affordance_1map.onnx")).unwrap();
    let truncated = dir.join("truncated.onnx");
    std::fs::write(&truncated, &good[..good.len() / 2]).unwrap();
    fails_at_startup(&truncated, &["truncated.onnx", "not a readable ONNX model"]);
    let text = dir.join("text.onnx");
    std::fs::write(&text, b"this is not a protobuf at all").unwrap();
    fails_at_startup(&text, &["text.onnx", "not a readable ONNX model"]);
    fails_at_startup(
        &dir.join("missing.onnx"),
        &["missing.onnx", "cannot read the file"],
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn wrong_input_shape_fails_at_startup() {
    fails_at_startup(
        &model("wrong_input.onnx"),
        &[
            "wrong_input.onnx",
            "input 'input' has shape [1, 3, 256, 256]",
            "expected [1, 4, 256, 256]",
        ],
    );
}

#[test]
fn wrong_output_shape_fails_at_startup() {
    fails_at_startup(
        &model("wrong_output.onnx"),
        &[
            "wrong_output.onnx",
            "output 'affordance' has shape",
            "[1, 2, 128, 128]",
        ],
    );
}

#[test]
fn valid_models_run_in_the_pipeline() {
    for name in ["affordance_1map.onnx", "affordance_3maps.onnx"] {
        let (code, stdout, stderr, iso) = run_with_model(&model(name), "15");
        assert_eq!(code, Some(0), "{name}: {stderr}");
        let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        assert_eq!(v["frames"]["produced"], 15, "{name}");
        assert_eq!(v["frames"]["unaccounted"], 0, "{name}");
        assert!(
            v["rejects"].as_object().unwrap().is_empty(),
            "{name}: {}",
            v["rejects"]
        );
        iso.assert_clean();
    }
}
