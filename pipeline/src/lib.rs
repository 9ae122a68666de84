//! dynamo-rt pipeline backbone: the frame contract, the iceoryx2 transport and the stage
//! runtime.
//!
//! - [`frames`] (the `dynamo-contract` crate): one `#[repr(C)]` type per edge (fixed-size, but
//!   the camera frame's slice, sized at start-up), plus the [`frames::FrameHeader`] user
//!   header every edge carries;
//! - [`transport`]: services under a prefix, publishers that loan in place, subscribers that
//!   count every drop;
//! - [`runtime`]: the [`runtime::Stage`] / [`runtime::Source`] traits and the pinned-thread loop;
//! - [`graph`]: the stage graph's declaration and checks (stages, edges, slots);
//! - [`latency`]: HDR histograms and per-stage reports;
//! - [`poll`]: the hybrid wait (sleep until the next frame is due, spin across its window);
//! - [`ticker`]: periodic wake-ups on absolute deadlines (sources, replay, emulators);
//! - [`rt`]: clock, pinning, SCHED_FIFO, mlockall.

pub mod graph;
pub mod latency;
pub mod poll;
pub mod pool_alloc;
pub mod rt;
pub mod runtime;
pub mod stats;
pub mod ticker;
pub mod transport;

/// The frame contract ([`dynamo_contract`]), under its historical path.
pub use dynamo_contract as frames;

/// Errors of the backbone. Frame-level problems are not errors: they are
/// [`frames::RejectReason`]s that travel with the frame.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// An iceoryx2 operation failed.
    #[error("transport: {what}: {detail}")]
    Transport {
        /// What was attempted.
        what: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// Real-time privileges missing while `require_rt = true`.
    #[error("real-time set-up: {0}")]
    Realtime(String),
    /// A stage failed to start (bad model, unreadable recording, ...).
    #[error("stage start-up: {0}")]
    Startup(String),
    /// A frame source failed while running.
    #[error("source: {0}")]
    Source(String),
}
