//! Cluster stage: affordance maps (with the tensor they were computed from) in, ranked
//! candidates out ([`dynamo_grasp::candidates::CandidateStep`]).

use dynamo_grasp::candidates::CandidateStep;
use dynamo_pipeline::frames::{AffordanceMaps, FrameHeader, GraspCandidates, RejectReason, JOINTS};
use dynamo_pipeline::runtime::Stage;
use dynamo_rt_config::Config;

/// The cluster stage.
pub struct ClusterStage {
    step: CandidateStep,
}

impl ClusterStage {
    /// Preallocate.
    pub fn new(cfg: &Config) -> Self {
        Self {
            step: CandidateStep::new(&cfg.cluster, &cfg.infer, &cfg.tool),
        }
    }
}

impl Stage for ClusterStage {
    type Input = AffordanceMaps;
    type Output = GraspCandidates;

    fn process(
        &mut self,
        _h: &FrameHeader,
        input: &AffordanceMaps,
        out: &mut GraspCandidates,
    ) -> Result<(), RejectReason> {
        let t = &input.tensor;
        out.joint_positions_rad = t.joint_positions_rad;
        out.target_id = t.target_id;
        out.count = self.step.run(
            t,
            input.scorer,
            &input.maps,
            input.map_count,
            &mut out.candidates,
        ) as u32;
        Ok(())
    }

    fn reject(&mut self, _h: &FrameHeader, _r: RejectReason, out: &mut GraspCandidates) {
        out.count = 0;
        out.joint_positions_rad = [0.0; JOINTS];
    }
}
