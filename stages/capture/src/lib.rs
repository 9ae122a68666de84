//! Capture stage: where camera frames come from.
//!
//! - [`SyntheticSource`] (the embedded default): procedural bin scenes
//!   ([`dynamo_synthetic`]), ray cast at start-up ("render ahead") and played in a loop at the
//!   camera rate, so rendering is not part of the measured path. Filling a frame is the copy
//!   a camera driver's DMA would do.
//! - [`ReplaySource`]: a recorded directory ([`dynamo_io::recording`]), decoded ahead.
//! - External: a driver process publishes into the camera service itself (docs/contract.md);
//!   then no capture thread runs here and the crop stage validates what arrives.

pub mod stream;

use dynamo_io::recording::{MetaOverrides, Recording};
use dynamo_pipeline::frames::{CameraCapacity, CameraFrame};
use dynamo_pipeline::runtime::Source;
use dynamo_pipeline::PipelineError;
use dynamo_rt_config::Config;
use dynamo_synthetic::{synthetic_frame, PreparedFrame};

/// Refuse at start-up a frame the camera edge cannot carry (it would be rejected as
/// `frame_too_large` at every repetition): the error names the frame and the capacity keys.
pub fn check_capacity(
    what: &str,
    frame: &PreparedFrame,
    capacity: CameraCapacity,
) -> Result<(), PipelineError> {
    let colour = frame.colour.is_some();
    if capacity.fits(frame.width, frame.height, colour) {
        return Ok(());
    }
    Err(PipelineError::Startup(format!(
        "{what} is {}x{}{}; the camera edge holds up to camera.max_width x camera.max_height \
         = {}x{} pixels{} (raise them in the configuration)",
        frame.width,
        frame.height,
        if colour { " with colour" } else { "" },
        capacity.max_width,
        capacity.max_height,
        if capacity.colour {
            " with colour"
        } else if colour {
            " without colour (camera.colour = false)"
        } else {
            ""
        },
    )))
}

/// Synthetic frames rendered at start-up, played in a loop.
pub struct SyntheticSource {
    frames: Vec<PreparedFrame>,
}

impl SyntheticSource {
    /// Render `camera.scene_count` scenes (seeds `camera.seed + k`) at start-up.
    pub fn new(cfg: &Config) -> Self {
        let frames = (0..cfg.camera.scene_count as u64)
            .map(|k| synthetic_frame(cfg, cfg.camera.seed + k).frame)
            .collect();
        Self { frames }
    }

    /// From already prepared frames (tests, fault injection).
    pub fn from_frames(frames: Vec<PreparedFrame>) -> Self {
        assert!(!frames.is_empty(), "a source needs at least one frame");
        Self { frames }
    }
}

impl Source for SyntheticSource {
    fn produce(
        &mut self,
        sequence: u64,
        capture_time_ns: u64,
        out: &mut CameraFrame,
    ) -> Result<bool, PipelineError> {
        let f = &self.frames[(sequence % self.frames.len() as u64) as usize];
        f.write_into(sequence, capture_time_ns, out);
        Ok(true)
    }
}

/// A recording streamed from disk ([`stream::FrameStream`]): frame 0 read at start-up, the
/// rest decoded a few frames ahead (a looped recording that fits in memory, once).
pub struct ReplaySource {
    stream: stream::FrameStream,
}

impl ReplaySource {
    /// Open a recording (fails at start-up when it or its first frame cannot be read).
    pub fn open(
        dir: &std::path::Path,
        overrides: MetaOverrides,
        looping: bool,
        capacity: CameraCapacity,
    ) -> Result<Self, PipelineError> {
        let rec =
            Recording::open(dir, overrides).map_err(|e| PipelineError::Startup(e.to_string()))?;
        let stream = stream::FrameStream::open(rec, looping)
            .map_err(|e| PipelineError::Startup(e.to_string()))?;
        if let Some(first) = stream.first() {
            check_capacity(
                &format!("{} frame 0", dir.display()),
                &first.frame,
                capacity,
            )?;
        }
        Ok(Self { stream })
    }

    /// Frames in the recording.
    pub fn len(&self) -> usize {
        self.stream.len()
    }

    /// True if empty (never after `open`).
    pub fn is_empty(&self) -> bool {
        self.stream.is_empty()
    }
}

impl Source for ReplaySource {
    fn produce(
        &mut self,
        sequence: u64,
        capture_time_ns: u64,
        out: &mut CameraFrame,
    ) -> Result<bool, PipelineError> {
        match self
            .stream
            .next_frame()
            .map_err(|e| PipelineError::Source(format!("replay: {e}")))?
        {
            stream::Next::Frame(f) => {
                f.frame.write_into(sequence, capture_time_ns, out);
                Ok(true)
            }
            stream::Next::End => Ok(false),
        }
    }

    fn stop(&mut self) {
        self.stream.close();
    }
}
