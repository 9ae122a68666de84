//! One grasp decision, start to end: the chain every stage, tool and evaluation runs.
//!
//! A decision is four steps, each a preallocated struct with one method:
//! 1. [`CropStep`]: the joint state at exposure checked, the target window cut into the
//!    4x256x256 tensor;
//! 2. [`Scorer`]: the affordance map (centroid, seal, or the ONNX model);
//! 3. [`CandidateStep`]: the map ranked (DBSCAN clusters or best-first) into candidates
//!    (p, v, seal score);
//! 4. [`ReachPlanner::plan`]: the first candidate the arm can execute, with its joint motion.
//!
//! The pipeline's stage adapters each own one step; [`Decider`] owns all four and runs them
//! in order, so `dynamo score`, `dynamo eval`, the simulator and the benchmarks decide what
//! the pipeline decides by construction (tests/decider_matches_pipeline.rs replays frames
//! through both and compares every field).

use crate::candidates::CandidateStep;
use crate::crop::{CropStep, DepthMetres, ImageView};
use crate::onnx::ModelError;
use crate::planner::{ArmState, ReachPlanner};
use crate::scorer::Scorer;
use dynamo_contract::{
    boxed_zeroed, AffordanceMaps, CameraFrame, CropTensor, DecisionStatus, GraspCandidate,
    GraspCandidates, GraspDecision, RejectReason, MAX_CANDIDATES,
};
use dynamo_rt_config::Config;

/// The four steps of a decision with their buffers, allocated once.
pub struct Decider {
    /// Step 1: crop.
    pub crop: CropStep,
    /// Step 2: score.
    pub scorer: Scorer,
    /// Step 3: rank into candidates.
    pub candidates: CandidateStep,
    /// Step 4: reach.
    pub planner: ReachPlanner,
    tensor: Box<CropTensor>,
    maps: Box<AffordanceMaps>,
    ranked: Box<GraspCandidates>,
}

impl Decider {
    /// Build every step from the configuration; fails (at start-up) for a model that cannot
    /// be loaded.
    pub fn new(cfg: &Config) -> Result<Self, ModelError> {
        Ok(Self {
            crop: CropStep::new(cfg),
            scorer: Scorer::for_config(cfg)?,
            candidates: CandidateStep::new(&cfg.cluster, &cfg.infer, &cfg.tool),
            planner: ReachPlanner::new(cfg),
            tensor: boxed_zeroed(),
            maps: boxed_zeroed(),
            ranked: boxed_zeroed(),
        })
    }

    /// Decide for a camera frame as the pipeline's camera edge receives it: the frame is
    /// validated ([`CameraFrame::validate`]) and decided with the arm in `state`. A rejected
    /// frame writes the pipeline's rejected decision (status `rejected`, the reason's code)
    /// and returns the reason.
    pub fn decide_frame(
        &mut self,
        frame: &CameraFrame,
        state: &ArmState,
        out: &mut GraspDecision,
    ) -> Result<(), RejectReason> {
        // The crop stage's own step: the frame's colour comes along for an RGB model.
        let result = frame
            .validate()
            .and_then(|()| self.crop.run_frame(frame, &mut self.tensor))
            .and_then(|()| self.rank_cropped().map(|_| ()));
        match result {
            Ok(()) => self.planner.plan(
                self.ranked.used(),
                &self.tensor.joint_positions_rad,
                state,
                out,
            ),
            Err(reason) => Self::write_rejected(reason, out),
        }
        result
    }

    /// Decide for a depth image taken at joint state `joints_rad` with the arm in `state`.
    pub fn decide<D: DepthMetres>(
        &mut self,
        view: &ImageView<D>,
        joints_rad: &[f64; 6],
        state: &ArmState,
        out: &mut GraspDecision,
    ) -> Result<(), RejectReason> {
        let result = self.crop_and_rank(view, joints_rad).map(|_| ());
        match result {
            Ok(()) => {
                self.planner.plan(
                    self.ranked.used(),
                    &self.tensor.joint_positions_rad,
                    state,
                    out,
                );
                Ok(())
            }
            Err(reason) => {
                Self::write_rejected(reason, out);
                Err(reason)
            }
        }
    }

    /// Steps 1 to 3 for one image: its ranked candidates (at most `cluster.max_candidates`).
    pub fn crop_and_rank<D: DepthMetres>(
        &mut self,
        view: &ImageView<D>,
        joints_rad: &[f64; 6],
    ) -> Result<&[GraspCandidate], RejectReason> {
        self.crop.run(view, joints_rad, &mut self.tensor)?;
        self.rank_cropped()
    }

    /// Steps 2 and 3 on the tensor the crop just wrote.
    fn rank_cropped(&mut self) -> Result<&[GraspCandidate], RejectReason> {
        self.scorer.score(&self.tensor, &mut self.maps)?;
        let limit = self.candidates.max_candidates().min(MAX_CANDIDATES);
        let n = self.candidates.run(
            &self.tensor,
            self.maps.scorer,
            &self.maps.maps,
            self.maps.map_count,
            &mut self.ranked.candidates[..limit],
        );
        self.ranked.count = n as u32;
        self.ranked.target_id = self.tensor.target_id;
        self.ranked.joint_positions_rad = self.tensor.joint_positions_rad;
        Ok(self.ranked.used())
    }

    /// Steps 2 and 3 for an already cropped tensor, into `out` (any length; at most
    /// `cluster.max_candidates` written): how many candidates. The evaluation ranks more
    /// candidates than the candidates edge holds this way.
    pub fn rank_tensor(
        &mut self,
        t: &CropTensor,
        out: &mut [GraspCandidate],
    ) -> Result<usize, RejectReason> {
        self.scorer.score(t, &mut self.maps)?;
        Ok(self.candidates.run(
            t,
            self.maps.scorer,
            &self.maps.maps,
            self.maps.map_count,
            out,
        ))
    }

    /// The tensor of the last [`Self::crop_and_rank`] or [`Self::decide`].
    pub fn tensor(&self) -> &CropTensor {
        &self.tensor
    }

    /// The maps of the last scoring.
    pub fn maps(&self) -> &AffordanceMaps {
        &self.maps
    }

    /// What the pipeline's reach stage writes for a rejected frame.
    pub fn write_rejected(reason: RejectReason, out: &mut GraspDecision) {
        *out = GraspDecision::default();
        out.status = DecisionStatus::Rejected as u32;
        out.reason = reason.code();
    }
}
