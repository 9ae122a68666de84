//! Crop stage: camera frame in, tensor out ([`dynamo_grasp::crop::CropStep`]).

use dynamo_grasp::crop::CropStep;
use dynamo_pipeline::frames::{CameraFrame, CropTensor, FrameHeader, RejectReason};
use dynamo_pipeline::runtime::Stage;
use dynamo_rt_config::Config;

/// The crop stage.
pub struct CropStage {
    step: CropStep,
}

impl CropStage {
    /// Preallocate for the largest frame.
    pub fn new(cfg: &Config) -> Self {
        Self {
            step: CropStep::new(cfg),
        }
    }
}

impl Stage for CropStage {
    type Input = CameraFrame;
    type Output = CropTensor;

    fn process(
        &mut self,
        _h: &FrameHeader,
        input: &CameraFrame,
        out: &mut CropTensor,
    ) -> Result<(), RejectReason> {
        self.step.run_frame(input, out)
    }

    fn reject(&mut self, _h: &FrameHeader, _r: RejectReason, out: &mut CropTensor) {
        out.target_cells = 0;
    }
}
