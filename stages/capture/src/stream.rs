//! A recording read as a stream: a loader thread decodes frames ahead into a bounded queue, so
//! replay starts after one frame whatever the recording's length, and holds at most
//! [`READ_AHEAD`] decoded frames (a 10 000-frame recording no longer costs gigabytes before
//! its first frame).
//!
//! A looped recording whose decoded frames fit in [`RESIDENT_MAX_BYTES`] is decoded once:
//! the frames of the first pass are kept and every later pass replays them from memory. Re-
//! decoding them each pass (a 16-bit PNG or `.npy` read per frame) is work a camera does not
//! do, and on a small machine it competed with the stages it feeds (and freed a frame on the
//! capture thread each period).
//!
//! Frame 0 is decoded by [`FrameStream::open`] itself, so a recording that cannot be read
//! fails at start-up. A frame that cannot be decoded later is skipped with a warning naming
//! it (it was never published, so the run's accounting stays whole).

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError};
use dynamo_io::recording::{Recording, RecordingError};
use dynamo_synthetic::PreparedFrame;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Decoded frames held ahead of the consumer.
pub const READ_AHEAD: usize = 4;
/// Longest wait for the next decoded frame before the stream counts as stalled.
pub const STALL_TIMEOUT: Duration = Duration::from_secs(2);
/// A looped recording whose frames take at most this much decoded (frame 0's size times the
/// frame count) is kept in memory after its first pass instead of decoded again each pass.
pub const RESIDENT_MAX_BYTES: usize = 256 << 20;

/// One decoded frame and its recorded capture time.
pub struct StreamedFrame {
    /// Index in the recording.
    pub index: usize,
    /// The frame.
    pub frame: PreparedFrame,
    /// Its recorded capture time, ns (for replay at the recorded rate).
    pub capture_time_ns: u64,
}

impl StreamedFrame {
    /// Bytes its decoded planes take.
    pub fn decoded_bytes(&self) -> usize {
        let f = &self.frame;
        f.depth.len() * std::mem::size_of::<u16>()
            + f.mask.len()
            + f.colour.as_ref().map_or(0, Vec::len)
    }
}

/// What the stream yields next.
pub enum Next<'a> {
    /// A frame, valid until the next call.
    Frame(&'a StreamedFrame),
    /// The recording ended (no loop).
    End,
}

/// Why the stream failed.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// The loader delivered nothing within [`STALL_TIMEOUT`].
    #[error("no frame decoded within {0:?} (storage too slow?)")]
    Stalled(Duration),
    /// Every frame of the recording failed to decode.
    #[error("no frame of the recording could be decoded")]
    NothingDecodable,
}

enum Item {
    Frame(StreamedFrame),
    Skipped(RecordingError),
    End,
}

/// A recording being decoded ahead (see the module docs).
pub struct FrameStream {
    first: Option<StreamedFrame>,
    rx: Receiver<Item>,
    stop: Arc<AtomicBool>,
    loader: Option<JoinHandle<()>>,
    len: usize,
    /// Streamed: the frame handed out last, held until the next call.
    current: Option<StreamedFrame>,
    /// Resident: every frame decoded so far (capacity reserved at open).
    kept: Vec<StreamedFrame>,
    /// Resident: the first pass is over; replay cycles over `kept`.
    kept_complete: bool,
    /// Resident: the next index into `kept` once complete.
    cursor: usize,
    resident: bool,
}

fn decode(rec: &Recording, i: usize) -> Result<StreamedFrame, RecordingError> {
    let f = rec.load(i)?;
    Ok(StreamedFrame {
        index: i,
        capture_time_ns: f.meta.capture_time_ns,
        frame: PreparedFrame::from_recorded(&f),
    })
}

impl FrameStream {
    /// Decode frame 0 now, the rest on a loader thread; `looping` starts over at the end
    /// (from memory when the recording fits [`RESIDENT_MAX_BYTES`]).
    pub fn open(rec: Recording, looping: bool) -> Result<Self, RecordingError> {
        Self::open_with_resident_max(rec, looping, RESIDENT_MAX_BYTES)
    }

    /// [`FrameStream::open`] with another bound for keeping a looped recording in memory.
    pub fn open_with_resident_max(
        rec: Recording,
        looping: bool,
        resident_max_bytes: usize,
    ) -> Result<Self, RecordingError> {
        let first = decode(&rec, 0)?;
        let len = rec.len();
        let resident = looping && first.decoded_bytes().saturating_mul(len) <= resident_max_bytes;
        // The loader loops only when the consumer cannot keep the frames.
        let loader_loops = looping && !resident;
        let (tx, rx) = bounded(READ_AHEAD);
        let stop = Arc::new(AtomicBool::new(false));
        let loader_stop = Arc::clone(&stop);
        let loader = std::thread::Builder::new()
            .name("dynamo-replay-loader".into())
            .spawn(move || {
                let mut i = 1;
                while !loader_stop.load(Ordering::Relaxed) {
                    if i >= len {
                        if !loader_loops {
                            let _ = tx.send(Item::End);
                            return;
                        }
                        i = 0;
                    }
                    let item = match decode(&rec, i) {
                        Ok(f) => Item::Frame(f),
                        Err(e) => Item::Skipped(e),
                    };
                    i += 1;
                    // Blocks while the queue is full: the read-ahead bound.
                    if tx.send(item).is_err() {
                        return;
                    }
                }
            })
            .expect("spawning the replay loader");
        Ok(Self {
            first: Some(first),
            rx,
            stop,
            loader: Some(loader),
            len,
            current: None,
            kept: Vec::with_capacity(if resident { len } else { 0 }),
            kept_complete: false,
            cursor: 0,
            resident,
        })
    }

    /// True when a looped recording is replayed from memory after its first pass.
    pub fn is_resident(&self) -> bool {
        self.resident
    }

    /// Frames in the recording.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Frame 0, decoded at `open`, until `next_frame` hands it out.
    pub fn first(&self) -> Option<&StreamedFrame> {
        self.first.as_ref()
    }

    /// True if the recording has no frames (never after `open`).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The next frame (waits at most [`STALL_TIMEOUT`] for the loader). Frames that fail to
    /// decode are skipped with a warning on stderr (once: a resident loop does not decode
    /// them again).
    pub fn next_frame(&mut self) -> Result<Next<'_>, StreamError> {
        if self.kept_complete {
            let i = self.cursor % self.kept.len();
            self.cursor = i + 1;
            return Ok(Next::Frame(&self.kept[i]));
        }
        let decoded = match self.first.take() {
            Some(f) => f,
            None => match self.receive()? {
                Some(f) => f,
                None if self.resident && !self.kept.is_empty() => {
                    // The first pass is over: replay it from memory.
                    self.kept_complete = true;
                    self.cursor = 1;
                    return Ok(Next::Frame(&self.kept[0]));
                }
                None => return Ok(Next::End),
            },
        };
        if self.resident {
            self.kept.push(decoded);
            Ok(Next::Frame(self.kept.last().expect("just pushed")))
        } else {
            // The previous frame's buffers are freed here, one frame later.
            Ok(Next::Frame(self.current.insert(decoded)))
        }
    }

    /// The loader's next decoded frame, None at the end of the recording (or of its first
    /// pass, when resident).
    fn receive(&mut self) -> Result<Option<StreamedFrame>, StreamError> {
        let mut skipped = 0;
        loop {
            match self.rx.recv_timeout(STALL_TIMEOUT) {
                Ok(Item::Frame(f)) => return Ok(Some(f)),
                Ok(Item::End) => return Ok(None),
                Ok(Item::Skipped(e)) => {
                    eprintln!("warning: replay skips a frame: {e}");
                    skipped += 1;
                    if skipped >= self.len {
                        return Err(StreamError::NothingDecodable);
                    }
                }
                Err(RecvTimeoutError::Timeout) => return Err(StreamError::Stalled(STALL_TIMEOUT)),
                Err(RecvTimeoutError::Disconnected) => return Ok(None),
            }
        }
    }
}

impl FrameStream {
    /// End the loader thread (also on drop): the queue is drained so a loader blocked on a
    /// full queue can see the stop flag, then it is joined.
    pub fn close(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Unblock a loader waiting on a full queue, then join it.
        while self.rx.try_recv().is_ok() {}
        if let Some(h) = self.loader.take() {
            while !h.is_finished() {
                while self.rx.try_recv().is_ok() {}
                std::thread::yield_now();
            }
            let _ = h.join();
        }
    }
}

impl Drop for FrameStream {
    fn drop(&mut self) {
        self.close();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dynamo_io::recording::{write_frame, FrameMeta, MetaOverrides};
    use std::path::{Path, PathBuf};

    const W: u32 = 8;
    const H: u32 = 6;

    /// A recording of `n` frames whose depth counts are all `1000 + k` in frame k.
    fn recording(name: &str, n: usize) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("dynamo-stream-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let meta = FrameMeta {
            width: W,
            height: H,
            fx: 10.0,
            fy: 10.0,
            cx: 4.0,
            cy: 3.0,
            depth_unit_m: 0.001,
            target_id: 1,
            joint_positions_rad: [0.0; 6],
            capture_time_ns: 0,
            depth: String::new(),
            mask: String::new(),
            colour: None,
        };
        let px = (W * H) as usize;
        for k in 0..n {
            let mut m = meta.clone();
            m.capture_time_ns = k as u64 * 33_000_000;
            write_frame(&dir, k, &m, &vec![1000 + k as u16; px], &vec![1; px]).unwrap();
        }
        dir
    }

    fn open(dir: &Path, resident_max_bytes: usize) -> FrameStream {
        let rec = Recording::open(dir, MetaOverrides::default()).unwrap();
        FrameStream::open_with_resident_max(rec, true, resident_max_bytes).unwrap()
    }

    /// The depth count of the next frame, None at the end.
    fn next_depth(s: &mut FrameStream) -> Result<Option<u16>, StreamError> {
        Ok(match s.next_frame()? {
            Next::Frame(f) => Some(f.frame.depth[0]),
            Next::End => None,
        })
    }

    #[test]
    fn a_looped_recording_that_fits_is_decoded_once_and_replayed_from_memory() {
        let dir = recording("resident", 3);
        let mut s = open(&dir, RESIDENT_MAX_BYTES);
        assert!(s.is_resident());
        let first_pass: Vec<_> = (0..3).map(|_| next_depth(&mut s).unwrap()).collect();
        assert_eq!(first_pass, [Some(1000), Some(1001), Some(1002)]);
        // With the files gone, a stream that decoded again would skip every frame.
        std::fs::remove_dir_all(&dir).unwrap();
        let later: Vec<_> = (0..7).map(|_| next_depth(&mut s).unwrap()).collect();
        let expected = [1000, 1001, 1002, 1000, 1001, 1002, 1000].map(Some);
        assert_eq!(later, expected);
        s.close();
    }

    #[test]
    fn a_looped_recording_over_the_bound_is_decoded_again_each_pass() {
        let dir = recording("streamed", 2);
        // One frame's planes: 8x6 depth (2 bytes a pixel) + 8x6 mask.
        let one_frame = (W * H * 3) as usize;
        let mut s = open(&dir, one_frame);
        assert!(!s.is_resident());
        let first_pass: Vec<_> = (0..4).map(|_| next_depth(&mut s).unwrap()).collect();
        assert_eq!(first_pass, [1000, 1001, 1000, 1001].map(Some));
        s.close();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_recording_played_once_ends() {
        let dir = recording("once", 2);
        let rec = Recording::open(&dir, MetaOverrides::default()).unwrap();
        let mut s = FrameStream::open(rec, false).unwrap();
        assert!(!s.is_resident());
        let all: Vec<_> = (0..3).map(|_| next_depth(&mut s).unwrap()).collect();
        assert_eq!(all, [Some(1000), Some(1001), None]);
        s.close();
        let _ = std::fs::remove_dir_all(&dir);
    }
}
