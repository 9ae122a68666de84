//! A learned affordance model run with tract (pure Rust ONNX inference on the CPU).
//!
//! Start-up ([`OnnxModel::load`]) does every check before the first frame, so a bad file
//! fails the pipeline at start-up with a message that names the problem:
//! missing or unreadable file, not an ONNX protobuf (or truncated), more or fewer than one
//! input or output, an input declared with another shape than 1x4x256x256 or a non-float type,
//! an output that is not 1x1x256x256 (affordance) or 1x3x256x256 (affordance, roll, pitch).
//! Then the model is simplified for the fixed input, its convolutions that
//! [`crate::direct_conv`]'s kernels take are handed to them (on x86-64 with AVX2 and FMA,
//! unless [`LoadOptions::direct_convolutions`] is off), the rest is optimised by tract, one
//! state is spawned and two warm-up runs are made.
//!
//! Per frame: the tensor's 4x256x256 floats are copied into tract's preallocated input (tract
//! takes its inputs as owned tensors), the plan runs, and the output maps are copied into the
//! loaned affordance sample. tract allocates inside a run (its intermediate tensors); the
//! stage's `allocs/f` column reports how many.

use crate::direct_conv::team::{with_team, Team};
use crate::direct_conv::Substitution;
use crate::direct_rows::RowOps;
use dynamo_contract::{
    AffordanceMaps, CropTensor, RejectReason, GRID, GRID_CELLS, MAX_MAPS, TENSOR_CHANNELS,
    TENSOR_CHANNELS_RGB,
};
use std::path::Path;
use tract_linalg::multithread::{multithread_tract_scope, Executor};
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::Factoid;

/// A loaded, validated, warmed-up model.
pub struct OnnxModel {
    state: TypedSimpleState,
    maps: usize,
    /// Input channels: 4 (x, y, z, mask) or 7 (and r, g, b: DYNAMO-GRASP RGB).
    channels: usize,
    input_name: String,
    output_name: String,
    /// tract's matmul executor for this model's runs (single-threaded unless asked).
    executor: Executor,
    /// The convolutions run by dynamo's direct kernels ([`crate::direct_conv`]).
    direct: Substitution,
    /// The softmax and layer norm nodes run by dynamo's row kernels ([`crate::direct_rows`]).
    row_ops: RowOps,
    /// The helpers those kernels split each convolution with (`threads` > 1 and some
    /// convolution substituted).
    team: Option<Team>,
}

/// How a model is prepared at load.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadOptions {
    /// Threads one inference runs on (1 = the caller alone): the direct kernels split each
    /// convolution between the caller and `threads - 1` helpers, and tract's matmuls use a
    /// pool of this many.
    pub threads: usize,
    /// How long the direct kernels' helpers spin for the next convolution before they park,
    /// microseconds.
    pub helper_spin_us: u64,
    /// Run the convolutions [`crate::direct_conv`] takes by its AVX2 kernels (where the CPU
    /// has AVX2 and FMA) instead of tract's im2col and matmul.
    pub direct_convolutions: bool,
    /// With them, the stride-1 3x3 convolutions (each dilation phase) by Winograd's F(2x2, 3x3)
    /// ([`crate::direct_conv::winograd`]).
    pub winograd: bool,
    /// With them, the patch and Winograd products in AVX-512 registers where the CPU has
    /// AVX-512F ([`crate::direct_conv::Lanes`]).
    pub avx512: bool,
    /// Run softmax and layer norm over the last axis by dynamo's AVX2 row kernels
    /// ([`crate::direct_rows`]) instead of tract's (where the CPU has AVX2 and FMA).
    pub direct_rows: bool,
}

impl LoadOptions {
    /// The options the inference settings ask for.
    pub fn of(cfg: &dynamo_rt_config::InferConfig) -> Self {
        Self {
            threads: cfg.threads,
            helper_spin_us: cfg.helper_spin_us,
            direct_convolutions: cfg.direct_convolutions,
            winograd: cfg.winograd,
            avx512: cfg.avx512,
            direct_rows: cfg.direct_rows,
        }
    }
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            threads: 1,
            helper_spin_us: DEFAULT_HELPER_SPIN_US,
            direct_convolutions: true,
            winograd: true,
            avx512: true,
            direct_rows: true,
        }
    }
}

/// [`LoadOptions::helper_spin_us`] by default: longer than the gaps between one inference's
/// convolutions, far shorter than a frame period.
pub const DEFAULT_HELPER_SPIN_US: u64 = 200;

/// How many threads tract's matrix multiplications may use (tract-linalg's multithread-mm;
/// it only splits large products, so convolutions lowered to big matmuls gain most).
pub fn executor_for(threads: usize) -> Executor {
    if threads <= 1 {
        Executor::SingleThread
    } else {
        Executor::multithread_with_name(threads, "dynamo-tract")
    }
}

/// A model that cannot be used: unreadable, not ONNX, the wrong shapes, or failing its
/// warm-up run. Raised at start-up, never per frame.
#[derive(Debug, Clone, thiserror::Error)]
#[error("model {path}: {detail}")]
pub struct ModelError {
    /// The model's path (or built-in name).
    pub path: String,
    /// What is wrong with it.
    pub detail: String,
}

fn startup(path: &Path, what: impl std::fmt::Display) -> ModelError {
    ModelError {
        path: path.display().to_string(),
        detail: what.to_string(),
    }
}

fn shape_of(f: &InferenceFact) -> Option<Vec<usize>> {
    f.shape
        .as_concrete_finite()
        .ok()
        .flatten()
        .map(|s| s.to_vec())
}

impl OnnxModel {
    /// Load and validate an ONNX file (see the module docs for every check).
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        Self::load_with_threads(path, 1)
    }

    /// [`OnnxModel::load`] on `threads` threads ([`LoadOptions::threads`]).
    pub fn load_with_threads(path: &Path, threads: usize) -> Result<Self, ModelError> {
        let options = LoadOptions {
            threads,
            ..LoadOptions::default()
        };
        Self::load_with(path, &options)
    }

    /// [`OnnxModel::load`] with every load option.
    pub fn load_with(path: &Path, options: &LoadOptions) -> Result<Self, ModelError> {
        let bytes = dynamo_rt_config::files::read_bounded(path, MAX_MODEL_BYTES)
            .map_err(|e| startup(path, format!("cannot read the file: {e}")))?;
        Self::from_bytes_with(&bytes, path, options)
    }

    /// Validate and prepare a model from its bytes; `path` names it in messages.
    pub fn from_bytes(bytes: &[u8], path: &Path, threads: usize) -> Result<Self, ModelError> {
        let options = LoadOptions {
            threads,
            ..LoadOptions::default()
        };
        Self::from_bytes_with(bytes, path, &options)
    }

    /// [`OnnxModel::from_bytes`] with every load option.
    pub fn from_bytes_with(
        bytes: &[u8],
        path: &Path,
        options: &LoadOptions,
    ) -> Result<Self, ModelError> {
        if bytes.is_empty() {
            return Err(startup(path, "the file is empty"));
        }
        let mut model = tract_onnx::onnx()
            .model_for_read(&mut &bytes[..])
            .map_err(|e| {
                startup(
                    path,
                    format!("not a readable ONNX model (corrupt or truncated?): {e}"),
                )
            })?;
        let inputs = model.input_outlets().map_err(|e| startup(path, e))?.len();
        let outputs = model.output_outlets().map_err(|e| startup(path, e))?.len();
        if inputs != 1 {
            return Err(startup(
                path,
                format!("has {inputs} inputs; expected one (1x4x256x256 float32)"),
            ));
        }
        if outputs != 1 {
            return Err(startup(
                path,
                format!("has {outputs} outputs; expected one (1x1x256x256 or 1x3x256x256)"),
            ));
        }
        let input_name = model
            .node(model.input_outlets().map_err(|e| startup(path, e))?[0].node)
            .name
            .clone();
        let output_name = model
            .node(model.output_outlets().map_err(|e| startup(path, e))?[0].node)
            .name
            .clone();
        // 4 channels (x, y, z, mask), or 7 with colour (DYNAMO-GRASP RGB); a model that
        // leaves the shape open gets the depth tensor.
        let mut want_in = [1usize, TENSOR_CHANNELS, GRID, GRID];
        {
            let f = model.input_fact(0).map_err(|e| startup(path, e))?;
            if let Some(s) = shape_of(f) {
                let rgb = [1usize, TENSOR_CHANNELS_RGB, GRID, GRID];
                if s == rgb {
                    want_in = rgb;
                } else if s != want_in {
                    return Err(startup(path, format!("input '{input_name}' has shape {s:?}; expected {want_in:?} (x, y, z, mask) or {rgb:?} (x, y, z, mask, r, g, b)")));
                }
            }
            if let Some(dt) = f.datum_type.concretize() {
                if dt != f32::datum_type() {
                    return Err(startup(
                        path,
                        format!("input '{input_name}' has type {dt:?}; expected float32"),
                    ));
                }
            }
        }
        model
            .set_input_fact(0, f32::fact(want_in).into())
            .map_err(|e| startup(path, e))?;
        let typed = model.into_typed().map_err(|e| {
            startup(
                path,
                format!("cannot be typed for a {want_in:?} float32 input: {e}"),
            )
        })?;
        let out_fact = typed.output_fact(0).map_err(|e| startup(path, e))?.clone();
        let out_shape: Option<Vec<usize>> = out_fact.shape.as_concrete().map(|s| s.to_vec());
        let maps = match out_shape.as_deref() {
            Some([1, m, h, w]) if (*m == 1 || *m == 3) && *h == GRID && *w == GRID => *m,
            other => {
                let shape =
                    other.map_or_else(|| format!("{:?}", out_fact.shape), |s| format!("{s:?}"));
                return Err(startup(
                    path,
                    format!("output '{output_name}' has shape {shape}; expected [1, 1, 256, 256] (affordance) or [1, 3, 256, 256] (affordance, roll, pitch)"),
                ));
            }
        };
        if out_fact.datum_type != f32::datum_type() {
            return Err(startup(
                path,
                format!(
                    "output '{output_name}' has type {:?}; expected float32",
                    out_fact.datum_type
                ),
            ));
        }
        let mut typed = typed
            .into_decluttered()
            .map_err(|e| startup(path, format!("simplification failed: {e}")))?;
        let direct = if options.direct_convolutions {
            crate::direct_conv::substitute_direct_convolutions(
                &mut typed,
                options.winograd,
                crate::direct_conv::Lanes::detect(options.avx512),
            )
            .map_err(|e| startup(path, format!("direct convolutions: {e}")))?
        } else {
            Substitution::default()
        };
        let row_ops = if options.direct_rows {
            crate::direct_rows::substitute_direct_row_ops(&mut typed)
                .map_err(|e| startup(path, format!("direct row kernels: {e}")))?
        } else {
            RowOps::default()
        };
        let plan = typed
            .into_optimized()
            .map_err(|e| startup(path, format!("optimisation failed: {e}")))?
            .into_runnable()
            .map_err(|e| startup(path, format!("cannot be planned: {e}")))?;
        let state = plan.spawn().map_err(|e| startup(path, e))?;
        let team = if options.threads > 1 && !direct.replaced.is_empty() {
            Some(
                Team::new(options.threads, options.helper_spin_us, "dynamo-conv").map_err(|e| {
                    startup(path, format!("cannot start the kernels' helpers: {e}"))
                })?,
            )
        } else {
            None
        };
        let mut m = Self {
            state,
            maps,
            channels: want_in[1],
            input_name,
            output_name,
            executor: executor_for(options.threads),
            direct,
            row_ops,
            team,
        };
        for _ in 0..2 {
            let input = Tensor::zero::<f32>(&want_in).map_err(|e| startup(path, e))?;
            let out = m
                .run_plan(input)
                .map_err(|e| startup(path, format!("warm-up run failed: {e}")))?;
            let view = out[0]
                .to_plain_array_view::<f32>()
                .map_err(|e| startup(path, e))?;
            let values = view
                .as_slice()
                .ok_or_else(|| startup(path, "non-contiguous output"))?;
            if let Err(why) = check_outputs(values, maps) {
                return Err(startup(
                    path,
                    format!("output '{}' on an empty input: {why}", m.output_name),
                ));
            }
        }
        Ok(m)
    }

    /// Output maps: 1 (affordance) or 3 (affordance, roll, pitch).
    pub fn map_count(&self) -> usize {
        self.maps
    }

    /// Input channels: 4 (x, y, z, mask) or 7 (with r, g, b).
    pub fn input_channels(&self) -> usize {
        self.channels
    }

    /// The convolutions run by dynamo's direct kernels (none where the CPU lacks AVX2 and FMA
    /// or the option is off).
    pub fn direct_convolutions(&self) -> &Substitution {
        &self.direct
    }

    /// The input and output node names.
    pub fn io_names(&self) -> (&str, &str) {
        (&self.input_name, &self.output_name)
    }

    /// The softmax and layer norm nodes run by dynamo's row kernels (none where the CPU lacks
    /// AVX2 and FMA, the option is off or the model has none).
    pub fn direct_row_ops(&self) -> RowOps {
        self.row_ops
    }

    /// Threads one inference runs on (the caller's and the direct kernels' helpers).
    pub fn threads(&self) -> usize {
        self.team.as_ref().map_or(1, Team::threads)
    }

    /// One run of the plan on `input`, with this model's executor and helpers.
    fn run_plan(&mut self, input: Tensor) -> TractResult<TVec<TValue>> {
        with_threads(
            &mut self.state,
            &self.executor,
            self.team.as_ref(),
            |state| state.run(tvec!(input.into_tvalue())),
        )
    }

    /// Run on one tensor; write the maps into the loaned sample.
    pub fn run(&mut self, t: &CropTensor, out: &mut AffordanceMaps) -> Result<(), RejectReason> {
        if let Some(team) = &self.team {
            // Ahead of the input copy, so that the helpers' wake-up overlaps it.
            team.wake();
        }
        if self.channels == TENSOR_CHANNELS_RGB && t.colour != 1 {
            return Err(RejectReason::NoColour);
        }
        // tract consumes owned input tensors: one 1 MiB allocation + copy per frame.
        let c = self.channels;
        let input = Tensor::from_shape::<f32>(&[1, c, GRID, GRID], &t.data[..c * GRID_CELLS])
            .map_err(|_| RejectReason::InferenceFailed)?;
        let result = self
            .run_plan(input)
            .map_err(|_| RejectReason::InferenceFailed)?;
        let maps = self.maps.min(MAX_MAPS);
        let view = result[0]
            .to_plain_array_view::<f32>()
            .map_err(|_| RejectReason::InferenceFailed)?;
        let src = view.as_slice().ok_or(RejectReason::InferenceFailed)?;
        if src.len() != maps * GRID_CELLS || check_outputs(src, maps).is_err() {
            return Err(RejectReason::InferenceFailed);
        }
        out.maps[..maps * GRID_CELLS].copy_from_slice(src);
        out.map_count = maps as u32;
        Ok(())
    }
}

/// Run `f` on the plan's state under `executor` (tract's matmuls) and `team` (the direct
/// kernels' helpers, woken first, a no-op where they are awake, and let rest after).
fn with_threads<R>(
    state: &mut TypedSimpleState,
    executor: &Executor,
    team: Option<&Team>,
    f: impl FnOnce(&mut TypedSimpleState) -> R,
) -> R {
    if let Some(team) = team {
        team.wake();
    }
    let result = with_team(team, || {
        multithread_tract_scope(executor.clone(), || f(state))
    });
    if let Some(team) = team {
        team.rest();
    }
    result
}

/// Time spent in one node of the optimised plan over profiled runs ([`OnnxModel::profile`]).
#[derive(Debug, Clone)]
pub struct NodeProfile {
    /// The node's name (from the ONNX graph, with tract's suffixes for what it split off).
    pub node: String,
    /// tract's operator after optimisation (e.g. `Conv`, `OptMatMul`, `OptAdd`).
    pub op: String,
    /// Median time per run, microseconds.
    pub p50_us: f64,
}

impl OnnxModel {
    /// Run the plan `runs` times on `t`, timing every node: per node of the optimised plan, the
    /// median time per run, in plan order. For `dynamo bench infer --profile`: where tract's
    /// time goes.
    pub fn profile(&mut self, t: &CropTensor, runs: usize) -> Result<Vec<NodeProfile>, String> {
        let c = self.channels;
        let input = Tensor::from_shape::<f32>(&[1, c, GRID, GRID], &t.data[..c * GRID_CELLS])
            .map_err(|e| e.to_string())?;
        let nodes = self.state.plan().model().nodes().len();
        let mut per_node_ns = vec![Vec::with_capacity(runs); nodes];
        let mut order = Vec::with_capacity(nodes);
        let mut names = vec![(String::new(), String::new()); nodes];
        for run in 0..runs.max(1) {
            let mut times = vec![0u64; nodes];
            with_threads(
                &mut self.state,
                &self.executor,
                self.team.as_ref(),
                |state| {
                    state.run_plan_with_eval(
                        tvec!(input.clone().into_tvalue()),
                        |ctx, op_state, node, inputs| {
                            let t0 = std::time::Instant::now();
                            let out =
                                tract_onnx::tract_core::plan::eval(ctx, op_state, node, inputs);
                            times[node.id] += t0.elapsed().as_nanos() as u64;
                            if run == 0 {
                                order.push(node.id);
                                names[node.id] = (node.name.clone(), node.op().name().to_string());
                            }
                            out
                        },
                    )
                },
            )
            .map_err(|e| e.to_string())?;
            for (n, ns) in times.into_iter().enumerate() {
                per_node_ns[n].push(ns);
            }
        }
        Ok(order
            .into_iter()
            .map(|n| {
                let v = &mut per_node_ns[n];
                v.sort_unstable();
                NodeProfile {
                    node: names[n].0.clone(),
                    op: names[n].1.clone(),
                    p50_us: v[v.len() / 2] as f64 / 1000.0,
                }
            })
            .collect())
    }
}

/// Largest model file read, bytes (the reference Linformer is 12 MB).
pub const MAX_MODEL_BYTES: u64 = 512 << 20;

/// Tolerance of the affordance range check (a sigmoid's rounding).
const AFFORDANCE_SLACK: f32 = 1e-3;

/// A model's outputs must be finite, the affordance in [0, 1] and the roll and pitch maps
/// within +-pi; a frame whose outputs are not is rejected (`inference_failed`), a model whose
/// warm-up outputs are not fails at start-up.
pub fn check_outputs(values: &[f32], maps: usize) -> Result<(), String> {
    let (aff, angles) = values.split_at(GRID_CELLS.min(values.len()));
    if let Some(v) = aff
        .iter()
        .find(|v| !(v.is_finite() && **v >= -AFFORDANCE_SLACK && **v <= 1.0 + AFFORDANCE_SLACK))
    {
        return Err(format!("affordance value {v} outside [0, 1]"));
    }
    if maps > 1 {
        let limit = std::f32::consts::PI + 1e-3;
        if let Some(v) = angles.iter().find(|v| !(v.is_finite() && v.abs() <= limit)) {
            return Err(format!("roll/pitch value {v} outside +-pi radians"));
        }
    }
    Ok(())
}
