//! Inference stage: tensor in, affordance maps out ([`dynamo_grasp::scorer::Scorer`]). The
//! tensor travels on with its maps, so no consumer joins them back.

use dynamo_grasp::scorer::{scorer_code, Scorer};
use dynamo_pipeline::frames::{
    boxed_zeroed, AffordanceMaps, CropTensor, FrameHeader, RejectReason,
};
use dynamo_pipeline::runtime::Stage;
use dynamo_pipeline::PipelineError;
use dynamo_rt_config::Config;
use dynamo_rt_config::Scorer as ScorerKind;

/// The inference stage.
pub struct InferStage {
    scorer: Scorer,
    /// Scratch input and output of the warm-up run (with the learned model), allocated at
    /// start-up: a zero tensor costs the model the same work as a real one.
    warm_up_scratch: Option<(Box<CropTensor>, Box<AffordanceMaps>)>,
}

impl InferStage {
    /// Build (and validate) the scorer at start-up.
    pub fn new(cfg: &Config) -> Result<Self, PipelineError> {
        let scorer = Scorer::for_config(cfg).map_err(|e| PipelineError::Startup(e.to_string()))?;
        // Only the learned model gains from a warm-up: the analytic scorers are short. The
        // runner calls it only where `stages.<name>.warm_up` is on.
        let warm_up_scratch = (scorer.kind() == ScorerKind::Model).then(|| {
            let mut input = boxed_zeroed::<CropTensor>();
            input.colour = 1; // zero colour channels: the RGB model runs too
            (input, boxed_zeroed::<AffordanceMaps>())
        });
        Ok(Self {
            scorer,
            warm_up_scratch,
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

    fn warm_up(&mut self) -> bool {
        let Some((input, out)) = &mut self.warm_up_scratch else {
            return false;
        };
        // The learned model runs the zero tensor in full (its output, zero off the target,
        // is discarded).
        let _ = self.scorer.score(input, out);
        true
    }

    fn reject(&mut self, _h: &FrameHeader, _r: RejectReason, out: &mut AffordanceMaps) {
        out.map_count = 1;
        out.scorer = scorer_code(self.scorer.kind());
        out.tensor.target_cells = 0;
    }
}
