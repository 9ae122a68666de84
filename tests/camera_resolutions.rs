//! The camera edge carries any resolution up to its configured capacity: the pipeline decides
//! on the target at 640x480, 1280x720 (a RealSense D435's depth stream) and 1920x1080 (with
//! the capacity raised), from the synthetic camera and from a RealSense-style recording
//! (depth PNG in millimetres); a frame above the capacity is refused at start-up by name, and
//! a frame that arrives above it is rejected and counted, never truncated.

mod common;

use common::*;
use dynamo_io::recording::{write_frame, FrameMeta};
use dynamo_rt_config::Config;
use dynamo_synthetic::{synthetic_frame, PreparedFrame};
use std::path::Path;

/// A D435's 1280x720 depth intrinsics (the recording).
const D435_1280X720: [f64; 4] = [631.5, 631.2, 638.4, 366.5];

fn sets_for(w: usize, h: usize, intrinsics: [f64; 4]) -> Vec<String> {
    vec![
        format!("camera.width={w}"),
        format!("camera.height={h}"),
        format!(
            "camera.intrinsics_px=[{}, {}, {}, {}]",
            intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3]
        ),
        "camera.scene_count=2".into(),
        "infer.scorer=\"centroid\"".into(),
    ]
}

fn config_with(sets: &[String]) -> Config {
    Config::load_with(None, sets).expect("a valid configuration")
}

/// Every frame decided, none lost, and every grasp's pixel on the target of `frame_of(seq)`.
fn assert_decided_on_target(
    what: &str,
    report: &serde_json::Value,
    decisions: &[serde_json::Value],
    frames: u64,
    frame_of: &dyn Fn(u64) -> PreparedFrame,
) {
    // Every frame decided or counted as dropped (latest frame wins under load).
    let decided = report["frames"]["decided"].as_u64().unwrap();
    assert_eq!(
        report["frames"]["produced"], frames,
        "{what}: {}",
        report["frames"]
    );
    assert_eq!(
        report["frames"]["unaccounted"], 0,
        "{what}: {}",
        report["frames"]
    );
    assert!(decided * 2 >= frames, "{what}: {}", report["frames"]);
    assert_eq!(decisions.len() as u64, decided, "{what}");
    let mut grasps = 0;
    for d in decisions {
        if d["status"] != "grasp" {
            continue;
        }
        grasps += 1;
        let f = frame_of(d["sequence"].as_u64().unwrap());
        let u = d["candidate"]["pixel_u"].as_f64().unwrap().round() as usize;
        let v = d["candidate"]["pixel_v"].as_f64().unwrap().round() as usize;
        assert!(
            u < f.width as usize && v < f.height as usize,
            "{what}: ({u}, {v})"
        );
        let id = f.mask[v * f.width as usize + u];
        assert_eq!(
            id as u32, f.target_id,
            "{what}: grasp at ({u}, {v}) is on id {id}"
        );
    }
    assert!(
        grasps * 2 >= frames,
        "{what}: only {grasps} grasps of {frames}"
    );
}

fn synthetic_run(test: &str, w: usize, h: usize, intrinsics: [f64; 4], extra: &[&str]) {
    let mut sets = sets_for(w, h, intrinsics);
    sets.extend(extra.iter().map(|s| s.to_string()));
    let cfg = config_with(&sets);
    let scenes: Vec<PreparedFrame> = (0..2)
        .map(|k| synthetic_frame(&cfg, cfg.camera.seed + k).frame)
        .collect();
    assert_eq!((scenes[0].width, scenes[0].height), (w as u32, h as u32));
    let frames = 12;
    let (report, decisions) = run_logged(test, frames, &sets);
    assert_decided_on_target(test, &report, &decisions, frames, &|seq| {
        scenes[(seq % 2) as usize].clone()
    });
}

#[test]
fn synthetic_frames_at_640x480_are_decided_on_the_target() {
    synthetic_run(
        "s640",
        640,
        480,
        dynamo_rt_config::DYNAMO_GRASP_INTRINSICS_PX,
        &[],
    );
}

#[test]
fn synthetic_frames_at_1280x720_are_decided_on_the_target() {
    synthetic_run("s1280", 1280, 720, D435_1280X720, &[]);
}

#[test]
fn synthetic_frames_at_1920x1080_need_and_get_a_larger_capacity() {
    let sets = sets_for(1920, 1080, [947.0, 947.0, 957.6, 549.8]);
    // The default capacity (1280x800) refuses them at start-up, naming the keys.
    let iso = Isolation::new("s1920no");
    let mut args = vec!["run".to_string(), "--frames".into(), "3".into()];
    for s in &sets {
        args.extend(["--set".to_string(), s.clone()]);
    }
    args.extend(iso.args());
    let out = dynamo().args(&args).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("camera.width") && err.contains("1920x1080") && err.contains("1280x800"),
        "{err}"
    );
    synthetic_run(
        "s1920",
        1920,
        1080,
        [947.0, 947.0, 957.6, 549.8],
        &["camera.max_width=1920", "camera.max_height=1080"],
    );
}

/// A RealSense-style recording: `frames` copies of a synthetic 1280x720 scene with depth as
/// a 16-bit PNG in millimetres (what `rs-save-to-disk` and most RealSense tools write), the
/// D435's intrinsics, and the instance mask an external segmenter would publish.
fn write_realsense_recording(dir: &Path, frames: usize) -> PreparedFrame {
    let cfg = config_with(&sets_for(1280, 720, D435_1280X720));
    let f = synthetic_frame(&cfg, cfg.camera.seed).frame;
    let unit = f.depth_unit_m;
    let depth_mm: Vec<u16> = f
        .depth
        .iter()
        .map(|&c| ((c as f32 * unit) / 0.001).round() as u16)
        .collect();
    for i in 0..frames {
        let meta = FrameMeta {
            width: 1280,
            height: 720,
            fx: D435_1280X720[0] as f32,
            fy: D435_1280X720[1] as f32,
            cx: D435_1280X720[2] as f32,
            cy: D435_1280X720[3] as f32,
            depth_unit_m: 0.001,
            target_id: f.target_id,
            joint_positions_rad: f.joints_rad,
            capture_time_ns: i as u64 * 33_333_333,
            depth: String::new(),
            mask: String::new(),
            colour: None,
        };
        write_frame(dir, i, &meta, &depth_mm, &f.mask).unwrap();
    }
    f
}

#[test]
fn a_realsense_style_1280x720_recording_is_replayed_and_decided() {
    let dir = TempDir::new("camres", "rs1280");
    let f = write_realsense_recording(&dir, 3);
    let frames = 9;
    let sets = vec![
        "camera.source=\"replay\"".to_string(),
        format!("camera.replay_dir={:?}", dir.display().to_string()),
        "infer.scorer=\"centroid\"".into(),
    ];
    let (report, decisions) = run_logged("rs1280", frames, &sets);
    assert_decided_on_target("realsense recording", &report, &decisions, frames, &|_| {
        f.clone()
    });
    // The same recording into a 640x480 capacity: refused at start-up, by name.
    let iso = Isolation::new("rs1280small");
    let mut args = vec!["run".to_string(), "--frames".into(), "3".into()];
    for s in sets
        .iter()
        .map(String::as_str)
        .chain(["camera.max_width=640", "camera.max_height=480"])
    {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    args.extend(iso.args());
    let out = dynamo().args(&args).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("1280x720") && err.contains("camera.max_width") && err.contains("640x480"),
        "{err}"
    );
}

#[test]
fn colour_survives_replay_and_record_bit_for_bit() {
    let src = TempDir::new("camres", "colour_src");
    let out = TempDir::new("camres", "colour_out");
    // The synthetic camera's own colour rendering (textures, fabric, light, noise).
    let mut cfg = Config::default();
    cfg.camera.colour = true;
    let f = synthetic_frame(&cfg, cfg.camera.seed).frame;
    let rgb = f.colour.clone().expect("camera.colour renders colour");
    assert_eq!(rgb.len(), f.mask.len() * 3);
    let mut meta = f.frame_meta();
    meta.capture_time_ns = 0;
    dynamo_io::recording::write_frame_with_colour(&src, 0, &meta, &f.depth, &f.mask, Some(&rgb))
        .unwrap();
    let iso = Isolation::new("colour");
    let colour_on = ["--set".to_string(), "camera.colour=true".into()];
    let mut rec_args = vec![
        "record".to_string(),
        out.display().to_string(),
        "--frames".into(),
        "2".into(),
    ];
    rec_args.extend(colour_on.iter().cloned());
    rec_args.extend(iso.args());
    let mut record = Guard::new(spawn(&rec_args));
    let mut rep_args = vec![
        "replay".to_string(),
        src.display().to_string(),
        "--loop".into(),
        "--rate".into(),
        "30".into(),
    ];
    rep_args.extend(colour_on.iter().cloned());
    rep_args.extend(iso.args());
    let mut replay = Guard::new(spawn(&rep_args));
    let st = wait_exit(
        record.child(),
        std::time::Duration::from_secs(60),
        "dynamo record",
    );
    signal(replay.child(), libc::SIGTERM);
    wait_exit(
        replay.child(),
        std::time::Duration::from_secs(10),
        "dynamo replay",
    );
    let (_, rec_err) = output(record.take());
    assert!(st.success(), "{rec_err}");
    let back = dynamo_io::recording::Recording::open(&out, Default::default()).unwrap();
    assert_eq!(back.len(), 2, "{rec_err}");
    for i in 0..2 {
        let r = back.load(i).unwrap();
        assert_eq!(
            r.colour.as_deref(),
            Some(&rgb[..]),
            "frame {i}: colour changed"
        );
        assert_eq!(r.mask, f.mask, "frame {i}: mask changed");
        assert_eq!(
            r.depth_counts(f.depth_unit_m),
            f.depth,
            "frame {i}: depth changed"
        );
    }
    drop((record, replay));
    iso.assert_clean();

    // A colour image of another size than depth: a clear error naming both sizes.
    let bad = TempDir::new("camres", "colour_bad");
    dynamo_io::recording::write_frame_with_colour(&bad, 0, &meta, &f.depth, &f.mask, Some(&rgb))
        .unwrap();
    dynamo_io::png::write_png_rgb(
        &bad.join("frame_000000_colour.png"),
        320,
        240,
        &rgb[..320 * 240 * 3],
    )
    .unwrap();
    let e = dynamo_io::recording::Recording::open(&bad, Default::default())
        .unwrap()
        .load(0)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("colour is 320x240") && e.contains("640x480"),
        "{e}"
    );
    // Colour without room for it in the pipeline's configuration: refused at start-up.
    let o = dynamo()
        .args(["replay", &src.display().to_string(), "--frames", "1"])
        .args(Isolation::new("colour_noroom").args())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("with colour") && err.contains("camera.colour = false"),
        "{err}"
    );
}

/// DYNAMO-GRASP RGB in the pipeline: the built-in 7-channel model decides on the synthetic
/// camera's colour frames, every grasp on the target; without `camera.colour` it is refused
/// at start-up, naming the key.
#[test]
fn the_rgb_model_decides_on_colour_frames_and_is_refused_without_them() {
    synthetic_run(
        "rgb640",
        640,
        480,
        dynamo_rt_config::DYNAMO_GRASP_INTRINSICS_PX,
        &[
            "camera.colour=true",
            "infer.builtin_model=\"dynamo-grasp-rgb\"",
        ],
    );
    let iso = Isolation::new("rgbnocolour");
    let out = dynamo()
        .args(["run", "--frames", "3"])
        .args(["--set", "infer.builtin_model=\"dynamo-grasp-rgb\""])
        .args(iso.args())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("dynamo_grasp_rgb.onnx") && err.contains("camera.colour = false"),
        "{err}"
    );
    iso.assert_clean();
}
