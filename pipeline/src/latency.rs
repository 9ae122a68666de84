//! Latency statistics: HDR histograms per stage (processing and queueing) and end to end.
//!
//! Histograms are allocated at start-up (1 us .. 10 s, 3 significant digits, values in ns)
//! and never resize, so recording on the hot path does not allocate. Each stage thread owns
//! its histograms; they leave the thread only in the final [`StageReport`].

use hdrhistogram::Histogram;
use serde::Serialize;

/// Lowest discernible value: 1 us (in ns).
pub const HIST_LOW_NS: u64 = 1_000;
/// Highest trackable value: 10 s (in ns); larger values saturate.
pub const HIST_HIGH_NS: u64 = 10_000_000_000;
/// Significant decimal digits.
pub const HIST_SIGFIG: u8 = 3;

/// A latency histogram in nanoseconds with the project's fixed range.
#[derive(Clone, Debug)]
pub struct LatencyHistogram {
    hist: Histogram<u64>,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistogram {
    /// A new empty histogram (allocates; call at start-up).
    pub fn new() -> Self {
        let mut hist = Histogram::new_with_bounds(HIST_LOW_NS, HIST_HIGH_NS, HIST_SIGFIG)
            .expect("static histogram bounds are valid");
        hist.auto(false);
        Self { hist }
    }

    /// A histogram with 1 ns resolution at the low end, for benchmarks of sub-microsecond
    /// operations (the stage histograms keep the 1 us floor).
    pub fn fine() -> Self {
        let mut hist = Histogram::new_with_bounds(1, HIST_HIGH_NS, HIST_SIGFIG)
            .expect("static histogram bounds are valid");
        hist.auto(false);
        Self { hist }
    }

    /// Record one value in ns (values past 10 s saturate; never allocates).
    pub fn record_ns(&mut self, ns: u64) {
        self.hist.saturating_record(ns.max(1));
    }

    /// Number of values recorded.
    pub fn len(&self) -> u64 {
        self.hist.len()
    }

    /// True when nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.hist.is_empty()
    }

    /// The underlying histogram (for interval logs and merging).
    pub fn inner(&self) -> &Histogram<u64> {
        &self.hist
    }

    /// Add another histogram's counts.
    pub fn merge(&mut self, other: &LatencyHistogram) {
        self.hist.add(&other.hist).expect("histograms share bounds");
    }

    /// Clear all counts (keeps the allocation).
    pub fn reset(&mut self) {
        self.hist.reset();
    }

    /// Percentile summary in microseconds.
    pub fn summary(&self) -> LatencySummary {
        let q = |p: f64| self.hist.value_at_quantile(p) as f64 / 1000.0;
        LatencySummary {
            count: self.hist.len(),
            p50_us: q(0.50),
            p90_us: q(0.90),
            p99_us: q(0.99),
            p999_us: q(0.999),
            max_us: self.hist.max() as f64 / 1000.0,
        }
    }
}

/// Percentiles of one histogram, microseconds.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct LatencySummary {
    /// Values recorded.
    pub count: u64,
    /// Median.
    pub p50_us: f64,
    /// 90th percentile.
    pub p90_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// 99.9th percentile.
    pub p999_us: f64,
    /// Largest value.
    pub max_us: f64,
}

/// What one stage measured over a run.
#[derive(Debug, Clone)]
pub struct StageReport {
    /// Stage name.
    pub name: &'static str,
    /// Processing budget per frame, us.
    pub budget_us: u64,
    /// Processing time (stage enter to leave) per frame.
    pub processing: LatencyHistogram,
    /// Queueing delay (upstream publish to stage enter) per frame.
    pub queueing: LatencyHistogram,
    /// Frames over the processing budget.
    pub misses: u64,
    /// Frames lost on this stage's input edge (overwritten in its buffer or skipped as stale).
    pub drops: u64,
    /// Frames published.
    pub published: u64,
    /// Frames this stage (or an upstream one) marked rejected, counted where first rejected.
    pub rejected: u64,
    /// Output loans that failed (counted as drops of the output edge).
    pub loan_failures: u64,
    /// Times the input's sequence numbering restarted (a restarted or second producer).
    pub sequence_restarts: u64,
    /// Thread CPU time, ns.
    pub cpu_time_ns: u64,
    /// Heap allocations made through the system allocator while processing frames (loan to
    /// publish), if counted.
    pub allocations: Option<u64>,
    /// Allocations the stage's hot-path pool served while processing frames, if counted.
    pub pooled_allocations: Option<u64>,
    /// Page faults taken while processing frames, after the first
    /// [`crate::runtime::PAGE_FAULT_WARMUP_FRAMES`].
    pub page_faults: u64,
    /// Frames whose page faults were counted.
    pub page_fault_frames: u64,
    /// Warm-up runs (`stages.<name>.warm_up`).
    pub warm_ups: u64,
    /// Warm-ups a frame arrived during: that frame waited for the warm-up's end.
    pub warm_ups_overlapped: u64,
    /// Start-up warnings (RT privileges not granted, ...).
    pub warnings: Vec<String>,
}

impl StageReport {
    /// An empty report for a stage (allocates the histograms).
    pub fn new(name: &'static str, budget_us: u64) -> Self {
        Self {
            name,
            budget_us,
            processing: LatencyHistogram::new(),
            queueing: LatencyHistogram::new(),
            misses: 0,
            drops: 0,
            published: 0,
            rejected: 0,
            loan_failures: 0,
            sequence_restarts: 0,
            cpu_time_ns: 0,
            allocations: None,
            pooled_allocations: None,
            page_faults: 0,
            page_fault_frames: 0,
            warm_ups: 0,
            warm_ups_overlapped: 0,
            warnings: Vec::new(),
        }
    }

    /// Record one processed frame.
    pub fn record(&mut self, processing_ns: u64, queueing_ns: u64) {
        self.processing.record_ns(processing_ns);
        self.queueing.record_ns(queueing_ns);
        if processing_ns > self.budget_us * 1000 {
            self.misses += 1;
        }
    }
}
