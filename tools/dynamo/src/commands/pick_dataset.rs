//! `dynamo robot dataset`: real picks as a labelled dataset in the `dynamo sim gen` format.
//!
//! A run with `--execute --picks picks.jsonl --record run.mcap` leaves, per executed
//! decision, its outcome (joined by sequence number) and the camera frame it was decided on.
//! For every pick that tested the grasp, the frame is cropped again with the run's
//! configuration into the 4x256x256 model input, and the outcome becomes the label at the
//! decided cell: a held object scores `1 - clamp(moved, 0, 0.3)` (the simulator's rule, the
//! object's movement under the push measured as the cup's travel from contact to rest), a
//! pick that found no seal, dropped the object, timed out, overshot or pressed too hard
//! scores 0; every other cell is unlabelled (-100). Picks that never tested the grasp (a
//! stop, a lost controller or gripper, a collision, the end of the run) are left out and
//! counted by reason. The manifest has the simulator's format tag, so `tools/train` loads a
//! real-pick dataset as it loads a simulated one.

use crate::cli::{bad_input, load_config, ConfigArgs};
use anyhow::{Context, Result};
use clap::Args;
use dynamo_contract::{
    boxed_zeroed, CameraFrame, CropTensor, GRID, GRID_CELLS, TENSOR_CHANNELS, TENSOR_CHANNELS_RGB,
};
use dynamo_grasp::crop::CropStep;
use dynamo_io::npy::write_npy_f32;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

/// The simulator's label for a cell without a grasp.
const UNLABELLED: f32 = -100.0;
/// The simulator's movement penalty saturates here.
const MAX_MOVE_PENALTY: f64 = 0.3;
/// Aborts that are the grasp's failure (the others say nothing about the grasp).
const FAILED_GRASP_ABORTS: [&str; 3] = ["push_timeout", "overtravel", "excess_force"];

/// `dynamo robot dataset`
#[derive(Args)]
pub struct DatasetArgs {
    /// The run's picks log (`--picks`).
    #[arg(long)]
    picks: PathBuf,
    /// The same run's MCAP recording (`--record`), with the decided camera frames.
    #[arg(long, value_name = "FILE.mcap")]
    recording: PathBuf,
    /// Output directory (scenes/, manifest.json).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    config: ConfigArgs,
}

/// The label of a pick's outcome: `Some(score)` when it tested the grasp, else why not.
fn label_of(pick: &Value) -> Result<f64, String> {
    let outcome = pick["outcome"].as_str().unwrap_or("");
    let abort = pick["abort"].as_str();
    match (outcome, abort) {
        ("held", None) => {
            let moved = pick["moved_m"].as_f64().unwrap_or(0.0);
            Ok(1.0 - moved.clamp(0.0, MAX_MOVE_PENALTY))
        }
        ("dropped" | "no_seal", _) => Ok(0.0),
        ("aborted", Some(a)) if FAILED_GRASP_ABORTS.contains(&a) => Ok(0.0),
        ("held", Some(a)) | ("aborted", Some(a)) => Err(a.to_string()),
        (o, _) => Err(o.to_string()),
    }
}

/// `dynamo robot dataset`
pub fn dataset(a: DatasetArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let text = std::fs::read_to_string(&a.picks)
        .with_context(|| format!("reading {}", a.picks.display()))?;
    let mut picks = Vec::new();
    for (n, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        match serde_json::from_str::<Value>(line) {
            Ok(v) if v["decision_sequence"].is_u64() => picks.push(v),
            _ => {
                return bad_input(format!(
                    "{} line {}: not a pick outcome (a JSON object with decision_sequence)",
                    a.picks.display(),
                    n + 1
                ))
            }
        }
    }
    let frames = dynamo_io::mcap_log::read_camera(&a.recording)
        .with_context(|| format!("reading {}", a.recording.display()))?;
    if let Some(e) = &frames.error {
        eprintln!("warning: {e}");
    }
    let by_sequence: BTreeMap<u64, &dynamo_io::mcap_log::RecordedCamera> = frames
        .frames
        .iter()
        .map(|f| (f.header.sequence, f))
        .collect();
    std::fs::create_dir_all(a.out.join("scenes"))
        .with_context(|| format!("creating {}", a.out.display()))?;
    let mut step = CropStep::new(&cfg);
    let mut tensor: Box<CropTensor> = boxed_zeroed();
    let mut labels = vec![UNLABELLED; GRID_CELLS];
    let mut entries = Vec::new();
    let mut left_out: BTreeMap<String, u64> = BTreeMap::new();
    for pick in &picks {
        let seq = pick["decision_sequence"].as_u64().unwrap_or(0);
        let score = match label_of(pick) {
            Ok(s) => s,
            Err(why) => {
                *left_out.entry(why).or_insert(0) += 1;
                continue;
            }
        };
        let Some(rec) = by_sequence.get(&seq) else {
            *left_out.entry("frame_not_recorded".into()).or_insert(0) += 1;
            continue;
        };
        let frame = CameraFrame::from_words(&rec.words);
        if let Err(r) = frame.validate() {
            *left_out.entry(format!("frame_{}", r.name())).or_insert(0) += 1;
            continue;
        }
        if let Err(r) = step.run_frame(frame, &mut tensor) {
            *left_out.entry(format!("crop_{}", r.name())).or_insert(0) += 1;
            continue;
        }
        let cell = [
            pick["cell"][0].as_f64().unwrap_or(-1.0).round(),
            pick["cell"][1].as_f64().unwrap_or(-1.0).round(),
        ];
        if !cell.iter().all(|c| (0.0..GRID as f64).contains(c)) {
            *left_out.entry("cell_outside_grid".into()).or_insert(0) += 1;
            continue;
        }
        let (row, col) = (cell[0] as usize, cell[1] as usize);
        let index = entries.len();
        let input = format!("scenes/{index:06}.input.npy");
        let label = format!("scenes/{index:06}.label.npy");
        let channels = if tensor.colour == 1 {
            TENSOR_CHANNELS_RGB
        } else {
            TENSOR_CHANNELS
        };
        let shape = [channels as u64, GRID as u64, GRID as u64];
        write_npy_f32(
            &a.out.join(&input),
            &shape,
            &tensor.data[..channels * GRID_CELLS],
        )?;
        labels.fill(UNLABELLED);
        labels[row * GRID + col] = score as f32;
        write_npy_f32(&a.out.join(&label), &[GRID as u64, GRID as u64], &labels)?;
        let success = pick["outcome"] == "held" && pick["abort"].is_null();
        entries.push(json!({
            "index": index,
            "decision_sequence": seq,
            "capture_time_ns": pick["capture_time_ns"],
            "target_id": tensor.target_id,
            "input": input,
            "label": label,
            "labelled": 1,
            "successes": success as u64,
            "grasps": [{
                "cell": [row, col],
                "outcome": if success { "success" } else { pick["outcome"].as_str().unwrap_or("failed") },
                "score": score,
                "pick": pick,
            }],
        }));
    }
    let manifest = json!({
        "format": dynamo_sim::dataset::FORMAT,
        "source": "real-picks",
        "picks_log": a.picks.display().to_string(),
        "recording": a.recording.display().to_string(),
        "scenes": entries.len(),
        "left_out": left_out,
        "crop": cfg.crop,
        "cell": cfg.cell,
        "tool": cfg.tool,
        "camera": cfg.camera,
        "push": cfg.robot.push,
        "unlabelled": UNLABELLED,
        "entries": entries,
    });
    let path = a.out.join("manifest.json");
    std::fs::write(&path, serde_json::to_string_pretty(&manifest)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "{}: {} labelled picks of {} ({} successes), left out {}",
        path.display(),
        manifest["scenes"],
        picks.len(),
        manifest["entries"]
            .as_array()
            .map_or(0, |e| e.iter().filter(|e| e["successes"] == 1).count()),
        manifest["left_out"]
    );
    Ok(ExitCode::SUCCESS)
}
