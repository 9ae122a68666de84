//! `dynamo replay` (a recording played into the camera service, as a camera driver would) and
//! `dynamo record` (frames of a live camera service written to a recording directory).

use crate::cli::{bad_input, load_config, read_input, ConfigArgs};
use crate::commands::frames::MetaArgs;
use anyhow::Result;
use clap::Args;
use dynamo_capture::stream::{FrameStream, Next};
use dynamo_io::recording::{write_frame_with_colour, FrameMeta, Recording};
use dynamo_pipeline::frames::{CameraFrame, FrameHeader};
use dynamo_pipeline::rt::now_ns;
use dynamo_pipeline::ticker::Ticker;
use dynamo_pipeline::transport::Transport;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::time::Duration;

/// `dynamo replay DIR | FILE.mcap`
#[derive(Args)]
pub struct ReplayArgs {
    /// Recording directory, or an MCAP file written by `dynamo run --record` / `dynamo record
    /// --mcap` (its camera samples are played back bit for bit).
    dir: PathBuf,
    /// `recorded` (the frames' capture-time spacing), `max` (as fast as possible) or a rate
    /// in Hz.
    #[arg(long, default_value = "recorded")]
    rate: String,
    /// Start over at the end.
    #[arg(long = "loop")]
    looping: bool,
    /// Stop after this many frames (0 = the recording once, or forever with --loop).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    #[command(flatten)]
    meta: MetaArgs,
    #[command(flatten)]
    config: ConfigArgs,
}

enum Pace {
    Recorded,
    Max,
    Hz(f64),
}

/// How long `dynamo replay` keeps its publisher after the last frame.
const REPLAY_LINGER: std::time::Duration = std::time::Duration::from_millis(300);

/// `dynamo replay`
pub fn replay(a: ReplayArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let pace = match a.rate.as_str() {
        "recorded" => Pace::Recorded,
        "max" => Pace::Max,
        hz => match hz.parse::<f64>() {
            Ok(v) if v.is_finite() && v > 0.0 && v <= 10_000.0 => Pace::Hz(v),
            _ => {
                return bad_input(format!(
                    "--rate {hz:?}: use recorded, max or a rate in Hz (0, 10000]"
                ))
            }
        },
    };
    let capacity = dynamo_pipeline::transport::camera_capacity(&cfg);
    let mut source = if a.dir.extension().is_some_and(|e| e == "mcap") {
        let back = read_input(dynamo_io::mcap_log::read_camera(&a.dir))?;
        if back.frames.is_empty() {
            return bad_input(
                back.error
                    .unwrap_or_else(|| format!("{}: no camera frames recorded", a.dir.display())),
            );
        }
        if let Some(e) = &back.error {
            eprintln!(
                "warning: {e}; replaying the {} frames before it",
                back.frames.len()
            );
        }
        ReplaySource::Mcap {
            frames: back.frames,
            next: 0,
            looping: a.looping,
            damaged: back.error,
        }
    } else {
        let rec = read_input(Recording::open(&a.dir, a.meta.overrides()?))?;
        // Streamed from disk: one frame decoded before the first is sent, a few ahead after.
        let stream = read_input(FrameStream::open(rec, a.looping))?;
        if let Some(first) = stream.first() {
            read_input(dynamo_capture::check_capacity(
                &format!("{} frame 0", a.dir.display()),
                &first.frame,
                capacity,
            ))?;
        }
        ReplaySource::Directory(Box::new(stream))
    };
    let len = source.len() as u64;
    let default_period = (1e9 / cfg.pipeline.camera_rate_hz) as u64;
    let stop = dynamo_launcher::launch::install_signal_flag()?;
    let transport = Transport::from_config(&cfg)?;
    let node = transport.node(&format!("dynamo_replay_{}", std::process::id()))?;
    let mut publisher = transport.publisher::<CameraFrame>(&node)?;
    let limit = if a.frames > 0 {
        a.frames
    } else if a.looping {
        u64::MAX
    } else {
        len
    };
    // Paced on absolute deadlines: the recorded gaps, a fixed rate, or none (`max`).
    let mut ticker = Ticker::new(default_period, now_ns());
    let mut sent = 0u64;
    let mut prev_time: Option<u64> = None;
    while sent < limit {
        let Some(item) = source.next_item()? else {
            break;
        };
        let recorded_at = item.capture_time_ns();
        // The wait before this frame: the recorded gap to the previous one, or the rate.
        let gap = match pace {
            Pace::Max => 0,
            Pace::Hz(hz) => (1e9 / hz) as u64,
            Pace::Recorded => match prev_time {
                Some(p) if recorded_at > p && recorded_at - p < 1_000_000_000 => recorded_at - p,
                Some(_) => default_period,
                None => 0,
            },
        };
        prev_time = Some(recorded_at);
        ticker.next_after(gap);
        if ticker.wait(&stop).is_none() {
            break;
        }
        let t = now_ns();
        let mut s = publisher.loan()?;
        item.write_into(sent, t, publisher.payload_mut(&mut s));
        publisher.send(
            s,
            FrameHeader {
                sequence: sent,
                capture_time_ns: t,
                ..Default::default()
            },
        )?;
        sent += 1;
    }
    // iceoryx2 withdraws a publisher's samples when it closes: give the subscribers a moment
    // to take the last ones (a one-frame replay would otherwise often deliver nothing, and a
    // replay stopped by a signal would lose the frames still in the pipeline's buffer).
    dynamo_pipeline::runtime::linger_before_close(&stop, REPLAY_LINGER);
    eprintln!(
        "replayed {sent} frame(s) from {} into {}",
        a.dir.display(),
        transport.service_name(dynamo_pipeline::transport::Edge::CAMERA)
    );
    if let ReplaySource::Mcap {
        damaged: Some(e), ..
    } = &source
    {
        // Every complete frame was replayed; the damage is still bad input.
        return bad_input(e.clone());
    }
    Ok(ExitCode::SUCCESS)
}

/// Where `dynamo replay` takes frames from.
enum ReplaySource {
    /// A recording directory, decoded ahead.
    Directory(Box<FrameStream>),
    /// The raw camera samples of an MCAP recording.
    Mcap {
        frames: Vec<dynamo_io::mcap_log::RecordedCamera>,
        next: usize,
        looping: bool,
        /// Why reading stopped early, if it did.
        damaged: Option<String>,
    },
}

/// One frame to publish.
enum ReplayItem<'a> {
    Decoded(&'a dynamo_capture::stream::StreamedFrame),
    Raw(&'a dynamo_io::mcap_log::RecordedCamera),
}

impl ReplaySource {
    fn len(&self) -> usize {
        match self {
            Self::Directory(s) => s.len(),
            Self::Mcap { frames, .. } => frames.len(),
        }
    }

    fn next_item(&mut self) -> Result<Option<ReplayItem<'_>>> {
        Ok(match self {
            Self::Directory(s) => match s.next_frame()? {
                Next::Frame(f) => Some(ReplayItem::Decoded(f)),
                Next::End => None,
            },
            Self::Mcap {
                frames,
                next,
                looping,
                ..
            } => {
                if *next >= frames.len() && *looping {
                    *next = 0;
                }
                let i = *next;
                *next += 1;
                frames.get(i).map(ReplayItem::Raw)
            }
        })
    }
}

impl ReplayItem<'_> {
    /// When the frame was captured in the recording, ns (for pacing).
    fn capture_time_ns(&self) -> u64 {
        match self {
            Self::Decoded(f) => f.capture_time_ns,
            Self::Raw(r) => r.header.capture_time_ns,
        }
    }

    /// Write the frame into a loaned sample: a decoded frame with this replay's sequence and
    /// time, a recorded sample word for word (a sample larger than this replay's slots
    /// gets its meta data only, so the pipeline rejects it as frame_too_large).
    fn write_into(&self, sequence: u64, now_ns: u64, out: &mut CameraFrame) {
        match self {
            Self::Decoded(f) => f.frame.write_into(sequence, now_ns, out),
            Self::Raw(r) => {
                let recorded = CameraFrame::from_words(&r.words);
                if out.copy_from(recorded).is_err() {
                    *out.meta_mut() = *recorded.meta();
                }
            }
        }
    }
}

/// `dynamo record DIR | --mcap FILE`
#[derive(Args)]
pub struct RecordArgs {
    /// Output directory (the camera frames in the replay format).
    #[arg(required_unless_present = "mcap")]
    dir: Option<PathBuf>,
    /// Record every edge of the running pipeline into this MCAP file instead (Foxglove opens
    /// it; `dynamo replay FILE.mcap` plays it back).
    #[arg(long, value_name = "FILE.mcap", conflicts_with = "dir")]
    mcap: Option<PathBuf>,
    /// Stop after this many frames (0 = until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    #[command(flatten)]
    config: ConfigArgs,
}

/// `dynamo record`
pub fn record(a: RecordArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let stop = dynamo_launcher::launch::install_signal_flag()?;
    if let Some(path) = a.mcap {
        let rec = dynamo_launcher::mcap_recorder::McapRecorder::start(&cfg, path)?;
        while !stop.load(Ordering::Relaxed) && (a.frames == 0 || rec.frames_recorded() < a.frames) {
            std::thread::sleep(Duration::from_millis(20));
        }
        eprintln!("{}", rec.finish()?.summary());
        return Ok(ExitCode::SUCCESS);
    }
    let dir = a.dir.expect("clap requires DIR without --mcap");
    let transport = Transport::from_config(&cfg)?;
    let node = transport.node(&format!("dynamo_record_{}", std::process::id()))?;
    let camera = transport.subscriber::<CameraFrame>(&node)?;
    let (mut written, mut rejected) = (0u64, 0u64);
    while !stop.load(Ordering::Relaxed) && (a.frames == 0 || written < a.frames) {
        camera.wait(Duration::from_millis(50));
        while let Some(s) = camera.next()? {
            let f = camera.payload(&s);
            if let Err(r) = f.validate() {
                rejected += 1;
                eprintln!(
                    "frame {}: rejected ({})",
                    s.user_header().sequence,
                    r.name()
                );
                continue;
            }
            let m = f.meta();
            let meta = FrameMeta {
                width: m.width,
                height: m.height,
                fx: m.fx,
                fy: m.fy,
                cx: m.cx,
                cy: m.cy,
                depth_unit_m: m.depth_unit_m,
                target_id: m.target_id,
                joint_positions_rad: m.joint_positions_rad,
                capture_time_ns: m.capture_time_ns,
                depth: String::new(),
                mask: String::new(),
                colour: None,
            };
            write_frame_with_colour(
                &dir,
                written as usize,
                &meta,
                f.depth_pixels(),
                f.mask_pixels(),
                f.colour_pixels(),
            )?;
            written += 1;
            if a.frames > 0 && written >= a.frames {
                break;
            }
        }
    }
    eprintln!(
        "recorded {written} frame(s) into {} ({rejected} rejected, {} lost on the camera edge)",
        dir.display(),
        camera.drops()
    );
    Ok(ExitCode::SUCCESS)
}
