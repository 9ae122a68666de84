//! The thesis' Table 3.4 protocol: each method picks grasps through the pipeline's own
//! stages, the simulator executes them.
//!
//! For every held-out scene (seed `S + i`) and method:
//! 1. the scene is settled, observed and cropped exactly as for the dataset;
//! 2. the method's [`Decider`] (the pipeline's decision chain) scores the tensor (centroid,
//!    seal, or the ONNX model) and ranks the map into candidates, as the infer and cluster
//!    stages do, but up to [`RANKED_CANDIDATES`] of them;
//! 3. as the reach stage does, candidates the arm cannot reach are skipped; the first
//!    reachable one among the first `cluster.max_candidates` (the pipeline's depth) is the
//!    method's decision, and each of the `grasps` attempts executes it
//!    (`Protocol::Decision`, the default: what the pipeline would do five times with this
//!    frame), or attempt k executes the k-th reachable candidate (`Protocol::Ranked`, cycled
//!    when there are fewer). Each attempt draws its own controller and seal-force noise and
//!    starts from the settled state (the scene is reset between attempts). No reachable
//!    candidate: every attempt of that scene fails with the first refusal;
//! 4. a scene's success rate is successes / grasps; the table gives the mean and the
//!    standard deviation across scenes per method.
//!
//! Attempt k of a scene draws the same noise for every method, so methods that choose the
//! same point get the same outcome.

use crate::config::SimConfig;
use crate::episode::{command_of, prepare, reachable, Episode};
use crate::grasp::{execute, GraspResult, GraspRig, Outcome};
use crate::label::{attempt_seed, counts_line, outcome_counts, refusal_counts, touch_counts};
use dynamo_contract::GraspCandidate;
use dynamo_grasp::crop::CropScratch;
use dynamo_grasp::planner::ReachPlanner;
use dynamo_grasp::Decider;
use dynamo_rt_config::{ApproachSource, BuiltinModel, Config, Scorer as ScorerKind};
use dynamo_vlm::{VlmConfig, VlmFrame, VlmSelector};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Candidates ranked per scene before the reach filter.
const RANKED_CANDIDATES: usize = 32;

/// A method under evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// A scorer of the pipeline's decision chain.
    Scorer {
        /// Its scorer.
        kind: ScorerKind,
        /// For `model-msr` and `model-no-penalty`: the built-in ablation model. `model` runs
        /// `infer.model_path` or `infer.builtin_model`.
        builtin: Option<BuiltinModel>,
    },
    /// The thesis' VLM zero-shot method (chapter 4; `dynamo_vlm`), through its answer cache;
    /// needs [`EvalPlan::vlm`].
    Vlm,
    /// The GRASP-OPT model's affordance map with the normal approach
    /// (`cluster.approach = "normal"`): what its learnt angles add, on the same ranking.
    GraspOptNormal,
}

/// The method names `--methods` takes, in the thesis' Table 3.4 order, then the VLM method.
pub const METHOD_NAMES: [&str; 9] = [
    "model",
    "model-msr",
    "model-no-penalty",
    "model-rgb",
    "grasp-opt",
    "grasp-opt-normal",
    "seal",
    "centroid",
    "vlm",
];

impl Method {
    /// Parse a method name ([`METHOD_NAMES`]).
    pub fn parse(s: &str) -> Result<Self, String> {
        let scorer = |kind, builtin| Ok(Self::Scorer { kind, builtin });
        match s.trim() {
            "centroid" => scorer(ScorerKind::Centroid, None),
            "seal" => scorer(ScorerKind::Seal, None),
            "model" => scorer(ScorerKind::Model, None),
            "model-msr" => scorer(ScorerKind::Model, Some(BuiltinModel::DynamoGraspMsr)),
            "model-no-penalty" => {
                scorer(ScorerKind::Model, Some(BuiltinModel::DynamoGraspNoPenalty))
            }
            "model-rgb" => scorer(ScorerKind::Model, Some(BuiltinModel::DynamoGraspRgb)),
            "grasp-opt" => scorer(ScorerKind::Model, Some(BuiltinModel::GraspOpt)),
            "grasp-opt-normal" => Ok(Self::GraspOptNormal),
            "vlm" => Ok(Self::Vlm),
            other => Err(format!(
                "--methods: unknown method {other:?} (expected {})",
                METHOD_NAMES.join(", ")
            )),
        }
    }

    /// Name in tables and files.
    pub fn name(&self) -> &'static str {
        match *self {
            Self::Vlm => "vlm",
            Self::GraspOptNormal => "grasp-opt-normal",
            Self::Scorer { kind, builtin } => match (kind, builtin) {
                (ScorerKind::Centroid, _) => "centroid",
                (ScorerKind::Seal, _) => "seal",
                (ScorerKind::Model, Some(BuiltinModel::DynamoGraspMsr)) => "model-msr",
                (ScorerKind::Model, Some(BuiltinModel::DynamoGraspNoPenalty)) => "model-no-penalty",
                (ScorerKind::Model, Some(BuiltinModel::DynamoGraspRgb)) => "model-rgb",
                (ScorerKind::Model, Some(BuiltinModel::GraspOpt)) => "grasp-opt",
                (ScorerKind::Model, _) => "model",
            },
        }
    }

    /// The name of the learned model the method runs (`grasp-opt-normal` runs GRASP-OPT's),
    /// none for the analytic methods and the VLM.
    pub fn model_key(&self) -> Option<&'static str> {
        match *self {
            Self::Vlm
            | Self::Scorer {
                kind: ScorerKind::Centroid | ScorerKind::Seal,
                ..
            } => None,
            Self::GraspOptNormal => Some("grasp-opt"),
            Self::Scorer { .. } => Some(self.name()),
        }
    }

    /// Parse `--model-file`'s `METHOD=PATH`: a learned method's name and an ONNX file.
    pub fn parse_model_file(s: &str) -> Result<(&'static str, String), String> {
        let (name, path) = s.split_once('=').ok_or_else(|| {
            format!("--model-file {s:?}: expected METHOD=PATH, e.g. model-msr=runs/msr/model.onnx")
        })?;
        let key = Self::parse(name)?
            .model_key()
            .ok_or_else(|| format!("--model-file {s:?}: method {name:?} runs no learned model"))?;
        if path.is_empty() {
            return Err(format!("--model-file {s:?}: empty path"));
        }
        Ok((key, path.to_string()))
    }

    /// What the method is, for the table (the thesis' column names).
    pub fn description(&self) -> &'static str {
        match self.name() {
            "model" => "DYNAMO-GRASP (Dyn(Full): L_Ymax, p_move penalty)",
            "model-msr" => "Dyn w/ MSR (plain MSE loss)",
            "model-no-penalty" => "Dyn w/o PEN (plain MSE, labels without p_move)",
            "model-rgb" => "DYNAMO-GRASP RGB (x, y, z, mask, r, g, b)",
            "grasp-opt" => "GRASP-OPT (affordance, roll, pitch; approach from the angles)",
            "grasp-opt-normal" => "GRASP-OPT's affordance, approach = minus the normal",
            "seal" => "DexNet 3.0 stand-in: analytic seal x gravity wrench, not GQ-CNN 3.0",
            "vlm" => "VLM zero-shot (thesis ch. 4), three prompted rounds",
            _ => "Centroid",
        }
    }
}

/// Which candidates the attempts of one scene execute.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    /// Every attempt executes the method's decision: its best candidate the reach stage
    /// accepts, what the pipeline would do with this frame (the default).
    Decision,
    /// Attempt k executes the k-th reachable candidate in the method's ranking (cycled when
    /// there are fewer).
    Ranked,
}

impl Protocol {
    /// Parse `decision` or `ranked`.
    pub fn parse(s: &str) -> Result<Self, String> {
        match s {
            "decision" => Ok(Self::Decision),
            "ranked" => Ok(Self::Ranked),
            other => Err(format!("--protocol {other:?}: expected decision or ranked")),
        }
    }

    /// Name in tables.
    pub fn name(self) -> &'static str {
        match self {
            Self::Decision => "decision",
            Self::Ranked => "ranked",
        }
    }
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// Held-out scenes.
    pub scenes: usize,
    /// Grasps executed per scene and method (thesis: 5).
    pub grasps: usize,
    /// First seed; scene i uses seed + i.
    pub seed: u64,
    /// Methods, in table order.
    pub methods: Vec<Method>,
    /// Worker threads.
    pub jobs: usize,
    /// Which candidates the attempts execute.
    pub protocol: Protocol,
    /// The VLM method's settings (required when `methods` holds [`Method::Vlm`]).
    pub vlm: Option<VlmConfig>,
    /// ONNX files that replace a learned method's model, by [`Method::model_key`]
    /// (`dynamo eval --model-file model-msr=runs/msr/model.onnx`): how retrained ablations
    /// are evaluated on the same scenes and noise as the built-in ones.
    pub model_files: Vec<(&'static str, String)>,
    /// The settings that differ from the built-in defaults, as `key = value` (pipeline
    /// configuration, then `sim.` keys): eval.md states them, so a table says what it ran.
    pub settings: Vec<String>,
}

impl EvalPlan {
    /// The file that replaces `m`'s model, if any.
    pub fn model_file(&self, m: &Method) -> Option<&str> {
        let key = m.model_key()?;
        self.model_files
            .iter()
            .find(|(k, _)| *k == key)
            .map(|(_, f)| f.as_str())
    }
}

/// One method on one scene.
#[derive(Debug, Clone)]
pub struct SceneOutcome {
    /// Attempts that sealed.
    pub successes: usize,
    /// Every attempt's result.
    pub attempts: Vec<GraspResult>,
    /// The camera pixel each attempt aimed at (none when nothing was reachable: then the
    /// first proposal's, if any).
    pub pixels: Vec<Option<[f32; 2]>>,
    /// Candidates the method proposed (before the reach filter).
    pub proposed: usize,
    /// Of those, reachable.
    pub reachable: usize,
}

/// One scene, every method.
#[derive(Debug, Clone)]
pub struct SceneEval {
    /// Scene index.
    pub index: usize,
    /// Seed asked for.
    pub seed: u64,
    /// Per method, plan order.
    pub methods: Vec<SceneOutcome>,
}

/// Per-method totals.
#[derive(Debug, Clone)]
pub struct MethodSummary {
    /// Method name.
    pub name: &'static str,
    /// What it is (the thesis' column).
    pub description: &'static str,
    /// Mean scene success rate.
    pub success_rate: f64,
    /// Standard deviation of the scene success rate across scenes (n - 1).
    pub std_across_scenes: f64,
    /// Picks executed.
    pub picks: usize,
    /// Picks that sealed.
    pub successes: usize,
    /// Outcome counts of the attempts executed or refused, [`Outcome::ALL`] order.
    pub outcomes: [u64; 8],
    /// Picks in scenes where the method proposed no candidate at all: failures, but neither
    /// a physical miss nor a refusal, so in no outcome column.
    pub no_candidate: u64,
    /// Scenes with no reachable candidate.
    pub scenes_without_reachable: usize,
    /// The reach stage's refusals (`arm_collision`, `unreachable`) by reason, and what the
    /// tool touched first where that ended an attempt (`collision`, `missed_target`).
    pub causes: BTreeMap<String, u64>,
    /// Against the plan's first method on the same scenes: the mean per-scene difference of
    /// success rates and the half-width of its 95 % confidence interval (paired, normal
    /// approximation: 1.96 sd / sqrt(n)). None for the first method itself.
    pub paired_vs_first: Option<(f64, f64)>,
}

/// Mean and 95 % confidence half-width of the per-scene differences `a - b`.
fn paired_difference(a: &[f64], b: &[f64]) -> (f64, f64) {
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let n = d.len() as f64;
    let mean = d.iter().sum::<f64>() / n;
    if d.len() < 2 {
        return (mean, f64::NAN);
    }
    let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, 1.96 * (var / n).sqrt())
}

/// One method's state: the pipeline's [`Decider`] ranking up to [`RANKED_CANDIDATES`], or
/// the VLM method.
enum MethodState {
    Decider(Box<Decider>),
    Vlm(Box<VlmSelector>),
}

fn method_states(cfg: &Config, plan: &EvalPlan) -> Result<Vec<MethodState>, String> {
    plan.methods
        .iter()
        .map(|m| match *m {
            Method::Scorer { kind, builtin } => {
                decider_state(cfg, m, kind, builtin, plan.model_file(m), None)
            }
            Method::GraspOptNormal => decider_state(
                cfg,
                m,
                ScorerKind::Model,
                Some(BuiltinModel::GraspOpt),
                plan.model_file(m),
                Some(ApproachSource::Normal),
            ),
            Method::Vlm => {
                let vlm = plan
                    .vlm
                    .as_ref()
                    .ok_or("method vlm: no [vlm] settings given")?;
                Ok(MethodState::Vlm(Box::new(
                    VlmSelector::new(cfg, vlm).map_err(|e| format!("method vlm: {e}"))?,
                )))
            }
        })
        .collect()
}

/// The pipeline's decision chain for a scorer method: `builtin` replaces the configured
/// model, `file` (from `--model-file`) both, `approach` the configured approach source.
fn decider_state(
    cfg: &Config,
    m: &Method,
    kind: ScorerKind,
    builtin: Option<BuiltinModel>,
    file: Option<&str>,
    approach: Option<ApproachSource>,
) -> Result<MethodState, String> {
    let mut cfg = cfg.clone();
    cfg.infer.scorer = kind;
    if let Some(b) = builtin {
        cfg.infer.builtin_model = b;
        cfg.infer.model_path.clear();
    }
    if let Some(f) = file {
        cfg.infer.model_path = f.to_string();
    }
    if let Some(a) = approach {
        cfg.cluster.approach = a;
    }
    cfg.cluster.max_candidates = RANKED_CANDIDATES;
    Ok(MethodState::Decider(Box::new(
        Decider::new(&cfg).map_err(|e| format!("method {}: {e}", m.name()))?,
    )))
}

/// Candidates of one method on one episode, ranked (the decision's score and rank steps),
/// before the reach filter; none when the scorer rejects the tensor.
pub fn ranked_candidates(decider: &mut Decider, ep: &Episode, out: &mut [GraspCandidate]) -> usize {
    decider.rank_tensor(&ep.tensor, out).unwrap_or(0)
}

/// The VLM method's view of an episode's frame.
pub fn vlm_frame(ep: &Episode) -> VlmFrame {
    let f = &ep.frame;
    VlmFrame {
        width: f.width as usize,
        height: f.height as usize,
        intrinsics: f.intrinsics,
        depth_m: f.depth.iter().map(|&c| c as f32 * f.depth_unit_m).collect(),
        mask: f.mask.clone(),
        target_id: f.target_id,
        rgb: None,
    }
}

/// The VLM method's ranking on one episode (at most `out.len()`); a frame it cannot answer
/// about, or answers it cannot parse, give none (the scene fails); a failed exchange (no
/// endpoint, not cached, HTTP) stops the evaluation.
fn vlm_candidates(
    sel: &mut VlmSelector,
    ep: &Episode,
    out: &mut [GraspCandidate],
) -> Result<usize, String> {
    match sel.select(&vlm_frame(ep), &ep.tensor) {
        Ok(s) => {
            let n = s.ranked.len().min(out.len());
            out[..n].copy_from_slice(&s.ranked[..n]);
            Ok(n)
        }
        Err(e) if e.is_frame_failure() => Ok(0),
        Err(e) => Err(format!("scene seed {}: method vlm: {e}", ep.seed)),
    }
}

/// One evaluation thread's preallocated state.
struct Worker {
    planner: ReachPlanner,
    scratch: CropScratch,
    states: Vec<MethodState>,
    rig: GraspRig,
}

fn eval_scene(
    cfg: &Config,
    sim: &SimConfig,
    plan: &EvalPlan,
    index: usize,
    w: &mut Worker,
) -> Result<SceneEval, String> {
    let Worker {
        planner,
        scratch,
        states,
        rig,
    } = w;
    let seed = plan.seed.wrapping_add(index as u64);
    let ep = prepare(cfg, sim, planner, scratch, seed).map_err(|e| e.to_string())?;
    let target = ep.frame.target_id as u8;
    let mut methods = Vec::with_capacity(states.len());
    let mut cands = [GraspCandidate::default(); RANKED_CANDIDATES];
    for st in states.iter_mut() {
        let n = match st {
            MethodState::Decider(d) => ranked_candidates(d, &ep, &mut cands),
            MethodState::Vlm(v) => vlm_candidates(v, &ep, &mut cands)?,
        };
        // As the reach stage does: skip what the arm cannot reach, remembering why the first
        // proposal was refused (every attempt fails with it when nothing is reachable). The
        // decision looks as deep as the pipeline (`cluster.max_candidates`); the ranked
        // protocol may look further.
        let depth = match plan.protocol {
            Protocol::Decision => n.min(cfg.cluster.max_candidates),
            Protocol::Ranked => n,
        };
        let mut reach: Vec<GraspCandidate> = Vec::new();
        let mut first_refusal = None;
        for c in &cands[..depth] {
            if reach.len() >= plan.grasps {
                break;
            }
            match reachable(planner, &ep, c) {
                Ok(()) => reach.push(*c),
                Err(r) => {
                    first_refusal.get_or_insert(r);
                }
            }
        }
        let mut attempts = Vec::with_capacity(plan.grasps);
        let mut pixels = Vec::with_capacity(plan.grasps);
        for k in 0..plan.grasps {
            let r = if reach.is_empty() {
                match first_refusal {
                    Some((outcome, refusal)) => GraspResult::from_refusal(outcome, refusal),
                    // Nothing proposed: the summary counts these as `no_candidate`.
                    None => GraspResult::from_outcome(Outcome::MissedTarget),
                }
            } else {
                let c = match plan.protocol {
                    Protocol::Decision => &reach[0],
                    Protocol::Ranked => &reach[k % reach.len()],
                };
                pixels.push(Some([c.pixel_u, c.pixel_v]));
                let seed = attempt_seed(ep.scene_seed, 1_000_000 + k as u64);
                execute(
                    &ep.settled,
                    target,
                    &command_of(&ep, c),
                    sim,
                    rig,
                    seed,
                    false,
                )
            };
            if reach.is_empty() {
                pixels.push((n > 0).then(|| [cands[0].pixel_u, cands[0].pixel_v]));
            }
            attempts.push(r);
        }
        methods.push(SceneOutcome {
            successes: attempts
                .iter()
                .filter(|r| r.outcome == Outcome::Success)
                .count(),
            attempts,
            pixels,
            proposed: n,
            reachable: reach.len(),
        });
    }
    Ok(SceneEval {
        index,
        seed,
        methods,
    })
}

/// Run the evaluation; `progress(scenes done)` after each scene.
pub fn evaluate(
    cfg: &Config,
    sim: &SimConfig,
    plan: &EvalPlan,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Vec<SceneEval>, String> {
    sim.validate().map_err(|e| e.to_string())?;
    if plan.scenes == 0 || plan.grasps == 0 || plan.methods.is_empty() {
        return Err("--scenes, --grasps and --methods must be non-empty".into());
    }
    // Fail before any scene when a method cannot start (e.g. a bad model file).
    drop(method_states(cfg, plan)?);
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let jobs = plan.jobs.clamp(1, 64);
    let results: Vec<Result<SceneEval, String>> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..jobs)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    let states = match method_states(cfg, plan) {
                        Ok(s) => s,
                        Err(e) => return vec![Err(e)],
                    };
                    let mut worker = Worker {
                        planner: ReachPlanner::new(cfg),
                        scratch: CropScratch::new(),
                        states,
                        rig: GraspRig::from_config(cfg),
                    };
                    loop {
                        let index = next.fetch_add(1, Ordering::Relaxed);
                        if index >= plan.scenes {
                            break;
                        }
                        mine.push(eval_scene(cfg, sim, plan, index, &mut worker));
                        progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                    }
                    mine
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().expect("evaluation worker panicked"))
            .collect()
    });
    let mut scenes = results.into_iter().collect::<Result<Vec<_>, _>>()?;
    scenes.sort_by_key(|s| s.index);
    Ok(scenes)
}

/// Per-method summary of an evaluation.
pub fn summarise(plan: &EvalPlan, scenes: &[SceneEval]) -> Vec<MethodSummary> {
    let rates_of = |m: usize| -> Vec<f64> {
        scenes
            .iter()
            .map(|s| s.methods[m].successes as f64 / plan.grasps as f64)
            .collect()
    };
    let first = rates_of(0);
    plan.methods
        .iter()
        .enumerate()
        .map(|(m, method)| {
            let rates = rates_of(m);
            let n = rates.len() as f64;
            let mean = rates.iter().sum::<f64>() / n;
            let var = if rates.len() > 1 {
                rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0)
            } else {
                0.0
            };
            let proposing = |s: &&SceneEval| s.methods[m].proposed > 0;
            let attempts = || {
                scenes
                    .iter()
                    .filter(proposing)
                    .flat_map(|s| &s.methods[m].attempts)
            };
            let outcomes = outcome_counts(attempts());
            let reach = refusal_counts(attempts()).into_iter();
            let sweep = touch_counts(attempts()).into_iter();
            let causes = (reach.map(|(k, n)| (format!("reach: {k}"), n)))
                .chain(sweep.map(|(k, n)| (format!("sweep: {k}"), n)))
                .collect();
            let no_candidate = scenes
                .iter()
                .filter(|s| !proposing(s))
                .map(|s| s.methods[m].attempts.len() as u64)
                .sum();
            MethodSummary {
                name: method.name(),
                description: method.description(),
                success_rate: mean,
                std_across_scenes: var.sqrt(),
                picks: scenes.len() * plan.grasps,
                successes: scenes.iter().map(|s| s.methods[m].successes).sum(),
                outcomes,
                no_candidate,
                scenes_without_reachable: scenes
                    .iter()
                    .filter(|s| s.methods[m].reachable == 0)
                    .count(),
                causes,
                paired_vs_first: (m > 0).then(|| paired_difference(&rates, &first)),
            }
        })
        .collect()
}

/// The markdown table.
pub fn markdown(plan: &EvalPlan, rows: &[MethodSummary]) -> String {
    let mut s = format!(
        "Simulated picking, {} held-out scenes (seeds {}..{}) x {} grasps per method\n\n",
        plan.scenes,
        plan.seed,
        plan.seed + plan.scenes as u64,
        plan.grasps
    );
    for (key, file) in &plan.model_files {
        s.push_str(&format!("`{key}` runs the model in `{file}`.\n"));
    }
    if !plan.settings.is_empty() {
        let list: Vec<String> = plan.settings.iter().map(|k| format!("`{k}`")).collect();
        s.push_str(&format!(
            "Settings other than the built-in defaults: {}.\n",
            list.join(", ")
        ));
    }
    if !plan.model_files.is_empty() || !plan.settings.is_empty() {
        s.push('\n');
    }
    let first = rows.first().map_or("", |r| r.name);
    s.push_str(&format!(
        "| method | what | success | vs {first} (paired, 95 % CI) | std across scenes | picks | successes | no reachable candidate |"
    ));
    for o in &Outcome::ALL[1..] {
        s.push_str(&format!(" {} |", o.name()));
    }
    s.push_str(" no_candidate |");
    s.push_str("\n|---|---|---:|---:|---:|---:|---:|---:|");
    for _ in &Outcome::ALL {
        s.push_str("---:|");
    }
    s.push('\n');
    for r in rows {
        let paired = match r.paired_vs_first {
            Some((d, h)) => format!("{:+.2} ± {:.2} pt", 100.0 * d, 100.0 * h),
            None => "-".to_string(),
        };
        s.push_str(&format!(
            "| {} | {} | {:.2} % | {} | {:.2} % | {} | {} | {} scenes |",
            r.name,
            r.description,
            100.0 * r.success_rate,
            paired,
            100.0 * r.std_across_scenes,
            r.picks,
            r.successes,
            r.scenes_without_reachable
        ));
        for n in &r.outcomes[1..] {
            s.push_str(&format!(" {n} |"));
        }
        s.push_str(&format!(" {} |", r.no_candidate));
        s.push('\n');
    }
    s.push_str(
        "\nWhy attempts failed before the push: the reach stage's refusals (`reach: status @phase link/wall`; outcomes arm_collision, unreachable) and what the tool's approach sweep touched first (`sweep: outcome part/wall or object`; collision, missed_target):\n\n",
    );
    for r in rows {
        s.push_str(&format!("- {}: {}\n", r.name, counts_line(&r.causes)));
    }
    s
}

/// The CSV (one row per method).
pub fn csv(plan: &EvalPlan, rows: &[MethodSummary]) -> String {
    let mut s = String::from(
        "method,scenes,grasps_per_scene,first_seed,picks,successes,success_rate,std_across_scenes,scenes_without_reachable,diff_vs_first,diff_vs_first_ci95",
    );
    for o in &Outcome::ALL {
        s.push_str(&format!(",{}", o.name()));
    }
    s.push_str(",no_candidate\n");
    for r in rows {
        s.push_str(&format!(
            "{},{},{},{},{},{},{:.6},{:.6},{},{},{}",
            r.name,
            plan.scenes,
            plan.grasps,
            plan.seed,
            r.picks,
            r.successes,
            r.success_rate,
            r.std_across_scenes,
            r.scenes_without_reachable,
            r.paired_vs_first
                .map_or(String::new(), |(d, _)| format!("{d:.6}")),
            r.paired_vs_first
                .map_or(String::new(), |(_, h)| format!("{h:.6}")),
        ));
        for n in r.outcomes {
            s.push_str(&format!(",{n}"));
        }
        s.push_str(&format!(",{}\n", r.no_candidate));
    }
    s
}

/// Every attempt as one JSON object per line: scene, seed, method, attempt, the pixel it aimed
/// at (what `dynamo sim show --point` takes) and its result.
pub fn attempts_jsonl(plan: &EvalPlan, scenes: &[SceneEval]) -> String {
    let mut s = String::new();
    for sc in scenes {
        for (m, mo) in plan.methods.iter().zip(&sc.methods) {
            for (k, (r, px)) in mo.attempts.iter().zip(&mo.pixels).enumerate() {
                let line = serde_json::json!({
                    "scene": sc.index, "seed": sc.seed, "method": m.name(), "attempt": k,
                    "pixel": px, "result": r,
                });
                s.push_str(&line.to_string());
                s.push('\n');
            }
        }
    }
    s
}

/// Per-scene CSV (scene, seed, then successes per method).
pub fn scenes_csv(plan: &EvalPlan, scenes: &[SceneEval]) -> String {
    let mut s = String::from("index,seed");
    for m in &plan.methods {
        s.push_str(&format!(
            ",{0}_successes,{0}_proposed,{0}_reachable",
            m.name()
        ));
    }
    s.push('\n');
    for sc in scenes {
        s.push_str(&format!("{},{}", sc.index, sc.seed));
        for m in &sc.methods {
            s.push_str(&format!(",{},{},{}", m.successes, m.proposed, m.reachable));
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paired_difference_is_the_mean_difference_with_its_normal_interval() {
        // Differences 0.2, 0.4, 0.0, 0.2: mean 0.2, sd sqrt(0.08 / 3).
        let (d, h) = paired_difference(&[0.4, 0.6, 0.2, 0.4], &[0.2, 0.2, 0.2, 0.2]);
        assert!((d - 0.2).abs() < 1e-12, "{d}");
        let expected = 1.96 * ((0.08f64 / 3.0) / 4.0).sqrt();
        assert!((h - expected).abs() < 1e-12, "{h} vs {expected}");
        // Identical methods differ by exactly nothing.
        assert_eq!(paired_difference(&[0.2, 0.8], &[0.2, 0.8]), (0.0, 0.0));
    }

    /// A scene where the method proposed nothing fails its picks as `no_candidate`, not as a
    /// physical `missed_target`; every pick stays accounted for.
    #[test]
    fn picks_without_any_candidate_are_counted_apart_from_misses() {
        let plan = EvalPlan {
            scenes: 2,
            grasps: 2,
            seed: 0,
            methods: vec![Method::Scorer {
                kind: ScorerKind::Seal,
                builtin: None,
            }],
            jobs: 1,
            protocol: Protocol::Decision,
            vlm: None,
            model_files: Vec::new(),
            settings: Vec::new(),
        };
        let scene = |index: usize, proposed: usize, outcomes: [Outcome; 2]| SceneEval {
            index,
            seed: index as u64,
            methods: vec![SceneOutcome {
                successes: outcomes.iter().filter(|&&o| o == Outcome::Success).count(),
                attempts: outcomes
                    .iter()
                    .map(|&o| GraspResult::from_outcome(o))
                    .collect(),
                pixels: vec![None; 2],
                proposed,
                reachable: proposed,
            }],
        };
        let scenes = [
            scene(0, 0, [Outcome::MissedTarget; 2]),
            scene(1, 3, [Outcome::Success, Outcome::MissedTarget]),
        ];
        let rows = summarise(&plan, &scenes);
        let missed = Outcome::ALL
            .iter()
            .position(|&o| o == Outcome::MissedTarget)
            .unwrap();
        assert_eq!(rows[0].no_candidate, 2);
        assert_eq!(rows[0].outcomes[missed], 1);
        assert_eq!(
            rows[0].outcomes.iter().sum::<u64>() + rows[0].no_candidate,
            4
        );
        assert!(markdown(&plan, &rows).contains(" no_candidate |"));
        assert!(csv(&plan, &rows)
            .lines()
            .next()
            .unwrap()
            .ends_with(",no_candidate"));
    }
}
