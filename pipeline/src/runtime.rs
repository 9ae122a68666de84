//! Stage runtime: the [`Stage`] and [`Source`] traits and the loop that runs one stage on one
//! thread.
//!
//! Lifecycle of a stage thread, the same for both ([`StageThread`]):
//! 1. apply placement: pin to the configured core, SCHED_FIFO priority (warn or fail);
//! 2. create the node *on this thread* (iceoryx2 ports are !Send);
//! 3. new: construct the stage (`make`), which preallocates everything it needs;
//! 4. open its input and output ports, then start: [`Stage::start`] may open side inputs;
//! 5. signal readiness, then loop on its trigger until the stop flag: a processing stage
//!    ([`run_stage`]) wakes on its input (WaitSet wake-up, busy poll, or the hybrid of
//!    [`crate::poll`]), takes the newest
//!    sample, loans the output in shared memory, processes in place, publishes; a source
//!    ([`run_source`]) wakes on its camera period ([`crate::ticker::Ticker`]) and fills a
//!    frame; both record latency and per-second intervals the same way;
//! 6. stop: [`Stage::stop`] / [`Source::stop`], then return the [`StageReport`].
//!
//! Every wait is bounded ([`STOP_POLL`]), so a stop request is seen within 50 ms.

use crate::frames::*;
use crate::latency::{LatencyHistogram, StageReport};
use crate::poll::{hybrid_step, spin_until, ArrivalPredictor, HybridStep, SpinPayoff, WakeLead};
use crate::pool_alloc;
use crate::rt::{now_ns, pin_current_thread, set_fifo_priority, sleep_until_ns, spin_for_us};
use crate::ticker::Ticker;
use crate::transport::{Edge, EdgePayload, Ipc, Transport};
use crate::PipelineError;
use dynamo_rt_config::{PollMode, StageConfig};
use iceoryx2::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Sender;
use std::time::Duration;

/// Longest a stage thread waits before it re-checks the stop flag.
pub const STOP_POLL: Duration = Duration::from_millis(50);
/// How long a source keeps its ports open after its last frame (`max_frames` reached, or
/// the end of a recording) unless stopped first. iceoryx2 0.10 discards the samples of a
/// publisher that is gone before the subscriber took them (upstream issue
/// eclipse-iceoryx/iceoryx2#39), so a source that returned at once could lose its last
/// frames; the launcher stops it as soon as the last decision arrived.
pub const SOURCE_LINGER: Duration = Duration::from_secs(2);
/// The same after a stop request: long enough for the next stage to take the last frame
/// (microseconds when it is running), short against the 1 s stop.
pub const SOURCE_LINGER_ON_STOP: Duration = Duration::from_millis(100);

/// Before a publisher that sent frames closes: wait `linger` so that the subscribers take
/// its last samples (iceoryx2#39, see [`SOURCE_LINGER`]), ending early on a stop request;
/// if `stop` was already set when called, wait [`SOURCE_LINGER_ON_STOP`] regardless.
pub fn linger_before_close(stop: &AtomicBool, linger: Duration) {
    let stopped = stop.load(Ordering::Relaxed);
    let wait = if stopped {
        SOURCE_LINGER_ON_STOP
    } else {
        linger
    };
    let until = now_ns() + wait.as_nanos() as u64;
    while (stopped || !stop.load(Ordering::Relaxed)) && now_ns() < until {
        sleep_until_ns(until.min(now_ns() + STOP_POLL.as_nanos() as u64 / 5));
    }
}

/// A processing stage: one input sample in, one output sample written in place.
pub trait Stage {
    /// Input edge payload.
    type Input: EdgePayload + ?Sized;
    /// Output edge payload.
    type Output: EdgePayload + ?Sized;

    /// Process one valid frame into the loaned output. Return a reason to reject the frame;
    /// the runner then calls [`Stage::reject`] on the same output instead.
    fn process(
        &mut self,
        header: &FrameHeader,
        input: &Self::Input,
        out: &mut Self::Output,
    ) -> Result<(), RejectReason>;

    /// Write the output for a frame rejected here or upstream (the header carries the reason).
    /// The default writes nothing: consumers check `reject_reason` before the payload.
    fn reject(&mut self, header: &FrameHeader, reason: RejectReason, out: &mut Self::Output) {
        let _ = (header, reason, out);
    }

    /// Called on every wake-up, frame or not, to service side ports (e.g. robot state).
    fn poll_side_inputs(&mut self) {}

    /// With `stages.<name>.warm_up` and the hybrid wait: called once per frame interval,
    /// shortly before the next frame is due, to run the frame's work on scratch data so the
    /// frame finds the caches warm. It runs with the hot-path pool armed. Returns false
    /// where the stage has nothing to warm up (the default): the runner then stops calling.
    fn warm_up(&mut self) -> bool {
        false
    }

    /// Called once the stage's ports exist, before the first frame: open side inputs on the
    /// thread's node. A failure stops the stage at start-up.
    fn start(&mut self, env: &StageEnv) -> Result<(), PipelineError> {
        let _ = env;
        Ok(())
    }

    /// Called once after the last frame, on the stage's thread.
    fn stop(&mut self) {}
}

/// A frame source (the capture stage): fills camera frames at the camera rate.
pub trait Source {
    /// Fill `out` for frame `sequence`, exposed at `capture_time_ns`. `Ok(false)` = the stream
    /// ended (a recording without loop).
    fn produce(
        &mut self,
        sequence: u64,
        capture_time_ns: u64,
        out: &mut CameraFrame,
    ) -> Result<bool, PipelineError>;

    /// Called once after the last frame, on the source's thread (end helper threads).
    fn stop(&mut self) {}
}

/// What the runner needs to know about its stage.
#[derive(Debug, Clone)]
pub struct StageSettings {
    /// The stage's name (its graph declaration's).
    pub name: &'static str,
    /// Its slot in the graph: index into the header's stage times.
    pub slot: usize,
    /// The edge it takes frames from (none for a source).
    pub input: Option<Edge>,
    /// The edge it publishes on.
    pub output: Edge,
    /// True for the graph's sink: it records the end-to-end latency.
    pub is_sink: bool,
    /// Processing budget, us (`[stages.NAME].budget_us` or the graph's default).
    pub budget_us: u64,
    /// Placement, priority, budget, poll mode, fault injection.
    pub cfg: StageConfig,
    /// Fail instead of warn when RT privileges are missing.
    pub require_rt: bool,
    /// End-to-end budget (recorded by the last stage), us.
    pub end_to_end_budget_us: u64,
    /// Where per-second interval snapshots go (hlog writer, live stats); none = not kept.
    pub intervals: Option<crate::stats::IntervalLink>,
}

/// Given to a stage's constructor: the node of its thread, to open side ports.
pub struct StageEnv<'a> {
    /// This thread's node.
    pub node: &'a Node<Ipc>,
    /// Service naming.
    pub transport: &'a Transport,
}

/// Apply core pinning and SCHED_FIFO to the calling thread. Returns the warnings for what was
/// not granted, or an error when `require_rt` is set.
pub fn apply_placement(
    name: &str,
    cfg: &StageConfig,
    require_rt: bool,
) -> Result<Vec<String>, PipelineError> {
    let mut warnings = Vec::new();
    let mut fail = |msg: String| -> Result<(), PipelineError> {
        if require_rt {
            Err(PipelineError::Realtime(format!("stage {name}: {msg}")))
        } else {
            warnings.push(format!("stage {name}: {msg}"));
            Ok(())
        }
    };
    if let Some(core) = cfg.core {
        if let Err(e) = pin_current_thread(core) {
            fail(e)?;
        }
    }
    if cfg.priority > 0 {
        if let Err(e) = set_fifo_priority(cfg.priority) {
            fail(e)?;
        }
    }
    Ok(warnings)
}

/// Extended report of the last stage: end-to-end latency and decision outcomes.
#[derive(Debug, Clone)]
pub struct EndToEnd {
    /// Capture time to decision published.
    pub latency: LatencyHistogram,
    /// Frames over the end-to-end budget.
    pub misses: u64,
    /// Budget, us.
    pub budget_us: u64,
}

/// What a stage thread returns.
#[derive(Debug, Clone)]
pub struct StageOutcome {
    /// Per-stage statistics.
    pub report: StageReport,
    /// End-to-end statistics (the last stage only).
    pub end_to_end: Option<EndToEnd>,
}

/// Frames a stage processes before its page faults are counted: the first touches of its
/// output samples and of a library's buffers fault once, by design.
pub const PAGE_FAULT_WARMUP_FRAMES: u64 = 10;

/// A running mean with weight 1/8 for each new value; the first value sets it.
#[derive(Debug, Default, Clone, Copy)]
struct RunningMean(u64);

impl RunningMean {
    fn observe(&mut self, value: u64) {
        self.0 = if self.0 == 0 {
            value
        } else {
            (self.0 * 7 + value) / 8
        };
    }

    fn get(self) -> u64 {
        self.0
    }
}

/// `warm_up` runs only where the mean interval between frames is over this many warm-ups
/// (the thread would otherwise idle for over twice the warm-up's work): at higher rates the
/// thread hardly sleeps and a warm-up would take the core from the frames.
pub const WARM_UP_IDLE_FACTOR: u64 = 3;

/// The calling thread's allocation and page-fault counters when a frame's processing began.
#[derive(Debug, Clone, Copy)]
struct FrameCounters {
    allocations: Option<u64>,
    pooled_allocations: Option<u64>,
    page_faults: u64,
}

impl FrameCounters {
    fn now() -> Self {
        Self {
            allocations: crate::rt::thread_allocations(),
            pooled_allocations: crate::rt::thread_pooled_allocations(),
            page_faults: crate::rt::thread_page_faults(),
        }
    }
}

/// Add what the frame allocated (every frame) and faulted (after the warm-up) to the report.
fn count_frame(report: &mut StageReport, before: FrameCounters) {
    if let (Some(b), Some(a)) = (before.allocations, crate::rt::thread_allocations()) {
        *report.allocations.get_or_insert(0) += a - b;
    }
    if let (Some(b), Some(a)) = (
        before.pooled_allocations,
        crate::rt::thread_pooled_allocations(),
    ) {
        *report.pooled_allocations.get_or_insert(0) += a - b;
    }
    if report.published >= PAGE_FAULT_WARMUP_FRAMES {
        report.page_faults += crate::rt::thread_page_faults().saturating_sub(before.page_faults);
        report.page_fault_frames += 1;
    }
}

/// Step 1's start: the thread's hot-path pool (`[stages.NAME].pool_kib`), when the binary's
/// global allocator is [`pool_alloc::PoolAllocator`]; else none. The caller holds it before
/// everything else the thread owns, so that it is released last, when every block the stage
/// took from it has come back. A pool that cannot be had is a warning, or a start-up error
/// under `require_rt`.
fn reserve_pool(
    settings: &StageSettings,
) -> Result<(Option<pool_alloc::ThreadPool>, Option<String>), PipelineError> {
    let kib = settings.cfg.pool_kib;
    if kib == 0 || !pool_alloc::is_installed() {
        return Ok((None, None));
    }
    match pool_alloc::ThreadPool::reserve(kib as usize * 1024) {
        Ok(pool) => Ok((Some(pool), None)),
        Err(e) => {
            let msg = format!(
                "stage {}: no hot-path pool of {kib} KiB ({e}); its allocations go to the system allocator",
                settings.name
            );
            if settings.require_rt {
                Err(PipelineError::Realtime(msg))
            } else {
                Ok((None, Some(msg)))
            }
        }
    }
}

/// What every stage thread keeps from start to stop: its node, report and interval recorder.
struct StageThread<'a> {
    settings: &'a StageSettings,
    node: Node<Ipc>,
    report: StageReport,
    intervals: Option<crate::stats::IntervalRecorder>,
    cpu_start_ns: u64,
}

impl<'a> StageThread<'a> {
    /// Steps 1 and 2: placement and the node.
    fn open(transport: &Transport, settings: &'a StageSettings) -> Result<Self, PipelineError> {
        let name = settings.name;
        let warnings = apply_placement(name, &settings.cfg, settings.require_rt)?;
        let node = transport.node(&format!("dynamo_{name}_{}", std::process::id()))?;
        let mut report = StageReport::new(name, settings.budget_us);
        report.warnings = warnings;
        Ok(Self {
            settings,
            node,
            report,
            intervals: None,
            cpu_start_ns: crate::rt::thread_cpu_time_ns(),
        })
    }

    /// Step 5's start: interval recording begins and the launcher hears that the ports exist.
    fn ready(&mut self, ready: Option<Sender<usize>>) {
        self.intervals = self
            .settings
            .intervals
            .clone()
            .map(|l| crate::stats::IntervalRecorder::new(l, now_ns()));
        if let Some(tx) = ready {
            let _ = tx.send(self.settings.slot);
        }
    }

    fn cpu_ns(&self) -> u64 {
        crate::rt::thread_cpu_time_ns() - self.cpu_start_ns
    }

    /// Hand the per-second interval over when it is complete.
    fn flush_interval_if_due(&mut self, drops_total: u64) {
        let cpu = self.cpu_ns();
        if let Some(rec) = &mut self.intervals {
            let now = now_ns();
            if rec.due(now) {
                rec.flush(
                    now,
                    drops_total,
                    cpu,
                    crate::rt::thread_page_faults(),
                    false,
                );
            }
        }
    }

    /// One published frame: allocations, page faults, processing and queueing times, end to
    /// end.
    fn record(
        &mut self,
        processing_ns: u64,
        queueing_ns: u64,
        end_to_end: Option<(u64, bool)>,
        before: FrameCounters,
    ) {
        count_frame(&mut self.report, before);
        self.report.published += 1;
        self.report.record(processing_ns, queueing_ns);
        if let Some(rec) = &mut self.intervals {
            rec.record(processing_ns, queueing_ns, end_to_end);
        }
    }

    /// Step 6's end: the last interval and the report.
    fn finish(mut self, drops_total: u64) -> StageReport {
        let cpu = self.cpu_ns();
        if let Some(rec) = &mut self.intervals {
            rec.flush(
                now_ns(),
                drops_total,
                cpu,
                crate::rt::thread_page_faults(),
                true,
            );
        }
        self.report.cpu_time_ns = cpu;
        self.report
    }
}

fn wait_set() -> Result<WaitSet<Ipc>, PipelineError> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| PipelineError::Transport {
            what: "creating a WaitSet".into(),
            detail: format!("{e:?}"),
        })
}

/// Make a header that an external process wrote safe to account with: what only the
/// pipeline may set is cleared (a reject reason, later stages' times, upstream losses), the
/// camera's own times are kept when plausible, and a missing or future publish or capture time
/// becomes the receive time `now_ns` (drivers that follow the contract leave the publish time
/// 0; queueing then reads 0 instead of a saturated 10 s).
pub fn sanitize_driver_header(h: &mut FrameHeader, now_ns: u64) {
    h.reject_reason = 0;
    h.frames_lost_upstream = 0;
    h.edge_sequence = 0;
    let (enter, leave) = (h.stage_enter_ns[0], h.stage_leave_ns[0]);
    h.stage_enter_ns = [0; MAX_STAGES];
    h.stage_leave_ns = [0; MAX_STAGES];
    if enter <= leave && leave <= now_ns {
        h.stage_enter_ns[0] = enter;
        h.stage_leave_ns[0] = leave;
    }
    if h.publish_time_ns == 0 || h.publish_time_ns > now_ns {
        h.publish_time_ns = now_ns;
    }
    if h.capture_time_ns == 0 || h.capture_time_ns > now_ns {
        h.capture_time_ns = h.publish_time_ns;
    }
}

/// Run one processing stage on the calling thread until `stop` is set.
///
/// `ready` receives the stage's slot once the ports exist (so a launcher can start upstream
/// stages only when nothing they publish can be lost for want of a subscriber).
pub fn run_stage<S, F>(
    transport: &Transport,
    settings: &StageSettings,
    stop: &AtomicBool,
    ready: Option<Sender<usize>>,
    make: F,
) -> Result<StageOutcome, PipelineError>
where
    S: Stage,
    F: FnOnce(&StageEnv) -> Result<S, PipelineError>,
{
    let name = settings.name;
    let (_pool, pool_warning) = reserve_pool(settings)?;
    let mut thread = StageThread::open(transport, settings)?;
    thread.report.warnings.extend(pool_warning);
    let env = StageEnv {
        node: &thread.node,
        transport,
    };
    let mut stage = make(&env)?;
    let Some(input_edge) = settings.input else {
        return Err(PipelineError::Startup(format!(
            "stage {name} has no input edge (only the source has none)"
        )));
    };
    let input = transport.subscriber_on::<S::Input>(&thread.node, input_edge)?;
    let mut output = transport.publisher_on::<S::Output>(&thread.node, settings.output)?;
    stage.start(&env)?;
    let mut e2e = EndToEnd {
        latency: LatencyHistogram::new(),
        misses: 0,
        budget_us: settings.end_to_end_budget_us,
    };
    let waitset = wait_set()?;
    let _guard =
        waitset
            .attach_notification(input.listener())
            .map_err(|e| PipelineError::Transport {
                what: format!("attaching the {name} input listener to the WaitSet"),
                detail: format!("{e:?}"),
            })?;
    thread.ready(ready);
    let mut arrivals = ArrivalPredictor::new();
    let mut wake_lead = WakeLead::default();
    let mut spin_payoff = SpinPayoff::default();
    // `warm_up`: the window last warmed for (its opening, ns), and the stage's work per run, a
    // running average over frames and warm-ups alike (a warm-up does a frame's work), ns.
    let mut warm_up = settings.cfg.warm_up;
    let mut warmed_window = 0u64;
    let mut work_ns = RunningMean::default();
    let wait_for = |timeout: Duration| {
        let _ = waitset.wait_and_process_once_with_timeout(
            |_| {
                input.drain_events();
                CallbackProgression::Continue
            },
            timeout,
        );
    };

    while !stop.load(Ordering::Relaxed) {
        thread.flush_interval_if_due(input.drops());
        // The trigger: a frame on the input edge.
        match settings.cfg.poll {
            PollMode::Wait => wait_for(STOP_POLL),
            PollMode::Busy => core::hint::spin_loop(),
            PollMode::Hybrid => {
                let now = now_ns();
                let max_sleep_ns = STOP_POLL.as_nanos() as u64;
                // How long before the window a warm-up starts: its expected work with a
                // quarter's margin (frames after a warm-up run faster than the warm-up).
                let warm_up_ns = work_ns.get() * 5 / 4;
                // Warm up once per predicted window, early enough to end before it opens, then
                // spin through the window: sleeping again would let the caches go cold. Only
                // where the thread would otherwise idle for over twice a warm-up: at higher
                // rates it hardly sleeps, and the warm-up would take the core from the frames.
                let idles_long = arrivals
                    .mean_interval_ns()
                    .is_some_and(|interval| interval > WARM_UP_IDLE_FACTOR * warm_up_ns);
                let warm_window = (warm_up && idles_long)
                    .then(|| arrivals.spin_window_ns(settings.cfg.spin_us))
                    .flatten()
                    .filter(|(open, _)| *open != warmed_window);
                if let Some((open, close)) = warm_window {
                    let start = open.saturating_sub(wake_lead.lead_ns() + warm_up_ns);
                    if (start..open).contains(&now) && !input.has_samples() {
                        warmed_window = open;
                        let _hot_path = pool_alloc::Armed::begin();
                        if !stage.warm_up() {
                            warm_up = false;
                            continue;
                        }
                        thread.report.warm_ups += 1;
                        work_ns.observe(now_ns() - now);
                        if input.has_samples() {
                            thread.report.warm_ups_overlapped += 1;
                        } else {
                            spin_until(close, || input.has_samples());
                        }
                        input.drain_events();
                        continue;
                    }
                }
                let warm_lead_ns = if warm_window.is_some() { warm_up_ns } else { 0 };
                let step = hybrid_step(
                    &arrivals,
                    settings.cfg.spin_us,
                    wake_lead.lead_ns() + warm_lead_ns,
                    now,
                    max_sleep_ns,
                );
                match step {
                    HybridStep::Sleep { for_ns } if !input.has_samples() => {
                        wait_for(Duration::from_nanos(for_ns.max(1)));
                        if for_ns < max_sleep_ns && !input.has_samples() {
                            wake_lead.observe(now + for_ns, now_ns());
                        }
                    }
                    // A frame is already waiting: take it, and its wake-up event with it (a
                    // pending event would end the next timed wait at once).
                    HybridStep::Sleep { .. } => input.drain_events(),
                    HybridStep::Spin { until_ns } if spin_payoff.should_spin() => {
                        let caught = spin_until(until_ns, || input.has_samples());
                        spin_payoff.record(caught);
                        if caught {
                            input.drain_events();
                        }
                    }
                    // Spinning does not pay here: wait for the event as `wait` does.
                    HybridStep::Spin { .. } => wait_for(STOP_POLL),
                }
            }
        }
        stage.poll_side_inputs();
        let Some(sample) = input.latest()? else {
            continue;
        };
        let _hot_path = pool_alloc::Armed::begin();
        let enter = now_ns();
        let before = FrameCounters::now();
        let mut in_header = *sample.user_header();
        if input_edge.from_drivers {
            sanitize_driver_header(&mut in_header, enter);
        }
        // The hybrid wait predicts from when frames were sent, not from when this thread
        // happened to take them.
        arrivals.observe(in_header.publish_time_ns.min(enter));
        let mut header = in_header;
        header.stage_enter_ns[settings.slot] = enter;
        let mut out = match output.loan() {
            Ok(s) => s,
            Err(_) => {
                thread.report.loan_failures += 1;
                input.add_drops(1);
                continue;
            }
        };
        let upstream_reason = RejectReason::from_code(in_header.reject_reason);
        let result = match upstream_reason {
            Some(r) => Err(r),
            None => {
                let input_frame = input.payload(&sample);
                input_frame.validate().and_then(|()| {
                    stage.process(&header, input_frame, output.payload_mut(&mut out))
                })
            }
        };
        if let Err(reason) = result {
            if upstream_reason.is_none() {
                thread.report.rejected += 1;
            }
            header.reject_reason = reason.code();
            stage.reject(&header, reason, output.payload_mut(&mut out));
        }
        drop(sample);
        spin_for_us(settings.cfg.inject_delay_us);
        let leave = now_ns();
        header.stage_leave_ns[settings.slot] = leave;
        header.frames_lost_upstream = in_header.frames_lost_upstream.saturating_add(input.drops());
        let published = output.send(out, header)?;
        let e2e_sample = settings.is_sink.then(|| {
            let e2e_ns = published.saturating_sub(header.capture_time_ns);
            let miss = e2e_ns > e2e.budget_us * 1000;
            e2e.latency.record_ns(e2e_ns);
            e2e.misses += miss as u64;
            (e2e_ns, miss)
        });
        let queueing_ns = enter.saturating_sub(in_header.publish_time_ns);
        thread.record(leave - enter, queueing_ns, e2e_sample, before);
        work_ns.observe(leave - enter);
        input.populate_new_segments();
    }
    // Frames still waiting at the stop were delivered and will not be processed: count them
    // as dropped here (for the first stage of an external camera, the driver's last frames).
    if input.latest()?.is_some() {
        input.add_drops(1);
    }
    stage.stop();
    let mut report = thread.finish(input.drops());
    report.drops = input.drops();
    report.sequence_restarts = input.restarts();
    Ok(StageOutcome {
        report,
        end_to_end: settings.is_sink.then_some(e2e),
    })
}

/// Run the frame source on the calling thread: one frame per camera period (absolute
/// deadlines, no drift, stalls skipped: [`Ticker`]) until `stop`, `max_frames` (0 =
/// unlimited) or the end of the stream.
#[allow(clippy::too_many_arguments)]
pub fn run_source<S, F>(
    transport: &Transport,
    settings: &StageSettings,
    rate_hz: f64,
    max_frames: u64,
    stop: &AtomicBool,
    ready: Option<Sender<usize>>,
    make: F,
) -> Result<StageOutcome, PipelineError>
where
    S: Source,
    F: FnOnce(&StageEnv) -> Result<S, PipelineError>,
{
    let (_pool, pool_warning) = reserve_pool(settings)?;
    let mut thread = StageThread::open(transport, settings)?;
    thread.report.warnings.extend(pool_warning);
    let env = StageEnv {
        node: &thread.node,
        transport,
    };
    let mut source = make(&env)?;
    let mut output = transport.publisher_on::<CameraFrame>(&thread.node, settings.output)?;
    let period_ns = (1e9 / rate_hz) as u64;
    thread.ready(ready);
    // The trigger: the camera period, the first frame one period from now.
    let mut ticker = Ticker::new(period_ns, now_ns() + period_ns);
    let mut sequence = 0u64;
    while max_frames == 0 || sequence < max_frames {
        thread.flush_interval_if_due(thread.report.loan_failures);
        let Some(tick) = ticker.wait(stop) else {
            break;
        };
        let _hot_path = pool_alloc::Armed::begin();
        let enter = tick.woke_ns;
        let before = FrameCounters::now();
        let mut out = match output.loan() {
            Ok(s) => s,
            Err(_) => {
                thread.report.loan_failures += 1;
                continue;
            }
        };
        let capture_time_ns = enter;
        if !source.produce(sequence, capture_time_ns, output.payload_mut(&mut out))? {
            break;
        }
        spin_for_us(settings.cfg.inject_delay_us);
        let leave = now_ns();
        let mut header = FrameHeader {
            sequence,
            capture_time_ns,
            ..Default::default()
        };
        header.stage_enter_ns[settings.slot] = enter;
        header.stage_leave_ns[settings.slot] = leave;
        output.send(out, header)?;
        thread.record(leave - enter, tick.lateness_ns(), None, before);
        sequence += 1;
    }
    linger_before_close(stop, SOURCE_LINGER);
    source.stop();
    let failures = thread.report.loan_failures;
    Ok(StageOutcome {
        report: thread.finish(failures),
        end_to_end: None,
    })
}
