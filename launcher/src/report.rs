//! The run report: per-stage and end-to-end latency table, decisions and frame accounting,
//! as a terminal table or one JSON object.

use crate::graph::StageNode;
use dynamo_pipeline::frames::{DecisionStatus, FrameHeader, GraspDecision, RejectReason};
use dynamo_pipeline::graph::Graph;
use dynamo_pipeline::latency::LatencySummary;
use dynamo_pipeline::runtime::StageOutcome;
use dynamo_rt_config::Config;
use serde::Serialize;
use std::collections::BTreeMap;

/// What the decision consumer saw.
#[derive(Debug, Default, Clone)]
pub struct DecisionTally {
    /// Decisions received.
    pub decisions: u64,
    /// Per status.
    pub by_status: BTreeMap<&'static str, u64>,
    /// Rejected frames per reason.
    pub by_reason: BTreeMap<&'static str, u64>,
    /// Highest sequence seen.
    pub last_sequence: Option<u64>,
    /// Frames lost upstream as reported by the newest decision.
    pub lost_upstream: u64,
    /// Decisions lost on the decision edge itself.
    pub monitor_drops: u64,
    /// Decisions with a trajectory: sum of durations (for the mean).
    pub trajectory_s_sum: f64,
    /// End-to-end budget, ns (0 = no deadline check).
    pub budget_ns: u64,
    /// Decisions received after capture time + budget.
    pub late: u64,
}

impl DecisionTally {
    /// A tally checking each decision against capture time + `budget_us` on receipt.
    pub fn new(budget_us: u64) -> Self {
        Self {
            budget_ns: budget_us * 1000,
            ..Default::default()
        }
    }

    /// Count one decision.
    pub fn observe(&mut self, h: &FrameHeader, d: &GraspDecision) {
        self.decisions += 1;
        if self.budget_ns > 0 && dynamo_pipeline::rt::now_ns() > h.capture_time_ns + self.budget_ns
        {
            self.late += 1;
        }
        let status = DecisionStatus::from_code(d.status).map_or("invalid_status", |s| s.name());
        *self.by_status.entry(status).or_default() += 1;
        if d.status == DecisionStatus::Rejected as u32 {
            let r = RejectReason::from_code(d.reason).map_or("unknown", |r| r.name());
            *self.by_reason.entry(r).or_default() += 1;
        }
        if d.status == DecisionStatus::Grasp as u32 {
            self.trajectory_s_sum += d.trajectory_duration_s;
        }
        if self.last_sequence.is_none_or(|s| h.sequence >= s) {
            self.last_sequence = Some(h.sequence);
            self.lost_upstream = h.frames_lost_upstream;
        }
    }
}

/// One stage's row.
#[derive(Debug, Serialize)]
pub struct StageRow {
    /// Stage name.
    pub name: &'static str,
    /// Processing time.
    pub processing: LatencySummary,
    /// Queueing delay (upstream publish to stage start).
    pub queueing: LatencySummary,
    /// Budget, us.
    pub budget_us: u64,
    /// Frames over budget.
    pub misses: u64,
    /// Frames lost on the stage's input edge.
    pub drops: u64,
    /// Frames published.
    pub published: u64,
    /// Frames first rejected here.
    pub rejected: u64,
    /// Thread CPU time, ms.
    pub cpu_ms: f64,
    /// Heap allocations per processed frame on the hot path that reached the system
    /// allocator (None = not counted).
    pub allocations_per_frame: Option<f64>,
    /// Allocations per processed frame the stage's hot-path pool served (None = not counted).
    pub pooled_allocations_per_frame: Option<f64>,
    /// Page faults per processed frame after the first ten (None = no frame past those).
    pub page_faults_per_frame: Option<f64>,
    /// Warm-up runs (`stages.<name>.warm_up`).
    pub warm_ups: u64,
    /// Warm-ups a frame arrived during (it waited for the warm-up's end).
    pub warm_ups_overlapped: u64,
}

/// End-to-end row.
#[derive(Debug, Serialize)]
pub struct EndToEndRow {
    /// Capture to decision published.
    pub latency: LatencySummary,
    /// Budget, us.
    pub budget_us: u64,
    /// Frames over budget.
    pub misses: u64,
}

/// Frame accounting: every produced frame is decided or counted as dropped.
#[derive(Debug, Serialize)]
pub struct Accounting {
    /// Frames the capture stage published; with an external camera, the frames the camera
    /// service delivered to the crop stage plus those lost on it (sequence gaps). None only
    /// when neither stage ran in this process.
    pub produced: Option<u64>,
    /// Decisions received.
    pub decided: u64,
    /// Frames dropped, summed over all edges.
    pub dropped: u64,
    /// produced - decided - dropped: frames unaccounted for (0 in a healthy run).
    pub unaccounted: Option<i64>,
    /// Times the camera's sequence numbering restarted (a restarted driver or a second
    /// publisher on the camera service); frames across a restart are still counted.
    pub camera_restarts: u64,
}

/// The whole report.
#[derive(Debug, Serialize)]
pub struct RunReport {
    /// Stage rows in frame order.
    pub stages: Vec<StageRow>,
    /// End to end.
    pub end_to_end: Option<EndToEndRow>,
    /// Decisions per status.
    pub decisions: BTreeMap<&'static str, u64>,
    /// Rejected frames per reason.
    pub rejects: BTreeMap<&'static str, u64>,
    /// Frame accounting.
    pub frames: Accounting,
    /// Mean trajectory duration of grasp decisions, s.
    pub mean_trajectory_s: f64,
    /// Decisions that reached the run's decision monitor after their deadline.
    pub late_decisions: u64,
    /// Start-up time (threads, ports, rendering ahead), s.
    pub startup_s: f64,
    /// Warnings (RT privileges).
    pub warnings: Vec<String>,
    /// Stage errors.
    pub errors: Vec<String>,
    /// Service prefix used.
    pub prefix: String,
}

impl RunReport {
    /// Assemble from the stage outcomes and the decision tally.
    pub fn new(
        cfg: &Config,
        graph: &Graph<StageNode>,
        outcomes: Vec<StageOutcome>,
        tally: DecisionTally,
        errors: Vec<String>,
        startup_s: f64,
    ) -> Self {
        let mut warnings = Vec::new();
        let mut e2e = None;
        let mut stages = Vec::new();
        let mut produced = None;
        let mut delivered = None;
        let mut camera_restarts = 0;
        let mut dropped = tally.monitor_drops;
        // The source publishes the frames; the stage after it takes them off the camera edge.
        let source = graph.decls().next().map(|d| d.name);
        let camera_consumer = graph.decls().nth(1).map(|d| d.name);
        for o in &outcomes {
            let r = &o.report;
            warnings.extend(r.warnings.iter().cloned());
            if Some(r.name) == source {
                produced = Some(r.published);
                // A source's failed loans are frames it never published.
                dropped += r.loan_failures;
            }
            if Some(r.name) == camera_consumer {
                // What the camera service delivered, received or lost on the edge; a stage's
                // failed loans are already among its input drops.
                delivered = Some(r.published + r.drops);
                camera_restarts = r.sequence_restarts;
            }
            dropped += r.drops;
            stages.push(StageRow {
                name: r.name,
                processing: r.processing.summary(),
                queueing: r.queueing.summary(),
                budget_us: r.budget_us,
                misses: r.misses,
                drops: r.drops,
                published: r.published,
                rejected: r.rejected,
                cpu_ms: r.cpu_time_ns as f64 / 1e6,
                allocations_per_frame: r.allocations.map(|a| a as f64 / r.published.max(1) as f64),
                pooled_allocations_per_frame: r
                    .pooled_allocations
                    .map(|a| a as f64 / r.published.max(1) as f64),
                page_faults_per_frame: (r.page_fault_frames > 0)
                    .then(|| r.page_faults as f64 / r.page_fault_frames as f64),
                warm_ups: r.warm_ups,
                warm_ups_overlapped: r.warm_ups_overlapped,
            });
            if let Some(e) = &o.end_to_end {
                e2e = Some(EndToEndRow {
                    latency: e.latency.summary(),
                    budget_us: e.budget_us,
                    misses: e.misses,
                });
            }
        }
        let grasps = tally.by_status.get("grasp").copied().unwrap_or(0);
        Self {
            stages,
            end_to_end: e2e,
            frames: Accounting {
                produced: produced.or(delivered),
                decided: tally.decisions,
                dropped,
                unaccounted: produced
                    .or(delivered)
                    .map(|p| p as i64 - tally.decisions as i64 - dropped as i64),
                camera_restarts,
            },
            decisions: tally.by_status,
            rejects: tally.by_reason,
            late_decisions: tally.late,
            mean_trajectory_s: if grasps > 0 {
                tally.trajectory_s_sum / grasps as f64
            } else {
                0.0
            },
            startup_s,
            warnings,
            errors,
            prefix: cfg.pipeline.service_prefix(),
        }
    }

    /// The table for a terminal.
    pub fn table(&self) -> String {
        let mut s = String::new();
        s.push_str(&format!(
            "{:<12} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7} {:>6} {:>9} {:>9} {:>8} {:>8} {:>8}\n",
            "stage",
            "count",
            "p50_us",
            "p90_us",
            "p99_us",
            "p99.9_us",
            "max_us",
            "budget",
            "misses",
            "drops",
            "q_p50_us",
            "q_p99_us",
            "allocs/f",
            "pool/f",
            "faults/f"
        ));
        let row = |name: &str,
                   l: &LatencySummary,
                   budget: u64,
                   misses: u64,
                   drops: String,
                   q: Option<&LatencySummary>,
                   allocs: Option<f64>,
                   pooled: Option<f64>,
                   faults: Option<f64>| {
            let (qp50, qp99) = q.map_or(("-".to_string(), "-".to_string()), |q| {
                (format!("{:.1}", q.p50_us), format!("{:.1}", q.p99_us))
            });
            format!(
                "{:<12} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9} {:>7} {:>6} {:>9} {:>9} {:>8} {:>8} {:>8}\n",
                name,
                l.count,
                l.p50_us,
                l.p90_us,
                l.p99_us,
                l.p999_us,
                l.max_us,
                budget,
                misses,
                drops,
                qp50,
                qp99,
                allocs.map_or("-".to_string(), |a| format!("{a:.1}")),
                pooled.map_or("-".to_string(), |a| format!("{a:.1}")),
                faults.map_or("-".to_string(), |f| format!("{f:.1}"))
            )
        };
        for st in &self.stages {
            s.push_str(&row(
                st.name,
                &st.processing,
                st.budget_us,
                st.misses,
                st.drops.to_string(),
                Some(&st.queueing),
                st.allocations_per_frame,
                st.pooled_allocations_per_frame,
                st.page_faults_per_frame,
            ));
        }
        if let Some(e) = &self.end_to_end {
            s.push_str(&row(
                "end_to_end",
                &e.latency,
                e.budget_us,
                e.misses,
                "-".into(),
                None,
                None,
                None,
                None,
            ));
        }
        let f = &self.frames;
        let opt = |v: Option<i64>| v.map_or("-".to_string(), |v| v.to_string());
        s.push_str(&format!(
            "frames: produced {} decided {} dropped {} unaccounted {}\n",
            opt(f.produced.map(|p| p as i64)),
            f.decided,
            f.dropped,
            opt(f.unaccounted)
        ));
        if f.camera_restarts > 0 {
            s.push_str(&format!(
                "camera sequence restarted {} time(s): a restarted driver or a second publisher on the camera service\n",
                f.camera_restarts
            ));
        }
        let list = |m: &BTreeMap<&str, u64>| {
            m.iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        s.push_str(&format!("decisions: {}\n", list(&self.decisions)));
        if !self.rejects.is_empty() {
            s.push_str(&format!("rejected frames: {}\n", list(&self.rejects)));
        }
        for st in self.stages.iter().filter(|st| st.warm_ups > 0) {
            s.push_str(&format!(
                "{} warm-ups: {} ({} with a frame arriving during one)\n",
                st.name, st.warm_ups, st.warm_ups_overlapped
            ));
        }
        if self.mean_trajectory_s > 0.0 {
            s.push_str(&format!(
                "mean trajectory to the entry: {:.3} s\n",
                self.mean_trajectory_s
            ));
        }
        for w in &self.warnings {
            s.push_str(&format!("warning: {w}\n"));
        }
        for e in &self.errors {
            s.push_str(&format!("error: {e}\n"));
        }
        s
    }
}

/// The median, 99th percentile and maximum of `values` (sorted in place; nearest rank), or
/// `None` when there are none: the three numbers the robot bridge, execution and `dynamo
/// robot state` report for their inter-arrival times and latencies.
pub fn p50_p99_max(values: &mut [f64]) -> Option<[f64; 3]> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let at = |p: f64| values[((values.len() - 1) as f64 * p) as usize];
    Some([at(0.5), at(0.99), at(1.0)])
}
