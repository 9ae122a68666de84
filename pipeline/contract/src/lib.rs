//! The frame contract: one `#[repr(C)]` type per pipeline edge; fixed-size on every edge but
//! the camera's, whose samples are as large as the publisher's capacity ([`camera`]).
//!
//! Every type is plain data (integers and floats only, no bools, enums or pointers), so any bit
//! pattern is a valid value and another process or language can read it with the layout below.
//! Each type carries an explicit iceoryx2 type name (`dynamo::CropTensor`, ...; the camera's
//! slice element is `dynamo::CameraWord`) under which other processes open the services. Sizes and offsets are pinned by tests
//! (`layout_is_stable`), so a change to the contract cannot go unnoticed.
//!
//! ```text
//! camera ─> tensor ─> affordance ─> candidates ─> decision
//! (CameraFrame) (CropTensor) (AffordanceMaps) (GraspCandidates) (GraspDecision)
//! ```
//!
//! Every edge has the same user header, [`FrameHeader`]: sequence number, capture time and each
//! stage's enter/leave times, so any consumer can compute per-stage and end-to-end latency.

use iceoryx2::prelude::ZeroCopySend;

pub mod camera;
pub use camera::{
    CameraCapacity, CameraFrame, CameraFrameBuf, CameraMeta, CameraWord, PlaneLayout, COLOUR_NONE,
    COLOUR_RGB8,
};

/// Side of the model's square input/output grid.
pub const GRID: usize = 256;
/// Cells of one grid channel.
pub const GRID_CELLS: usize = GRID * GRID;
/// Channels of the depth crop tensor: x, y, z (metres, camera frame) and target mask.
pub const TENSOR_CHANNELS: usize = 4;
/// Colour channels after them (DYNAMO-GRASP RGB): r, g, b in 0..1.
pub const COLOUR_CHANNELS: usize = 3;
/// Channels the tensor has room for: x, y, z, mask, r, g, b.
pub const TENSOR_CHANNELS_RGB: usize = TENSOR_CHANNELS + COLOUR_CHANNELS;
/// Most maps one affordance sample carries: affordance, roll, pitch.
pub const MAX_MAPS: usize = 3;
/// Capacity of the candidates edge.
pub const MAX_CANDIDATES: usize = 16;
/// Stage slots in the frame header: the most stages a pipeline graph may have (the
/// built-in graph has 5; slot i is the graph's i-th stage, `dynamo graph` lists them).
pub const MAX_STAGES: usize = 8;
/// Joints of the arm.
pub const JOINTS: usize = 6;

/// User header on every edge.
///
/// Times are `CLOCK_MONOTONIC` nanoseconds, comparable across processes on one machine.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dynamo::FrameHeader")]
pub struct FrameHeader {
    /// Camera frame sequence number; every later edge keeps it.
    pub sequence: u64,
    /// Exposure time of the camera frame (CLOCK_MONOTONIC ns).
    pub capture_time_ns: u64,
    /// When this sample was published (CLOCK_MONOTONIC ns); the consumer's queueing delay
    /// starts here.
    pub publish_time_ns: u64,
    /// Stage start times, indexed by the stage's slot in the graph (0 = the source); 0 =
    /// that stage has not seen this frame (or the graph has fewer stages).
    pub stage_enter_ns: [u64; MAX_STAGES],
    /// Stage end times, indexed like `stage_enter_ns`.
    pub stage_leave_ns: [u64; MAX_STAGES],
    /// Frames lost (overwritten or skipped) anywhere upstream of this sample, cumulative
    /// since the producer started. Consumers subtract it to count only their own edge's drops.
    pub frames_lost_upstream: u64,
    /// Why the frame was rejected ([`RejectReason`] code); 0 = valid.
    pub reject_reason: u32,
    /// The publisher's own count of the samples it sent on this edge (0, 1, 2, ...,
    /// wrapping), stamped by the pipeline's publishers: a consumer finds the samples lost on
    /// its edge from the gaps, whatever the camera numbering does. Drivers leave it 0 (the
    /// camera edge is checked on `sequence`, per publisher).
    pub edge_sequence: u32,
}

/// Why a frame was rejected. The code travels in [`FrameHeader::reject_reason`] to the
/// decision and is counted per reason; the pipeline keeps running.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum RejectReason {
    /// Width or height is 0 or above [`camera::MAX_SIDE`].
    BadDimensions = 1,
    /// fx or fy not finite and > 0, or the principal point outside the image.
    BadIntrinsics = 2,
    /// Depth unit not finite and > 0.
    BadDepthUnit = 3,
    /// The target has no valid depth (all zero / NaN / out of range).
    NoValidDepth = 4,
    /// The target id is 0 (the background), above 255, or does not occur in the mask.
    TargetAbsent = 5,
    /// A joint position at exposure is not finite or outside the arm's limits.
    BadJointState = 6,
    /// `original` crop: the 256 px window leaves the image.
    WindowOutsideImage = 7,
    /// An upstream sample failed validation (sizes, counts or non-finite numbers).
    CorruptSample = 8,
    /// The inference backend failed on this frame.
    InferenceFailed = 9,
    /// Retired: the cluster stage once joined maps to tensors and could miss one; the tensor
    /// now travels with its maps ([`AffordanceMaps::tensor`]). Kept so the code stays taken.
    TensorUnavailable = 10,
    /// The camera sample is shorter than the frame it declares (a frame above the
    /// publisher's capacity, or one the crop stage was not sized for: `camera.max_width`,
    /// `camera.max_height`).
    FrameTooLarge = 11,
    /// The camera frame's colour format is unknown, or colour arrived where the pipeline has
    /// no room for it.
    BadColour = 12,
    /// The model takes colour (x, y, z, mask, r, g, b) and the frame has none.
    NoColour = 13,
}

impl RejectReason {
    /// All reasons, for tables.
    pub const ALL: [RejectReason; 13] = [
        Self::BadDimensions,
        Self::BadIntrinsics,
        Self::BadDepthUnit,
        Self::NoValidDepth,
        Self::TargetAbsent,
        Self::BadJointState,
        Self::WindowOutsideImage,
        Self::CorruptSample,
        Self::InferenceFailed,
        Self::TensorUnavailable,
        Self::FrameTooLarge,
        Self::BadColour,
        Self::NoColour,
    ];

    /// Wire code.
    pub fn code(self) -> u32 {
        self as u32
    }

    /// Decode a wire code (0 and unknown codes are `None`).
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.code() == code)
    }

    /// Snake-case name for tables and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Self::BadDimensions => "bad_dimensions",
            Self::BadIntrinsics => "bad_intrinsics",
            Self::BadDepthUnit => "bad_depth_unit",
            Self::NoValidDepth => "no_valid_depth",
            Self::TargetAbsent => "target_absent",
            Self::BadJointState => "bad_joint_state",
            Self::WindowOutsideImage => "window_outside_image",
            Self::CorruptSample => "corrupt_sample",
            Self::InferenceFailed => "inference_failed",
            Self::TensorUnavailable => "tensor_unavailable",
            Self::FrameTooLarge => "frame_too_large",
            Self::BadColour => "bad_colour",
            Self::NoColour => "no_colour",
        }
    }
}

/// Where a grid cell comes from in the camera image: an axis-aligned affine map
/// `u = origin_u + col * step_px`, `v = origin_v + row * step_px` (pixel centres), exact for
/// both crop modes.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dynamo::GridToPixel")]
pub struct GridToPixel {
    /// Camera column of cell (row 0, col 0).
    pub origin_u: f32,
    /// Camera row of cell (row 0, col 0).
    pub origin_v: f32,
    /// Camera pixels per grid cell (1 in `original` mode).
    pub step_px: f32,
    /// Reserved, 0.
    pub reserved: f32,
}

impl GridToPixel {
    /// Camera pixel (u, v) of a grid cell.
    pub fn pixel(&self, row: f32, col: f32) -> (f32, f32) {
        (
            self.origin_u + col * self.step_px,
            self.origin_v + row * self.step_px,
        )
    }

    /// Grid cell (row, col) of a camera pixel (fractional).
    pub fn cell(&self, u: f32, v: f32) -> (f32, f32) {
        (
            (v - self.origin_v) / self.step_px,
            (u - self.origin_u) / self.step_px,
        )
    }
}

/// Tensor edge payload: the model input, 4x256x256 f32, channel-major (x, y, z, mask).
#[repr(C)]
#[derive(ZeroCopySend)]
#[type_name("dynamo::CropTensor")]
pub struct CropTensor {
    /// Cell -> camera pixel map.
    pub grid_to_pixel: GridToPixel,
    /// Intrinsics of the source frame: fx, fy, cx, cy (pixels).
    pub intrinsics: [f32; 4],
    /// Joint positions at exposure (radians), copied from the camera frame.
    pub joint_positions_rad: [f64; JOINTS],
    /// Target instance id.
    pub target_id: u32,
    /// Number of target cells (mask = 1).
    pub target_cells: u32,
    /// Crop mode code: 0 = original, 1 = metric.
    pub mode: u32,
    /// 1 when channels 4..7 hold the frame's colour (r, g, b in 0..1, sampled at each
    /// cell's pixel), 0 when the frame had none (then they hold whatever the sample held before:
    /// nothing reads them).
    pub colour: u32,
    /// `data[c * GRID_CELLS + row * GRID + col]`; channels x, y, z in metres (camera frame),
    /// mask in {0, 1}, then r, g, b. Cells without a valid surface have `valid = 0`. A
    /// depth model reads the first [`TENSOR_CHANNELS`], an RGB model all
    /// [`TENSOR_CHANNELS_RGB`].
    pub data: [f32; TENSOR_CHANNELS_RGB * GRID_CELLS],
    /// 1 where the cell holds a measured surface point, 0 where it was filled.
    pub valid: [u8; GRID_CELLS],
}

impl core::fmt::Debug for CropTensor {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("CropTensor")
            .field("grid_to_pixel", &self.grid_to_pixel)
            .field("target_id", &self.target_id)
            .field("target_cells", &self.target_cells)
            .finish_non_exhaustive()
    }
}

impl CropTensor {
    /// Copy another tensor into this one in place (no temporary on the stack): the colour
    /// channels only when `other` has colour (1 MiB a frame without, 1.8 MiB with).
    pub fn copy_from(&mut self, other: &CropTensor) {
        self.grid_to_pixel = other.grid_to_pixel;
        self.intrinsics = other.intrinsics;
        self.joint_positions_rad = other.joint_positions_rad;
        self.target_id = other.target_id;
        self.target_cells = other.target_cells;
        self.mode = other.mode;
        self.colour = other.colour;
        let channels = if other.colour == 1 {
            TENSOR_CHANNELS_RGB
        } else {
            TENSOR_CHANNELS
        };
        let n = channels * GRID_CELLS;
        self.data[..n].copy_from_slice(&other.data[..n]);
        self.valid.copy_from_slice(&other.valid);
    }

    /// One channel (0 = x, 1 = y, 2 = z, 3 = mask).
    pub fn channel(&self, c: usize) -> &[f32] {
        &self.data[c * GRID_CELLS..(c + 1) * GRID_CELLS]
    }

    /// One channel, mutable.
    pub fn channel_mut(&mut self, c: usize) -> &mut [f32] {
        &mut self.data[c * GRID_CELLS..(c + 1) * GRID_CELLS]
    }

    /// Camera-frame point of a cell, metres.
    pub fn point(&self, idx: usize) -> [f32; 3] {
        [
            self.data[idx],
            self.data[GRID_CELLS + idx],
            self.data[2 * GRID_CELLS + idx],
        ]
    }

    /// Check what another process wrote: counts within capacity, grid map finite.
    pub fn validate(&self) -> Result<(), RejectReason> {
        let g = &self.grid_to_pixel;
        if !(g.origin_u.is_finite() && g.origin_v.is_finite() && g.step_px.is_finite())
            || g.step_px <= 0.0
            || self.target_cells as usize > GRID_CELLS
            || self.mode > 1
        {
            return Err(RejectReason::CorruptSample);
        }
        Ok(())
    }
}

/// Affordance edge payload: up to three 256x256 maps (affordance in [0, 1], roll and pitch in
/// radians), same cell order as the tensor, and the tensor they were computed from.
///
/// The tensor travels with its maps (the inference stage copies it, ~1.1 MiB, tens of
/// microseconds) so that no consumer has to join maps to tensors: a join by sequence number
/// mixes frames when a camera restarts its numbering, and loses tensors under load.
#[repr(C)]
#[derive(ZeroCopySend)]
#[type_name("dynamo::AffordanceMaps")]
pub struct AffordanceMaps {
    /// Maps used: 1 (affordance) or 3 (affordance, roll, pitch).
    pub map_count: u32,
    /// Scorer code: 0 = centroid, 1 = seal, 2 = model.
    pub scorer: u32,
    /// `maps[m * GRID_CELLS + row * GRID + col]`.
    pub maps: [f32; MAX_MAPS * GRID_CELLS],
    /// The crop tensor the maps were computed from.
    pub tensor: CropTensor,
}

impl core::fmt::Debug for AffordanceMaps {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("AffordanceMaps")
            .field("map_count", &self.map_count)
            .field("scorer", &self.scorer)
            .finish_non_exhaustive()
    }
}

impl AffordanceMaps {
    /// The affordance map.
    pub fn affordance(&self) -> &[f32] {
        &self.maps[..GRID_CELLS]
    }

    /// Check what another process wrote: counts and codes in range, the tensor valid.
    pub fn validate(&self) -> Result<(), RejectReason> {
        if self.map_count == 0 || self.map_count as usize > MAX_MAPS || self.scorer > 2 {
            return Err(RejectReason::CorruptSample);
        }
        self.tensor.validate()
    }
}

/// One grasp candidate, camera frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dynamo::GraspCandidate")]
pub struct GraspCandidate {
    /// Camera pixel column of the grasp point.
    pub pixel_u: f32,
    /// Camera pixel row of the grasp point.
    pub pixel_v: f32,
    /// Grid row of the grasp point (fractional: cluster mean).
    pub cell_row: f32,
    /// Grid column of the grasp point.
    pub cell_col: f32,
    /// Contact point p in the camera frame, metres.
    pub point_m: [f32; 3],
    /// Approach direction v (unit, = minus the surface normal), camera frame.
    pub approach: [f32; 3],
    /// Affordance score (cluster mean, or the argmax value).
    pub score: f32,
    /// Analytic seal score S_deform at p (0..1).
    pub seal_score: f32,
    /// Pixels in the cluster (1 for an argmax pick).
    pub cluster_size: u32,
    /// Reserved, 0.
    pub reserved: u32,
}

impl GraspCandidate {
    /// All numbers finite and the approach a unit vector.
    pub fn is_valid(&self) -> bool {
        let finite = [self.pixel_u, self.pixel_v, self.cell_row, self.cell_col]
            .iter()
            .chain(&self.point_m)
            .chain(&self.approach)
            .chain([&self.score, &self.seal_score])
            .all(|x| x.is_finite());
        let n2: f32 = self.approach.iter().map(|a| a * a).sum();
        finite && (n2 - 1.0).abs() < 1e-3
    }
}

/// Candidates edge payload: ranked grasp candidates (best first).
#[repr(C)]
#[derive(Debug, ZeroCopySend)]
#[type_name("dynamo::GraspCandidates")]
pub struct GraspCandidates {
    /// Joint positions at exposure (radians), copied from the tensor.
    pub joint_positions_rad: [f64; JOINTS],
    /// Candidates used.
    pub count: u32,
    /// Target instance id.
    pub target_id: u32,
    /// Candidates, best first.
    pub candidates: [GraspCandidate; MAX_CANDIDATES],
}

impl GraspCandidates {
    /// The used candidates.
    pub fn used(&self) -> &[GraspCandidate] {
        &self.candidates[..(self.count as usize).min(MAX_CANDIDATES)]
    }

    /// Check what another process wrote.
    pub fn validate(&self) -> Result<(), RejectReason> {
        if self.count as usize > MAX_CANDIDATES
            || !self.joint_positions_rad.iter().all(|q| q.is_finite())
        {
            return Err(RejectReason::CorruptSample);
        }
        Ok(())
    }
}

/// Outcome of one frame, the [`GraspDecision::status`] code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum DecisionStatus {
    /// A reachable grasp with a trajectory.
    Grasp = 0,
    /// The frame was rejected upstream; `reason` holds the [`RejectReason`] code.
    Rejected = 1,
    /// The affordance map had no candidate on the target.
    NoCandidate = 2,
    /// No IK solution for the best remaining candidate's pre-grasp or grasp.
    Unreachable = 3,
    /// Solutions exist but none within the joint limits.
    JointLimit = 4,
    /// The approach passes a singularity or changes IK branch.
    Singular = 5,
    /// The tool would hit the bin.
    Collision = 6,
    /// The trajectory generator failed or left the limits.
    TrajectoryError = 7,
    /// `robot.state_from_service` and no joint state newer than `robot.max_state_age_ms`
    /// (none yet, the bridge lost the controller, or the stream stalled): no plan from a
    /// guessed pose.
    RobotStateStale = 8,
    /// The controller reports a mode in which the arm may not move (not running, or a
    /// protective, safeguard or emergency stop).
    RobotNotReady = 9,
}

impl DecisionStatus {
    /// All statuses, for tables.
    pub const ALL: [DecisionStatus; 10] = [
        Self::Grasp,
        Self::Rejected,
        Self::NoCandidate,
        Self::Unreachable,
        Self::JointLimit,
        Self::Singular,
        Self::Collision,
        Self::TrajectoryError,
        Self::RobotStateStale,
        Self::RobotNotReady,
    ];

    /// Decode a wire code.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|s| *s as u32 == code)
    }

    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Grasp => "grasp",
            Self::Rejected => "rejected",
            Self::NoCandidate => "no_candidate",
            Self::Unreachable => "unreachable",
            Self::JointLimit => "joint_limit",
            Self::Singular => "singular",
            Self::Collision => "collision",
            Self::TrajectoryError => "trajectory_error",
            Self::RobotStateStale => "robot_state_stale",
            Self::RobotNotReady => "robot_not_ready",
        }
    }
}

/// Decision edge payload: what the robot should do with this frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("dynamo::GraspDecision")]
pub struct GraspDecision {
    /// [`DecisionStatus`] code.
    pub status: u32,
    /// For `Rejected`: the [`RejectReason`] code; for reach failures: the status of the
    /// last candidate tried; 0 otherwise.
    pub reason: u32,
    /// Index of the chosen candidate in the candidates sample; -1 = none.
    pub candidate_index: i32,
    /// Candidates that were tried.
    pub candidates_tried: u32,
    /// The chosen candidate (camera frame); for a reach failure, the best candidate tried
    /// (with `candidate_index = -1`).
    pub candidate: GraspCandidate,
    /// TCP position at the grasp, base frame, metres.
    pub tcp_position_m: [f64; 3],
    /// TCP orientation at the grasp, base frame, unit quaternion (w, x, y, z); z axis = approach.
    pub tcp_orientation_wxyz: [f64; 4],
    /// Joint positions at the entry, radians: the joint-space trajectory's target, outside the
    /// bin on its axis; from there a straight Cartesian move reaches the pre-grasp.
    pub entry_joints_rad: [f64; JOINTS],
    /// Joint positions at the pre-grasp, radians: the straight push along the approach starts
    /// here.
    pub pregrasp_joints_rad: [f64; JOINTS],
    /// Joint positions at the grasp, radians.
    pub grasp_joints_rad: [f64; JOINTS],
    /// Duration of the jerk-limited motion from the current state to the entry, seconds.
    pub trajectory_duration_s: f64,
}

impl Default for GraspDecision {
    fn default() -> Self {
        Self {
            status: DecisionStatus::NoCandidate as u32,
            reason: 0,
            candidate_index: -1,
            candidates_tried: 0,
            candidate: GraspCandidate::default(),
            tcp_position_m: [0.0; 3],
            tcp_orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
            entry_joints_rad: [0.0; JOINTS],
            pregrasp_joints_rad: [0.0; JOINTS],
            grasp_joints_rad: [0.0; JOINTS],
            trajectory_duration_s: 0.0,
        }
    }
}

/// Robot-state edge payload: the arm's joint state, published by the robot bridge or the
/// emulator (500 Hz on UR e-Series).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dynamo::RobotState")]
pub struct RobotState {
    /// Sample counter.
    pub sequence: u64,
    /// Measurement time, CLOCK_MONOTONIC ns.
    pub time_ns: u64,
    /// Joint positions, radians.
    pub positions_rad: [f64; JOINTS],
    /// Joint velocities, rad/s.
    pub velocities_rad_s: [f64; JOINTS],
    /// Joint accelerations, rad/s^2.
    pub accelerations_rad_s2: [f64; JOINTS],
    /// The controller's `robot_mode` (UR codes: 7 = running), when `modes_reported`.
    pub robot_mode: i32,
    /// The controller's `safety_status` (UR codes: 1 = normal, 2 = reduced, 3 = protective
    /// stop, ...), when `modes_reported`.
    pub safety_status: i32,
    /// 1: `robot_mode` and `safety_status` are the controller's; 0: the publisher does not
    /// know them (they are then not checked).
    pub modes_reported: u32,
    /// Reserved, 0.
    pub reserved: u32,
}

/// UR `robot_mode` of a running arm.
pub const UR_ROBOT_MODE_RUNNING: i32 = 7;
/// UR `safety_status` values in which the arm may move: normal, reduced.
pub const UR_SAFETY_MOVING: [i32; 2] = [1, 2];

impl RobotState {
    /// Whether the controller lets the arm move (always, when the modes are not reported).
    pub fn allows_motion(&self) -> bool {
        self.modes_reported == 0
            || (self.robot_mode == UR_ROBOT_MODE_RUNNING
                && UR_SAFETY_MOVING.contains(&self.safety_status))
    }

    /// Every number finite.
    pub fn is_valid(&self) -> bool {
        self.positions_rad
            .iter()
            .chain(&self.velocities_rad_s)
            .chain(&self.accelerations_rad_s2)
            .all(|x| x.is_finite())
    }
}

/// Marker for the frame types: plain integers and floats, so all-zero bytes are a valid value.
///
/// # Safety
/// Implement only for `#[repr(C)]` types whose fields are integers, floats or arrays/structs
/// of them.
pub unsafe trait PlainData: Sized {}

// SAFETY: every field of these types is an integer, a float, or an array / struct of them.
unsafe impl PlainData for FrameHeader {}
unsafe impl PlainData for CropTensor {}
unsafe impl PlainData for AffordanceMaps {}
unsafe impl PlainData for GraspCandidates {}
unsafe impl PlainData for GraspDecision {}
unsafe impl PlainData for RobotState {}

/// A zeroed frame on the heap (the large types would overflow a thread's stack as
/// temporaries). For tools and tests; the pipeline writes frames in shared memory instead.
pub fn boxed_zeroed<T: PlainData>() -> Box<T> {
    let layout = std::alloc::Layout::new::<T>();
    // SAFETY: T is PlainData, so zeroed memory is a valid T; the layout is T's own.
    unsafe {
        let ptr = std::alloc::alloc_zeroed(layout) as *mut T;
        if ptr.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        Box::from_raw(ptr)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tensor_copy_carries_colour_only_when_there_is_some() {
        let mut src: Box<CropTensor> = boxed_zeroed();
        let mut dst: Box<CropTensor> = boxed_zeroed();
        src.data
            .iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = i as f32);
        src.target_id = 3;
        src.colour = 1;
        dst.copy_from(&src);
        assert_eq!((dst.colour, dst.target_id), (1, 3));
        assert_eq!(dst.data[..], src.data[..]);
        // Without colour: the depth channels and the flag; the colour channels are not read.
        let mut depth_only: Box<CropTensor> = boxed_zeroed();
        depth_only.copy_from(&src);
        src.colour = 0;
        src.data[0] = -1.0;
        depth_only.copy_from(&src);
        let n = TENSOR_CHANNELS * GRID_CELLS;
        assert_eq!(depth_only.colour, 0);
        assert_eq!(depth_only.data[..n], src.data[..n]);
    }
    use core::mem::{offset_of, size_of};

    /// The byte layout external processes rely on (docs/contract.md). Changing it is a
    /// contract change: update the document and every external client.
    #[test]
    fn layout_is_stable() {
        assert_eq!(size_of::<FrameHeader>(), 168);
        assert_eq!(offset_of!(FrameHeader, stage_enter_ns), 24);
        assert_eq!(offset_of!(FrameHeader, stage_leave_ns), 88);
        assert_eq!(offset_of!(FrameHeader, frames_lost_upstream), 152);
        assert_eq!(offset_of!(FrameHeader, reject_reason), 160);
        assert_eq!(offset_of!(FrameHeader, edge_sequence), 164);
        assert_eq!(size_of::<GraspCandidate>(), 56);
        assert_eq!(
            size_of::<GraspDecision>(),
            16 + 56 + 24 + 32 + 48 + 48 + 48 + 8
        );
        assert_eq!(size_of::<RobotState>(), 16 + 3 * 48 + 16);
    }

    #[test]
    fn reason_and_status_codes_round_trip() {
        for r in RejectReason::ALL {
            assert_eq!(RejectReason::from_code(r.code()), Some(r));
        }
        assert_eq!(RejectReason::from_code(0), None);
        for s in DecisionStatus::ALL {
            assert_eq!(DecisionStatus::from_code(s as u32), Some(s));
        }
    }
}
