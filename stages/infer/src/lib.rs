//! Inference stage: tensor in, affordance maps out ([`dynamo_grasp::scorer::Scorer`]). The
//! tensor travels on with its maps, so no consumer joins them back.

use dynamo_grasp::scorer::{scorer_code, Scorer};
use dynamo_pipeline::frames::{AffordanceMaps, CropTensor, FrameHeader, RejectReason};
use dynamo_pipeline::runtime::Stage;
use dynamo_pipeline::PipelineError;
use dynamo_rt_config::Config;

/// The inference stage.
pub struct InferStage {
    scorer: Scorer,
}

impl InferStage {
    /// Build (and validate) the scorer at start-up.
    pub fn new(cfg: &Config) -> Result<Self, PipelineError> {
        Ok(Self {
            scorer: Scorer::for_config(cfg).map_err(|e| PipelineError::Startup(e.to_string()))?,
        })
    }
}

impl Stage for InferStage {
    type Input = CropTensor;
    type Output = AffordanceMaps;

    fn process(
        &mut self,
        _h: &FrameHeader,
        input: &CropTensor,
        out: &mut AffordanceMaps,
    ) -> Result<(), RejectReason> {
        self.scorer.score(input, out)?;
        out.tensor.copy_from(input);
        Ok(())
    }

    fn reject(&mut self, _h: &FrameHeader, _r: RejectReason, out: &mut AffordanceMaps) {
        out.map_count = 1;
        out.scorer = scorer_code(self.scorer.kind());
        out.tensor.target_cells = 0;
    }
}
