//! Scoring: tensor in, affordance map out.
//!
//! The producer is chosen by `infer.scorer`:
//! - `centroid` — the thesis' Centroid baseline: a single peak (1.0) at the target cell
//!   nearest the target mask's centroid; the cluster stage's argmax picks it;
//! - `seal` — the DexNet-3.0-style analytic seal quality S_deform at every target cell
//!   ([`crate::seal`]), with normals from [`crate::normals::NormalMap`];
//! - `model` (the default) — a learned ONNX model run with tract ([`crate::onnx`]), validated at
//!   start-up: `infer.model_path`, or when empty the shipped DYNAMO-GRASP model compiled into
//!   the binary ([`SHIPPED_MODEL_ONNX`], models/README.md).
//!
//! All producers share one interface ([`Scorer::score`]) so tools (`dynamo score`, the
//! benchmarks, the simulator) run exactly the code the pipeline runs.

/// The shipped DYNAMO-GRASP affordance model (models/dynamo_grasp_fast.onnx), compiled in so
/// the binary runs it wherever it is installed; `infer.model_path` overrides it.
pub const SHIPPED_MODEL_ONNX: &[u8] = include_bytes!("../../../models/dynamo_grasp_fast.onnx");

/// How the shipped model is named in messages.
pub const SHIPPED_MODEL_NAME: &str = "models/dynamo_grasp_fast.onnx (built in)";

/// The ONNX bytes and a name for messages of a built-in model.
pub fn builtin_model(m: BuiltinModel) -> (&'static [u8], &'static str) {
    match m {
        BuiltinModel::DynamoGrasp => (SHIPPED_MODEL_ONNX, SHIPPED_MODEL_NAME),
        BuiltinModel::DynamoGraspMsr => (
            include_bytes!("../../../models/ablations/dynamo_grasp_msr.onnx"),
            "models/ablations/dynamo_grasp_msr.onnx (built in)",
        ),
        BuiltinModel::DynamoGraspNoPenalty => (
            include_bytes!("../../../models/ablations/dynamo_grasp_no_penalty.onnx"),
            "models/ablations/dynamo_grasp_no_penalty.onnx (built in)",
        ),
        BuiltinModel::DynamoGraspRgb => (
            include_bytes!("../../../models/dynamo_grasp_rgb.onnx"),
            "models/dynamo_grasp_rgb.onnx (built in)",
        ),
        BuiltinModel::GraspOpt => (
            include_bytes!("../../../models/grasp_opt.onnx"),
            "models/grasp_opt.onnx (built in)",
        ),
    }
}

use crate::normals::NormalMap;
use crate::onnx::{self, ModelError};
use crate::seal::{self, SealParams};
use dynamo_contract::{
    AffordanceMaps, CropTensor, RejectReason, GRID, GRID_CELLS, TENSOR_CHANNELS_RGB,
};
use dynamo_rt_config::{BuiltinModel, InferConfig, Scorer as ScorerKind, ToolConfig};

/// Wire code of each scorer in [`AffordanceMaps::scorer`].
pub fn scorer_code(kind: ScorerKind) -> u32 {
    match kind {
        ScorerKind::Centroid => 0,
        ScorerKind::Seal => 1,
        ScorerKind::Model => 2,
    }
}

/// The target cell nearest the target mask's centroid (in grid coordinates).
pub fn centroid_cell(t: &CropTensor) -> Option<usize> {
    let mask = &t.data[3 * GRID_CELLS..4 * GRID_CELLS];
    let (mut n, mut sr, mut sc) = (0usize, 0f64, 0f64);
    for (cell, &m) in mask.iter().enumerate() {
        if m > 0.5 {
            n += 1;
            sr += (cell / GRID) as f64;
            sc += (cell % GRID) as f64;
        }
    }
    if n == 0 {
        return None;
    }
    let (cr, cc) = (sr / n as f64, sc / n as f64);
    let mut best: Option<(f64, usize)> = None;
    for (cell, &m) in mask.iter().enumerate() {
        if m > 0.5 && t.valid[cell] != 0 {
            let (r, c) = ((cell / GRID) as f64, (cell % GRID) as f64);
            let d = (r - cr).powi(2) + (c - cc).powi(2);
            if best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, cell));
            }
        }
    }
    best.map(|(_, c)| c)
}

/// An affordance producer with its preallocated state.
pub struct Scorer {
    kind: ScorerKind,
    model: Option<onnx::OnnxModel>,
    params: SealParams,
    normal_radius_m: f32,
    normals: NormalMap,
    /// The seal map's rim-fit memo (the seal scorer only).
    planes: Option<seal::RimPlanes>,
}

impl Scorer {
    /// Build the configured scorer; fails (at start-up) for an unavailable backend.
    pub fn new(cfg: &InferConfig, tool: &ToolConfig) -> Result<Self, ModelError> {
        let model = match cfg.scorer {
            ScorerKind::Model if cfg.model_path.is_empty() => {
                let (bytes, name) = builtin_model(cfg.builtin_model);
                Some(onnx::OnnxModel::from_bytes_with(
                    bytes,
                    std::path::Path::new(name),
                    &onnx::LoadOptions::of(cfg),
                )?)
            }
            ScorerKind::Model => Some(onnx::OnnxModel::load_with(
                std::path::Path::new(&cfg.model_path),
                &onnx::LoadOptions::of(cfg),
            )?),
            _ => None,
        };
        Ok(Self {
            kind: cfg.scorer,
            model,
            params: SealParams::new(cfg, tool),
            normal_radius_m: cfg.normal_radius_m as f32,
            normals: NormalMap::new(),
            planes: (cfg.scorer == ScorerKind::Seal).then(seal::RimPlanes::new),
        })
    }

    /// [`Scorer::new`] for a whole configuration, refusing (at start-up) a colour model
    /// without colour frames: a model with 7 input channels (x, y, z, mask, r, g, b) needs
    /// `camera.colour = true`.
    pub fn for_config(cfg: &dynamo_rt_config::Config) -> Result<Self, ModelError> {
        let s = Self::new(&cfg.infer, &cfg.tool)?;
        if let Some(m) = &s.model {
            if m.input_channels() == TENSOR_CHANNELS_RGB && !cfg.camera.colour {
                return Err(ModelError {
                    path: if cfg.infer.model_path.is_empty() {
                        builtin_model(cfg.infer.builtin_model).1.to_string()
                    } else {
                        cfg.infer.model_path.clone()
                    },
                    detail: "takes 7 input channels (x, y, z, mask, r, g, b) but camera.colour = false: the frames carry no colour".into(),
                });
            }
        }
        Ok(s)
    }

    /// Which producer this is.
    pub fn kind(&self) -> ScorerKind {
        self.kind
    }

    /// Seal-model parameters.
    pub fn seal_params(&self) -> &SealParams {
        &self.params
    }

    /// Write the affordance map (and map count) for one tensor.
    pub fn score(&mut self, t: &CropTensor, out: &mut AffordanceMaps) -> Result<(), RejectReason> {
        out.scorer = scorer_code(self.kind);
        out.map_count = 1;
        let map = &mut out.maps[..GRID_CELLS];
        match self.kind {
            ScorerKind::Centroid => {
                map.fill(0.0);
                let cell = centroid_cell(t).ok_or(RejectReason::NoValidDepth)?;
                map[cell] = 1.0;
            }
            ScorerKind::Seal => {
                self.normals.compute(t, self.normal_radius_m);
                seal::seal_map(t, &self.normals, self.planes.as_mut(), &self.params, map);
            }
            ScorerKind::Model => match &mut self.model {
                Some(m) => m.run(t, out)?,
                None => return Err(RejectReason::InferenceFailed),
            },
        }
        Ok(())
    }
}
