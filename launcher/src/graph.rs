//! The pipeline graph, declared once: every stage with its edges, default budget and
//! constructor. The launch order, the `[stages.NAME]` sections, the stats layout, the sink and
//! the contract table `dynamo graph` prints all follow from [`pipeline_graph`].
//!
//! Adding a stage (docs/architecture.md walks through it): write its crate (an `impl Stage`
//! over its algorithm), add one [`StageNode`] here where it sits in the chain, and point the
//! next stage's input at its output edge.

use dynamo_capture::{ReplaySource, SyntheticSource};
use dynamo_cluster::ClusterStage;
use dynamo_crop::CropStage;
use dynamo_infer::InferStage;
use dynamo_io::recording::MetaOverrides;
use dynamo_pipeline::frames::{
    AffordanceMaps, CameraFrame, CropTensor, GraspCandidates, GraspDecision,
};
use dynamo_pipeline::graph::{Graph, StageDecl};
use dynamo_pipeline::runtime::{run_source, run_stage, StageOutcome, StageSettings};
use dynamo_pipeline::stats::IntervalLink;
use dynamo_pipeline::transport::{Edge, Transport};
use dynamo_pipeline::PipelineError;
use dynamo_reach::ReachStage;
use dynamo_rt_config::{CameraSource, Config, ConfigError};
use std::sync::atomic::AtomicBool;
use std::sync::mpsc::Sender;

/// What a stage's runner gets: the configuration, the transport, its settings, and the
/// launcher's controls.
pub struct StageContext<'a> {
    /// The whole configuration.
    pub cfg: &'a Config,
    /// Service naming.
    pub transport: &'a Transport,
    /// Its slot, edges, budget and placement.
    pub settings: &'a StageSettings,
    /// For a source: stop after this many frames (0 = unlimited).
    pub max_frames: u64,
    /// Set to stop.
    pub stop: &'a AtomicBool,
    /// Receives the slot once the stage's ports exist.
    pub ready: Option<Sender<usize>>,
}

/// Runs one stage on the calling thread until its stop flag (a source: or its last frame).
pub type RunFn = fn(StageContext<'_>) -> Result<StageOutcome, PipelineError>;

/// A stage of the graph: its declaration and how to run it.
#[derive(Clone, Copy)]
pub struct StageNode {
    /// Name, edges, budget.
    pub decl: StageDecl,
    /// The runner: [`run_stage`] or [`run_source`] with the stage's constructor.
    pub run: RunFn,
    /// Whether the configuration runs it in this pipeline (the capture stage does not when
    /// an external driver publishes the camera frames).
    pub runs: fn(&Config) -> bool,
}

impl AsRef<StageDecl> for StageNode {
    fn as_ref(&self) -> &StageDecl {
        &self.decl
    }
}

fn always(_: &Config) -> bool {
    true
}

fn run_capture(ctx: StageContext<'_>) -> Result<StageOutcome, PipelineError> {
    let StageContext {
        cfg,
        transport,
        settings,
        max_frames,
        stop,
        ready,
    } = ctx;
    let rate = cfg.pipeline.camera_rate_hz;
    match cfg.camera.source {
        CameraSource::Synthetic => {
            run_source(transport, settings, rate, max_frames, stop, ready, |_| {
                Ok(SyntheticSource::new(cfg))
            })
        }
        CameraSource::Replay => run_source(transport, settings, rate, max_frames, stop, ready, |_| {
            ReplaySource::open(
                std::path::Path::new(&cfg.camera.replay_dir),
                MetaOverrides::default(),
                cfg.camera.replay_loop,
                transport.camera_capacity(),
            )
        }),
        CameraSource::External => Err(PipelineError::Startup(
            "camera.source = \"external\": frames come from an external driver; there is no capture stage to run".into(),
        )),
    }
}

fn run_crop(ctx: StageContext<'_>) -> Result<StageOutcome, PipelineError> {
    run_stage(ctx.transport, ctx.settings, ctx.stop, ctx.ready, |_| {
        Ok(CropStage::new(ctx.cfg))
    })
}

fn run_infer(ctx: StageContext<'_>) -> Result<StageOutcome, PipelineError> {
    run_stage(ctx.transport, ctx.settings, ctx.stop, ctx.ready, |_| {
        InferStage::new(ctx.cfg)
    })
}

fn run_cluster(ctx: StageContext<'_>) -> Result<StageOutcome, PipelineError> {
    run_stage(ctx.transport, ctx.settings, ctx.stop, ctx.ready, |_| {
        Ok(ClusterStage::new(ctx.cfg))
    })
}

fn run_reach(ctx: StageContext<'_>) -> Result<StageOutcome, PipelineError> {
    run_stage(ctx.transport, ctx.settings, ctx.stop, ctx.ready, |_| {
        Ok(ReachStage::new(ctx.cfg))
    })
}

/// The built-in DYNAMO-GRASP pipeline: capture -> crop -> infer -> cluster -> reach.
pub fn pipeline_graph() -> Graph<StageNode> {
    let node = |decl, run, runs| StageNode { decl, run, runs };
    Graph::new(vec![
        node(
            StageDecl::publishing::<CameraFrame>(
                "capture",
                "camera frames: synthetic scenes rendered ahead, or a recording replayed",
                None,
                Edge::CAMERA,
                3_000,
            ),
            run_capture,
            |cfg| cfg.camera.source != CameraSource::External,
        ),
        node(
            StageDecl::publishing::<CropTensor>(
                "crop",
                "the target window cut into the 256x256 tensor (x, y, z, mask; r, g, b with colour)",
                Some(Edge::CAMERA),
                Edge::TENSOR,
                5_000,
            ),
            run_crop,
            always,
        ),
        node(
            StageDecl::publishing::<AffordanceMaps>(
                "infer",
                "affordance maps: the learned model (tract) or an analytic scorer",
                Some(Edge::TENSOR),
                Edge::AFFORDANCE,
                15_000,
            ),
            run_infer,
            always,
        ),
        node(
            StageDecl::publishing::<GraspCandidates>(
                "cluster",
                "ranked grasp candidates (p, v): DBSCAN clusters or best-first",
                Some(Edge::AFFORDANCE),
                Edge::CANDIDATES,
                3_000,
            ),
            run_cluster,
            always,
        ),
        node(
            StageDecl::publishing::<GraspDecision>(
                "reach",
                "the first candidate the arm can execute: IK, limits, collision, ruckig",
                Some(Edge::CANDIDATES),
                Edge::DECISION,
                3_000,
            )
            .with_side_inputs(&[Edge::ROBOT_STATE]),
            run_reach,
            always,
        ),
    ])
    .expect("the built-in graph is a chain")
}

/// The runner settings of the stage in `slot`: its edges, its budget (`[stages.NAME]` or the
/// graph's default) and placement.
pub fn settings(
    graph: &Graph<StageNode>,
    cfg: &Config,
    slot: usize,
    intervals: Option<IntervalLink>,
) -> StageSettings {
    let d = &graph.nodes()[slot].decl;
    let stage_cfg = cfg.stages.get(d.name);
    StageSettings {
        name: d.name,
        slot,
        input: d.input,
        output: d.output,
        is_sink: slot == graph.sink(),
        budget_us: stage_cfg.budget_or(d.default_budget_us),
        cfg: stage_cfg,
        require_rt: cfg.pipeline.require_rt,
        end_to_end_budget_us: cfg.pipeline.end_to_end_budget_us,
        intervals,
    }
}

/// Refuse `[stages.NAME]` tables that name no stage of the graph.
pub fn check_stage_tables(graph: &Graph<StageNode>, cfg: &Config) -> Result<(), ConfigError> {
    for (name, _) in cfg.stages.iter() {
        if graph.slot(name).is_none() {
            return Err(ConfigError::Invalid {
                key: format!("stages.{name}"),
                value: "(table)".into(),
                why: format!("no such stage; the stages are {}", graph.names()),
            });
        }
    }
    Ok(())
}

/// `cfg` with every stage's table present and its budget filled in (what `dynamo config
/// print` shows).
pub fn with_stage_defaults(graph: &Graph<StageNode>, cfg: &Config) -> Config {
    let mut out = cfg.clone();
    for d in graph.decls() {
        let mut s = cfg.stages.get(d.name);
        s.budget_us = Some(s.budget_or(d.default_budget_us));
        out.stages.0.insert(d.name.to_string(), s);
    }
    out
}

/// The graph as a Markdown table: slot, stage, input, output and its payload (bytes at the
/// default camera capacity, 1280x800 without colour), side inputs, default budget (`dynamo
/// graph`; docs/architecture.md carries a copy, checked by a test).
pub fn markdown_table(graph: &Graph<StageNode>) -> String {
    let camera = dynamo_pipeline::transport::camera_capacity(&Config::default());
    let mut s = String::from(
        "| slot | stage | input edge | output edge | output payload | bytes | side inputs | default budget_us | what it does |\n|---:|---|---|---|---|---:|---|---:|---|\n",
    );
    for (slot, d) in graph.decls().enumerate() {
        let side: Vec<&str> = d.side_inputs.iter().map(|e| e.name).collect();
        s.push_str(&format!(
            "| {slot} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            d.name,
            d.input.map_or("-", |e| e.name),
            d.output.name,
            d.output_type,
            (d.output_bytes)(&camera),
            if side.is_empty() {
                "-".to_string()
            } else {
                side.join(", ")
            },
            d.default_budget_us,
            d.summary
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stage_table_of_no_stage_is_refused_and_budgets_default_from_the_graph() {
        let g = pipeline_graph();
        let cfg = Config::from_toml_str("[stages.infer]\ncore = 0\n", "t").unwrap();
        check_stage_tables(&g, &cfg).unwrap();
        let s = settings(&g, &cfg, g.slot("infer").unwrap(), None);
        assert_eq!((s.cfg.core, s.budget_us), (Some(0), 15_000));
        assert!(!s.is_sink && settings(&g, &cfg, g.sink(), None).is_sink);
        let bad = Config::from_toml_str("[stages.segment]\ncore = 0\n", "t").unwrap();
        let e = check_stage_tables(&g, &bad).unwrap_err().to_string();
        assert!(
            e.contains("stages.segment") && e.contains("capture, crop, infer"),
            "{e}"
        );
        let full = with_stage_defaults(&g, &Config::default());
        assert_eq!(full.stages.get("reach").budget_us, Some(3_000));
    }
}
