//! Starting the stages of a graph: all as pinned threads in one process (`dynamo run`), or
//! one stage as its own process (`dynamo stage NAME`). Both talk over the same iceoryx2
//! services, named by the graph's edges.

use crate::decision_log::DecisionLog;
use crate::graph::{settings, StageContext, StageNode};
use crate::monitor::run_monitor;
use crate::report::{DecisionTally, RunReport};
use anyhow::{anyhow, Context, Result};
use dynamo_capture::ReplaySource;
use dynamo_io::recording::MetaOverrides;
use dynamo_pipeline::frames::GraspDecision;
use dynamo_pipeline::graph::Graph;
use dynamo_pipeline::runtime::{StageOutcome, STOP_POLL};
use dynamo_pipeline::stats::{interval_channels, IntervalLink};
use dynamo_pipeline::transport::Transport;
use dynamo_rt_config::{CameraSource, Config};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, Sender};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long `--frames N` waits for the last decision after the last frame was sent.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(5);
/// On a stop request: longest drain of the frames in flight (keeps "stops within 1 s").
const DRAIN_ON_STOP: Duration = Duration::from_millis(600);
/// On a stop request: the pipeline is drained once no decision came for this long.
const QUIESCENT: Duration = Duration::from_millis(150);
/// Longest wait at the end of a run for an MCAP recorder to take the last decisions.
const RECORDER_CATCH_UP: Duration = Duration::from_secs(2);

/// SIGINT and SIGTERM set this flag (installed before any stage starts).
pub fn install_signal_flag() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).context("installing signal handler")?;
    }
    Ok(stop)
}

/// What the stages check when they start, without starting them: the scorer (a model file
/// is loaded and run once) and a replay recording (opened, its first frame read).
pub fn startup_checks(cfg: &Config) -> Result<()> {
    dynamo_infer::InferStage::new(cfg).context("stage infer")?;
    if cfg.camera.source == CameraSource::Replay {
        ReplaySource::open(
            std::path::Path::new(&cfg.camera.replay_dir),
            MetaOverrides::default(),
            false,
            dynamo_pipeline::transport::camera_capacity(cfg),
        )
        .context("stage capture")?;
    }
    Ok(())
}

/// Run the stage in `slot` on the calling thread until `stop` (or, for a source,
/// `max_frames`).
#[allow(clippy::too_many_arguments)]
pub fn run_one_stage(
    graph: &Graph<StageNode>,
    cfg: &Config,
    transport: &Transport,
    slot: usize,
    max_frames: u64,
    stop: &AtomicBool,
    ready: Option<Sender<usize>>,
    intervals: Option<IntervalLink>,
) -> Result<StageOutcome> {
    let node = &graph.nodes()[slot];
    let s = settings(graph, cfg, slot, intervals);
    (node.run)(StageContext {
        cfg,
        transport,
        settings: &s,
        max_frames,
        stop,
        ready,
    })
    .with_context(|| format!("stage {}", node.decl.name))
}

/// The process-wide settings, before any stage starts: mlockall, keeping freed memory mapped
/// (docs/deployment.md, "Memory") and the PM QoS CPU latency request ("Idle states"). What the
/// machine refuses is a warning, or an error with `require_rt`. The returned value holds the
/// latency request: keep it until the stages have stopped.
fn set_up_process(cfg: &Config) -> Result<Option<dynamo_pipeline::rt::CpuLatencyRequest>> {
    let refused = |e: String| {
        if cfg.pipeline.require_rt {
            return Err(anyhow!(e));
        }
        eprintln!("warning: {e}");
        Ok(())
    };
    if cfg.pipeline.mlockall {
        dynamo_pipeline::rt::lock_all_memory().or_else(refused)?;
    }
    if cfg.pipeline.retain_freed_memory {
        dynamo_pipeline::rt::retain_freed_memory().or_else(refused)?;
    }
    let Some(us) = cfg.pipeline.cpu_latency_us else {
        return Ok(None);
    };
    match dynamo_pipeline::rt::request_cpu_latency(us) {
        Ok(request) => {
            if dynamo_pipeline::rt::cpuidle_driver().is_none() {
                eprintln!("warning: pipeline.cpu_latency_us = {us}: this machine has no cpuidle driver (idle is the CPU's halt), so the request changes nothing here");
            }
            Ok(Some(request))
        }
        Err(e) => refused(e).map(|()| None),
    }
}

/// `dynamo run`: every stage as a thread of this process; returns the run's report.
pub fn run_pipeline(
    graph: &Graph<StageNode>,
    cfg: &Config,
    max_frames: u64,
    stop: Arc<AtomicBool>,
    hlog_dir: Option<PathBuf>,
    decisions: Option<DecisionLog>,
    recorder: Option<&crate::mcap_recorder::McapRecorder>,
) -> Result<RunReport> {
    run_pipeline_inner(
        graph, cfg, max_frames, None, stop, hlog_dir, decisions, recorder,
    )
}

/// `dynamo hil`: the pipeline for a fixed time (frames until then, then drain and report).
pub fn run_pipeline_for(
    graph: &Graph<StageNode>,
    cfg: &Config,
    duration: Duration,
    stop: Arc<AtomicBool>,
) -> Result<RunReport> {
    run_pipeline_inner(graph, cfg, 0, Some(duration), stop, None, None, None)
}

#[allow(clippy::too_many_arguments)]
fn run_pipeline_inner(
    graph: &Graph<StageNode>,
    cfg: &Config,
    max_frames: u64,
    run_for: Option<Duration>,
    stop: Arc<AtomicBool>,
    hlog_dir: Option<PathBuf>,
    mut decision_log: Option<DecisionLog>,
    recorder: Option<&crate::mcap_recorder::McapRecorder>,
) -> Result<RunReport> {
    let _cpu_latency = set_up_process(cfg)?;
    let transport = Transport::from_config(cfg)?;
    let cfg = Arc::new(cfg.clone());
    // Downstream first, so nothing upstream publishes before its subscribers exist; the
    // stages this configuration does not run (the capture of an external camera) are left out.
    let order: Vec<usize> = graph
        .launch_order()
        .filter(|&slot| (graph.nodes()[slot].runs)(&cfg))
        .collect();
    // The most upstream stage that runs stops first, on its own flag, so frames in flight
    // can drain; the source (slot 0) is a stage of this process unless a driver publishes.
    let first = *order.last().expect("a graph has stages");
    let source_runs = first == 0;
    // The decision monitor subscribes before any frame is produced.
    let node = transport.node(&format!("dynamo_run_{}", std::process::id()))?;
    let decisions = transport.subscriber::<GraspDecision>(&node)?;
    let stage_stop = Arc::new(AtomicBool::new(false));
    let capture_stop = Arc::new(AtomicBool::new(false));
    // Per-second interval snapshots -> hlog files and the live stats service.
    let budgets: Vec<(usize, u64)> = order
        .iter()
        .map(|&slot| (slot, settings(graph, &cfg, slot, None).budget_us))
        .collect();
    let (hub, links) = interval_channels(&budgets);
    let monitor = {
        let (transport, stop, stages, e2e) = (
            transport.clone(),
            Arc::clone(&stage_stop),
            order
                .iter()
                .map(|&slot| (slot, graph.nodes()[slot].decl.name, slot == graph.sink()))
                .collect(),
            cfg.pipeline.end_to_end_budget_us,
        );
        std::thread::Builder::new()
            .name("dynamo-monitor".into())
            .spawn(move || run_monitor(&transport, hub, stages, e2e, hlog_dir, stop))
            .context("spawning the monitor thread")?
    };
    let mut links = links.into_iter();
    let mut handles = Vec::new();
    let started = Instant::now();
    for &slot in &order {
        let link = links.next();
        let (tx, rx) = channel();
        let flag = if slot == first {
            &capture_stop
        } else {
            &stage_stop
        };
        let (cfg, transport, thread_stop) = (Arc::clone(&cfg), transport.clone(), Arc::clone(flag));
        let graph = graph.clone();
        let name = graph.nodes()[slot].decl.name;
        let h = std::thread::Builder::new()
            .name(format!("dynamo-{name}"))
            .spawn(move || {
                run_one_stage(
                    &graph,
                    &cfg,
                    &transport,
                    slot,
                    max_frames,
                    &thread_stop,
                    Some(tx),
                    link,
                )
            })
            .context("spawning a stage thread")?;
        // Wait until its ports exist (or it failed at start-up).
        loop {
            match rx.recv_timeout(STOP_POLL) {
                Ok(_) => break,
                Err(_) if h.is_finished() => {
                    stage_stop.store(true, Ordering::Relaxed);
                    capture_stop.store(true, Ordering::Relaxed);
                    let err = h
                        .join()
                        .map_err(|_| anyhow!("stage {name} panicked"))?
                        .err();
                    for (_, other) in handles {
                        let _ = std::thread::JoinHandle::join(other);
                    }
                    // Close the remaining interval links so the monitor ends, and join it:
                    // its node must be dropped before the process exits, or its iceoryx2
                    // files stay behind.
                    drop(links);
                    let _ = monitor.join();
                    return Err(
                        err.unwrap_or_else(|| anyhow!("stage {name} stopped during start-up"))
                    );
                }
                Err(_) if stop.load(Ordering::Relaxed) => break,
                Err(_) => {}
            }
        }
        handles.push((slot, h));
    }
    let startup_s = started.elapsed().as_secs_f64();
    let mut tally = DecisionTally::new(cfg.pipeline.end_to_end_budget_us);
    let frames_start = Instant::now();
    let capture_idx = handles.iter().position(|(slot, _)| *slot == 0);
    let external = !source_runs;
    let mut capture_done_at: Option<Instant> = None;
    // Stopping (signal or --duration): the capture stops first, then the frames in flight
    // drain until no decision came for QUIESCENT, at most DRAIN_ON_STOP, so every produced
    // frame ends up decided or counted as dropped.
    let mut draining_since: Option<Instant> = None;
    let mut last_decision_at = Instant::now();
    loop {
        decisions.wait(STOP_POLL.min(QUIESCENT));
        while let Some(s) = decisions.next()? {
            tally.observe(s.user_header(), s.payload());
            if let Some(log) = &mut decision_log {
                log.write(s.user_header(), s.payload());
            }
            last_decision_at = Instant::now();
        }
        let capture_finished = capture_idx.is_none_or(|i| handles[i].1.is_finished());
        // An external camera cannot be told to stop: `--frames N` ends the run after N
        // decisions (the crop stage stops taking frames, those in flight drain).
        let enough = external && max_frames > 0 && tally.decisions >= max_frames;
        if let Some(since) = draining_since {
            let quiet = last_decision_at.elapsed() >= QUIESCENT;
            if (capture_finished && quiet) || since.elapsed() >= DRAIN_ON_STOP {
                break;
            }
            continue;
        }
        if stop.load(Ordering::Relaxed)
            || enough
            || run_for.is_some_and(|d| frames_start.elapsed() >= d)
        {
            capture_stop.store(true, Ordering::Relaxed);
            draining_since = Some(Instant::now());
            continue;
        }
        if capture_idx.is_some() {
            // `--frames N`: done once frame N-1 is decided (the capture lingers with its
            // ports open until then, so the last frames are not lost with its publisher).
            let all_in = max_frames > 0 && tally.last_sequence == Some(max_frames - 1);
            if all_in {
                break;
            }
            if capture_finished {
                let done = *capture_done_at.get_or_insert_with(Instant::now);
                if done.elapsed() > DRAIN_TIMEOUT {
                    break;
                }
            }
        }
        if handles
            .iter()
            .any(|(slot, h)| *slot != 0 && h.is_finished())
        {
            break; // a stage failed: stop the rest and report
        }
    }
    // A recorder takes its samples from the same publishers: let it catch up before they
    // close (iceoryx2 withdraws a closed publisher's samples), at most RECORDER_CATCH_UP.
    if let Some(r) = recorder {
        let since = Instant::now();
        while r.decisions_recorded() < tally.decisions && since.elapsed() < RECORDER_CATCH_UP {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    capture_stop.store(true, Ordering::Relaxed);
    stage_stop.store(true, Ordering::Relaxed);
    // Collect the last decisions that were already in flight.
    while let Some(s) = decisions.next()? {
        tally.observe(s.user_header(), s.payload());
        if let Some(log) = &mut decision_log {
            log.write(s.user_header(), s.payload());
        }
    }
    tally.monitor_drops = decisions.drops();
    let mut outcomes = Vec::new();
    let mut errors = Vec::new();
    for (slot, h) in handles {
        match h.join() {
            Ok(Ok(o)) => outcomes.push((slot, o)),
            Ok(Err(e)) => errors.push(e.to_string()),
            Err(_) => errors.push(format!("stage {} panicked", graph.nodes()[slot].decl.name)),
        }
    }
    match monitor.join() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => errors.push(format!("monitor: {e:#}")),
        Err(_) => errors.push("monitor thread panicked".into()),
    }
    outcomes.sort_by_key(|(slot, _)| *slot);
    let outcomes = outcomes.into_iter().map(|(_, o)| o).collect();
    if let Some(log) = decision_log {
        if let Err(e) = log.finish() {
            errors.push(format!("{e:#}"));
        }
    }
    Ok(RunReport::new(
        &cfg, graph, outcomes, tally, errors, startup_s,
    ))
}

/// `dynamo stage NAME`: the stage in `slot` as this process's only stage, with the monitor
/// thread publishing its live stats (so `dynamo top` shows every stage of a multi-process
/// deployment) and, with `hlog_dir`, writing its interval logs.
pub fn run_stage_process(
    graph: &Graph<StageNode>,
    cfg: &Config,
    slot: usize,
    max_frames: u64,
    stop: &AtomicBool,
    hlog_dir: Option<PathBuf>,
) -> Result<StageOutcome> {
    let _cpu_latency = set_up_process(cfg)?;
    let transport = Transport::from_config(cfg)?;
    let decl = graph.nodes()[slot].decl;
    let budget = settings(graph, cfg, slot, None).budget_us;
    let (hub, mut links) = interval_channels(&[(slot, budget)]);
    let monitor_stop = Arc::new(AtomicBool::new(false));
    let monitor = {
        let (transport, stop) = (transport.clone(), Arc::clone(&monitor_stop));
        let stages = vec![(slot, decl.name, slot == graph.sink())];
        let e2e = cfg.pipeline.end_to_end_budget_us;
        std::thread::Builder::new()
            .name("dynamo-monitor".into())
            .spawn(move || run_monitor(&transport, hub, stages, e2e, hlog_dir, stop))
            .context("spawning the monitor thread")?
    };
    let outcome = run_one_stage(
        graph,
        cfg,
        &transport,
        slot,
        max_frames,
        stop,
        None,
        links.pop(),
    );
    // The stage's link is gone with it: the monitor writes the last interval and ends.
    monitor_stop.store(true, Ordering::Relaxed);
    let monitored = monitor
        .join()
        .map_err(|_| anyhow!("monitor thread panicked"))?;
    let outcome = outcome?;
    monitored.context("monitor")?;
    Ok(outcome)
}
