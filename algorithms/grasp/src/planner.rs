//! The reach decision for one frame: the first candidate the arm can execute.
//!
//! For each candidate in rank order ([`ReachPlanner::plan`]):
//! 1. the candidate must be finite with a unit approach (else `unreachable`);
//! 2. camera -> base: the camera's pose at exposure (fixed, or FK(q) * hand-eye on the wrist);
//! 3. grasp pose: TCP (the cup's face) at p with its z axis along v; the free rotation about v
//!    starts from the current flange x axis (least wrist-3 motion) and tries 60 deg steps;
//! 4. the motion, as the original DYNAMO-GRASP executes it: a joint-space move from the
//!    current state to the *entry* (on the bin axis through the pre-grasp, the cup
//!    `entry_margin_m` in front of the opening, tool along the bin axis), a straight Cartesian
//!    move to the
//!    *pre-grasp* `p - d v` (position interpolated, orientation turned to v), then the straight
//!    push along v to p. IK at the entry keeps the solution closest to the current joints,
//!    wrapped into the limits (`unreachable`, `joint_limit`); every later sample continues on
//!    the previous sample's branch, and a jump or |sin q5|, |sin q3| below 0.05 is `singular`;
//! 5. every sample of both straight moves, and of the joint-space trajectory, keeps the arm's
//!    and the tool's links clear of the pod ([`dynamo_geometry::collision`]; `collision`, with the link
//!    and wall reported). On the straight moves the tool chain (cup, rod, EPick body) is
//!    checked once per candidate, not once per roll: its cylinders sit on the approach axis,
//!    so the roll about it does not move them ([`ToolPath`]); when they hit anywhere on the
//!    path every roll fails, and only the last roll, whose failure is the one reported, is
//!    followed;
//! 6. a jerk-limited trajectory (ruckig, one direct calculation) from the current joint state
//!    to the entry, sampled against the position limits ruckig does not enforce
//!    (`trajectory_error`).
//!
//! Allocation: none per frame; the trajectory is ruckig with six compile-time joints
//! ([`crate::trajectory`]), whose calculation and sampling allocate nothing either.

use crate::trajectory::JointTrajectory;
use dynamo_contract::{DecisionStatus, GraspCandidate, GraspDecision};
use dynamo_geometry::collision::{LinkShape, PodWalls, Wall};
use dynamo_geometry::kinematics::{closest_within_limits, IkFailure, Joints, UrKinematics};
use dynamo_rt_config::{CameraConfig, Config, ToolConfig};
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Smallest |sin q5| and |sin q3| along the approach (about 2.9 deg from the singularity).
pub const MIN_SINGULAR_SIN: f64 = 0.05;
/// Largest joint change between two approach samples, radians (a branch switch otherwise).
pub const MAX_APPROACH_STEP_RAD: f64 = 0.3;
/// Rotations about the approach tried, in order (degrees from the least-motion roll).
const ROLL_STEPS_DEG: [f64; 6] = [0.0, 60.0, -60.0, 120.0, -120.0, 180.0];
/// Trajectory samples checked against the position limits and the pod.
const TRAJECTORY_CHECKS: usize = 64;
/// The cup's face may touch the object: the cup is checked up to this short of its face,
/// metres.
const CUP_FACE_ALLOWANCE_M: f64 = 0.002;
/// Most samples of one candidate's Cartesian path: the entry, then up to 64 on the entry path
/// and 64 on the approach (`reach.approach_samples` <= 64, checked when the config loads).
const MAX_PATH_SAMPLES: usize = 1 + 2 * 64;
/// The tool chain's links in [`LinkShapes`]: the first three, tool tip first.
const TOOL_LINKS: usize = 3;

/// The tool chain's contacts along one candidate's Cartesian path, shared by its rolls.
///
/// The cup, the rod and the EPick body are cylinders on the tool axis, and the TCP is on that
/// axis (the flange -> TCP transform is a translation along it). At a sample of the entry
/// path or the approach, the TCP position and the tool axis are the same for every roll about
/// the approach (the orientation is turned from the bin axis onto v, whatever the roll), so
/// where the tool chain is, and whether it touches the pod, is too. It is computed once per
/// candidate from the commanded path, and a hit anywhere on the path fails every roll.
#[derive(Debug, Clone, Copy)]
struct ToolPath {
    /// First tool link (tool tip first) and wall at each sample: 0 the entry, 1..=n the entry
    /// path (when there is one), n+1..=2n the approach.
    hits: [Option<Contact>; MAX_PATH_SAMPLES],
    /// Some sample that every roll passes through, unless it fails before, hits.
    blocked: bool,
}

impl ToolPath {
    const CLEAR: ToolPath = ToolPath {
        hits: [None; MAX_PATH_SAMPLES],
        blocked: false,
    };
}

/// The roll-free points of a candidate's motion (base frame).
struct PathPoints {
    /// The TCP at the pre-grasp, `pregrasp_m` back from p along v.
    pre_t: Vector3<f64>,
    /// The TCP at the entry, on the bin axis through the pre-grasp.
    entry_t: Vector3<f64>,
    /// How far the entry lies back from the pre-grasp along the bin axis, m (0: the
    /// pre-grasp is already in front of the opening, and there is no entry path).
    back_m: f64,
}

/// One trajectory sample: time (s), positions, velocities, accelerations.
pub type TrajectorySample = (f64, Vec<f64>, Vec<f64>, Vec<f64>);

/// The arm's current state (trajectory start).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    /// Positions, rad.
    pub q: Joints,
    /// Velocities, rad/s.
    pub dq: Joints,
    /// Accelerations, rad/s^2.
    pub ddq: Joints,
}

impl ArmState {
    /// At rest at `q`.
    pub fn at_rest(q: Joints) -> Self {
        Self {
            q,
            dq: [0.0; 6],
            ddq: [0.0; 6],
        }
    }
}

/// A candidate that passed every check.
#[derive(Debug, Clone, Copy)]
pub struct ReachPlan {
    /// TCP pose at the grasp, base frame.
    pub tcp_pose: Isometry3<f64>,
    /// Joints at the entry (the joint-space trajectory's target).
    pub entry: Joints,
    /// Joints at the pre-grasp.
    pub pregrasp: Joints,
    /// Joints at the grasp.
    pub grasp: Joints,
    /// Trajectory duration to the entry, s.
    pub duration_s: f64,
}

/// The arm and tool links checked against the pod, from the tool tip to the shoulder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ArmLink {
    /// The suction cup (flat cylinder).
    Cup,
    /// The rod between body and cup (flat cylinder).
    ToolRod,
    /// The EPick body (flat cylinder).
    ToolBody,
    /// The wrist 3 housing, wrist 3 axis to the flange (capsule).
    Wrist3,
    /// The wrist 2 housing (capsule).
    Wrist2,
    /// The wrist 1 housing (capsule).
    Wrist1,
    /// The forearm (capsule).
    Forearm,
    /// The upper arm (capsule).
    UpperArm,
}

impl ArmLink {
    /// Every link, in check order.
    pub const ALL: [ArmLink; 8] = [
        ArmLink::Cup,
        ArmLink::ToolRod,
        ArmLink::ToolBody,
        ArmLink::Wrist3,
        ArmLink::Wrist2,
        ArmLink::Wrist1,
        ArmLink::Forearm,
        ArmLink::UpperArm,
    ];

    /// Snake-case name for tables and manifests.
    pub fn name(self) -> &'static str {
        match self {
            ArmLink::Cup => "cup",
            ArmLink::ToolRod => "tool_rod",
            ArmLink::ToolBody => "tool_body",
            ArmLink::Wrist3 => "wrist_3",
            ArmLink::Wrist2 => "wrist_2",
            ArmLink::Wrist1 => "wrist_1",
            ArmLink::Forearm => "forearm",
            ArmLink::UpperArm => "upper_arm",
        }
    }
}

/// Where the arm's link shapes are at one joint state, [`ArmLink::ALL`] order (base frame).
pub type LinkShapes = [LinkShape; 8];

/// Where in the motion a candidate failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ReachPhase {
    /// The grasp pose itself (invalid candidate, no tool orientation).
    Grasp,
    /// IK or clearance at the entry pose.
    Entry,
    /// The Cartesian move from the entry to the pre-grasp.
    EntryPath,
    /// The straight push from the pre-grasp to the grasp.
    Approach,
    /// The joint-space trajectory from the current state to the entry.
    Trajectory,
}

impl ReachPhase {
    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            ReachPhase::Grasp => "grasp",
            ReachPhase::Entry => "entry",
            ReachPhase::EntryPath => "entry_path",
            ReachPhase::Approach => "approach",
            ReachPhase::Trajectory => "trajectory",
        }
    }
}

/// Which link touched which wall (the first found), for a `collision` refusal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Contact {
    /// The link.
    pub link: ArmLink,
    /// The wall.
    pub wall: Wall,
}

/// Per-status counts of candidates tried.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReachCounts {
    /// Count per [`DecisionStatus`] code.
    pub by_status: [u64; DecisionStatus::ALL.len()],
    /// Collision refusals per link and wall (`[ArmLink as usize][Wall as usize]`).
    pub contacts: [[u64; 5]; 8],
    /// Trajectories whose measured start acceleration lay beyond the limit and was clamped.
    pub clamped_start_accelerations: u64,
}

/// Planner state, preallocated at start-up.
pub struct ReachPlanner {
    kin: UrKinematics,
    q_min: Joints,
    q_max: Joints,
    v_max: Joints,
    a_max: Joints,
    j_max: Joints,
    camera: CameraConfig,
    flange_tcp: Isometry3<f64>,
    tool: ToolConfig,
    pregrasp_m: f64,
    entry_margin_m: f64,
    bin_from_base: Isometry3<f64>,
    bin_axis: Vector3<f64>,
    approach_samples: usize,
    clearance_m: f64,
    cup_clearance_m: f64,
    link_radii: [f64; 5],
    pod: PodWalls,
    trajectory: JointTrajectory,
    /// Duration of the last computed trajectory, s (0 before the first).
    trajectory_duration_s: f64,
    last_contact: Option<Contact>,
    last_phase: ReachPhase,
    last_joints: Option<Joints>,
    /// The tool chain along the current candidate's path ([`ToolPath`]).
    tool_path: ToolPath,
    /// Check the tool chain once per candidate and skip the rolls it fails (default on).
    roll_pruning: bool,
    /// Counts of every candidate outcome so far.
    pub counts: ReachCounts,
}

fn status_of(f: IkFailure) -> DecisionStatus {
    match f {
        IkFailure::NonFinitePose | IkFailure::InsideShoulderCylinder | IkFailure::OutOfReach => {
            DecisionStatus::Unreachable
        }
    }
}

fn joint_distance(a: &Joints, b: &Joints) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum()
}

impl ReachPlanner {
    /// Build from the configuration (robot model, limits, hand-eye, TCP, bin).
    pub fn new(cfg: &Config) -> Self {
        let (q_min, q_max) = cfg.robot.position_limits_rad();
        let v_max = cfg.robot.max_speed_rad_s();
        let r = &cfg.reach;
        Self {
            kin: UrKinematics::new(cfg.robot.dh_params()),
            q_min,
            q_max,
            v_max,
            a_max: cfg.robot.max_acceleration_rad_s2,
            j_max: cfg.robot.max_jerk_rad_s3,
            camera: cfg.camera.clone(),
            flange_tcp: Isometry3::translation(0.0, 0.0, cfg.tool.tcp_m()),
            tool: cfg.tool.clone(),
            pregrasp_m: r.pregrasp_distance_m,
            entry_margin_m: r.entry_margin_m,
            bin_from_base: dynamo_geometry::cell::bin_pose(cfg).inverse(),
            bin_axis: dynamo_geometry::cell::bin_axis(cfg),
            approach_samples: r.approach_samples,
            clearance_m: r.clearance_m,
            cup_clearance_m: r.cup_clearance_m,
            link_radii: cfg.robot.model.link_radii_m(),
            pod: PodWalls::new(
                dynamo_geometry::cell::bin_pose(cfg),
                cfg.cell.bin_size_m,
                cfg.cell.pod_margin_m,
            ),
            trajectory: JointTrajectory::new(
                &v_max,
                &cfg.robot.max_acceleration_rad_s2,
                &cfg.robot.max_jerk_rad_s3,
            ),
            trajectory_duration_s: 0.0,
            last_contact: None,
            last_phase: ReachPhase::Grasp,
            last_joints: None,
            tool_path: ToolPath::CLEAR,
            roll_pruning: r.approach_samples <= MAX_PATH_SAMPLES / 2,
            counts: ReachCounts::default(),
        }
    }

    /// Check the tool chain once per candidate and follow only the last roll when it hits
    /// ([`ToolPath`]; on by default). Off, every roll checks every link from its own joints,
    /// as before the tool chain was shared: for the check that both decide alike, and to
    /// time the difference.
    /// A path longer than [`ToolPath`] holds (an unvalidated `reach.approach_samples` over
    /// 64) keeps it off.
    pub fn set_roll_pruning(&mut self, on: bool) {
        self.roll_pruning = on && self.approach_samples <= MAX_PATH_SAMPLES / 2;
    }

    /// The kinematic model.
    pub fn kinematics(&self) -> &UrKinematics {
        &self.kin
    }

    /// Joint limits (min, max), rad.
    pub fn limits(&self) -> (&Joints, &Joints) {
        (&self.q_min, &self.q_max)
    }

    /// Camera pose in the base frame for a joint state.
    pub fn camera_pose(&self, q: &Joints) -> Isometry3<f64> {
        dynamo_geometry::cell::camera_pose(&self.camera, &self.kin, q)
    }

    /// The pod model the links are checked against.
    pub fn pod(&self) -> &PodWalls {
        &self.pod
    }

    /// Flange -> TCP.
    pub fn flange_tcp(&self) -> &Isometry3<f64> {
        &self.flange_tcp
    }

    /// Decide for one frame: write the decision for the first feasible candidate, or the
    /// first candidate's failure.
    pub fn plan(
        &mut self,
        candidates: &[GraspCandidate],
        q_exposure: &Joints,
        state: &ArmState,
        out: &mut GraspDecision,
    ) {
        *out = GraspDecision::default();
        if candidates.is_empty() {
            out.status = DecisionStatus::NoCandidate as u32;
            return;
        }
        let camera = self.camera_pose(q_exposure);
        let mut first_failure = None;
        for (i, c) in candidates.iter().enumerate() {
            out.candidates_tried = i as u32 + 1;
            match self.try_candidate(c, &camera, state) {
                Ok(plan) => {
                    self.counts.by_status[DecisionStatus::Grasp as usize] += 1;
                    let t = plan.tcp_pose.translation.vector;
                    let q = plan.tcp_pose.rotation;
                    out.status = DecisionStatus::Grasp as u32;
                    out.reason = 0;
                    out.candidate_index = i as i32;
                    out.candidate = *c;
                    out.tcp_position_m = [t.x, t.y, t.z];
                    out.tcp_orientation_wxyz = [q.w, q.i, q.j, q.k];
                    out.entry_joints_rad = plan.entry;
                    out.pregrasp_joints_rad = plan.pregrasp;
                    out.grasp_joints_rad = plan.grasp;
                    out.trajectory_duration_s = plan.duration_s;
                    return;
                }
                Err(status) => {
                    self.counts.by_status[status as usize] += 1;
                    if let (DecisionStatus::Collision, Some(c)) = (status, self.last_contact) {
                        self.counts.contacts[c.link as usize][c.wall as usize] += 1;
                    }
                    first_failure.get_or_insert(status);
                }
            }
        }
        out.status = first_failure.unwrap_or(DecisionStatus::NoCandidate) as u32;
        // No grasp: report the best candidate, so the consumer sees what was not reachable.
        out.candidate = candidates[0];
    }

    /// Which link hit which wall in the last `collision` refusal of [`Self::try_candidate`].
    pub fn last_contact(&self) -> Option<Contact> {
        self.last_contact
    }

    /// The last joint state [`Self::try_candidate`] checked against the pod: where it stopped
    /// for a refusal, the grasp for a plan (tools draw it).
    pub fn last_joints(&self) -> Option<Joints> {
        self.last_joints
    }

    /// The phase of the motion in which the last [`Self::try_candidate`] refusal happened.
    pub fn last_phase(&self) -> ReachPhase {
        self.last_phase
    }

    /// All checks for one candidate.
    pub fn try_candidate(
        &mut self,
        c: &GraspCandidate,
        camera: &Isometry3<f64>,
        state: &ArmState,
    ) -> Result<ReachPlan, DecisionStatus> {
        self.last_contact = None;
        self.last_phase = ReachPhase::Grasp;
        self.last_joints = None;
        if !c.is_valid()
            || !state
                .q
                .iter()
                .chain(&state.dq)
                .chain(&state.ddq)
                .all(|x| x.is_finite())
        {
            return Err(DecisionStatus::Unreachable);
        }
        let p = camera
            * nalgebra::Point3::new(
                c.point_m[0] as f64,
                c.point_m[1] as f64,
                c.point_m[2] as f64,
            );
        let v = (camera.rotation
            * Vector3::new(
                c.approach[0] as f64,
                c.approach[1] as f64,
                c.approach[2] as f64,
            ))
        .normalize();
        let current_flange = self.kin.fk(&state.q);
        let x_now = current_flange.rotation * Vector3::x();
        let mut x0 = x_now - v * x_now.dot(&v);
        if x0.norm() < 1e-6 {
            x0 = v.cross(&Vector3::z());
            if x0.norm() < 1e-6 {
                x0 = v.cross(&Vector3::y());
            }
        }
        let x0 = x0.normalize();
        // Where the tool chain hits along the path, for every roll at once; when it hits,
        // every roll fails, and only the last, whose failure is the one reported, is followed.
        let rolls = if self.roll_pruning {
            self.tool_path = self.trace_tool_path(&p.coords, &v);
            if self.tool_path.blocked {
                &ROLL_STEPS_DEG[ROLL_STEPS_DEG.len() - 1..]
            } else {
                &ROLL_STEPS_DEG[..]
            }
        } else {
            &ROLL_STEPS_DEG[..]
        };
        let mut failure = DecisionStatus::Unreachable;
        for &roll_deg in rolls {
            let x = UnitQuaternion::from_axis_angle(
                &nalgebra::Unit::new_unchecked(v),
                roll_deg.to_radians(),
            ) * x0;
            let y = v.cross(&x);
            let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
                Matrix3::from_columns(&[x, y, v]),
            ));
            let tcp = Isometry3::from_parts(Translation3::from(p.coords), rot);
            // The reported failure is the last roll's; so are the contact, the phase and the
            // joints where it stopped.
            self.last_contact = None;
            self.last_phase = ReachPhase::Grasp;
            self.last_joints = None;
            match self.check_pose(&tcp, &v, state) {
                Ok(plan) => return Ok(plan),
                Err(s) => failure = s,
            }
        }
        Err(failure)
    }

    fn solve_near(
        &self,
        tcp: &Isometry3<f64>,
        reference: &Joints,
    ) -> Result<Joints, DecisionStatus> {
        let flange = tcp * self.flange_tcp.inverse();
        let sols = self.kin.ik(&flange, reference[5]).map_err(status_of)?;
        let mut best: Option<(f64, Joints)> = None;
        for s in sols.as_slice() {
            if let Some(q) = closest_within_limits(s, reference, &self.q_min, &self.q_max) {
                let d = joint_distance(&q, reference);
                if best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, q));
                }
            }
        }
        best.map(|(_, q)| q).ok_or(DecisionStatus::JointLimit)
    }

    /// The link shapes at joint state `q` (base frame), [`ArmLink::ALL`] order.
    pub fn link_shapes(&self, q: &Joints) -> LinkShapes {
        let frames = self.kin.fk_frames(q);
        let pos = |m: &Matrix4<f64>| Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        let axis = |m: &Matrix4<f64>| Vector3::new(m[(0, 2)], m[(1, 2)], m[(2, 2)]);
        let o: [Vector3<f64>; 6] = std::array::from_fn(|i| pos(&frames[i]));
        let flange = o[5];
        let z = axis(&frames[5]);
        let capsule = |a: Vector3<f64>, b: Vector3<f64>, radius: f64| LinkShape {
            a,
            b,
            radius,
            flat_ends: false,
        };
        // Joint 2 and 3 axes are parallel (frame 1 z); the upper arm's tube runs 0.176 m and
        // the forearm's 0.04 m along them from the DH line (UR16e URDF link origins).
        let (z1, z3) = (axis(&frames[0]), axis(&frames[2]));
        let [r_upper, r_fore, r_w1, r_w2, r_w3] = self.link_radii;
        let [cup, rod, body] = self.tool_chain(&flange, &z);
        [
            cup,
            rod,
            body,
            capsule(o[4], flange, r_w3),
            capsule(o[3], o[4], r_w2),
            capsule(o[2] + z3 * 0.04, o[3], r_w1),
            capsule(o[1] + z1 * 0.04, o[2] + z3 * 0.04, r_fore),
            capsule(o[0] + z1 * 0.176, o[1] + z1 * 0.176, r_upper),
        ]
    }

    /// The first link (tool tip first) closer than the clearance to the pod, and the wall.
    pub fn collides(&self, q: &Joints) -> Option<Contact> {
        self.first_contact(&self.link_shapes(q), &ArmLink::ALL)
    }

    /// The first of `links` (their `shapes`, same order) within its clearance of the pod (the
    /// cup's own, the others' common one), and the wall.
    fn first_contact(&self, shapes: &[LinkShape], links: &[ArmLink]) -> Option<Contact> {
        shapes.iter().zip(links).find_map(|(s, &link)| {
            let clearance = if link == ArmLink::Cup {
                self.cup_clearance_m
            } else {
                self.clearance_m
            };
            self.pod
                .first_hit(s, clearance)
                .map(|wall| Contact { link, wall })
        })
    }

    fn contact_at(&mut self, q: &Joints) -> Result<(), DecisionStatus> {
        self.last_joints = Some(*q);
        match self.collides(q) {
            Some(c) => {
                self.last_contact = Some(c);
                Err(DecisionStatus::Collision)
            }
            None => Ok(()),
        }
    }

    /// [`Self::contact_at`] at sample `index` of the Cartesian path: the tool chain from
    /// [`ToolPath`], the arm's links from `q` (the same link order).
    fn path_contact_at(&mut self, q: &Joints, index: usize) -> Result<(), DecisionStatus> {
        if !self.roll_pruning {
            return self.contact_at(q);
        }
        self.last_joints = Some(*q);
        let hit = self.tool_path.hits[index].or_else(|| {
            self.first_contact(
                &self.link_shapes(q)[TOOL_LINKS..],
                &ArmLink::ALL[TOOL_LINKS..],
            )
        });
        match hit {
            Some(c) => {
                self.last_contact = Some(c);
                Err(DecisionStatus::Collision)
            }
            None => Ok(()),
        }
    }

    /// The pre-grasp and the entry for grasp point `p` and approach `v` (base frame): the
    /// entry backs out along the bin axis until the cup is the margin in front of the
    /// opening (bin x = -margin).
    fn path_points(&self, p: &Vector3<f64>, v: &Vector3<f64>) -> PathPoints {
        let pre_t = p - v * self.pregrasp_m;
        let depth = (self.bin_from_base * nalgebra::Point3::from(pre_t)).x;
        let back_m = (depth + self.entry_margin_m).max(0.0);
        PathPoints {
            pre_t,
            entry_t: pre_t - self.bin_axis * back_m,
            back_m,
        }
    }

    /// The tool chain's cylinders with the TCP at `tcp_t` and the tool axis `axis` (base
    /// frame), [`ArmLink::ALL`] order: [`Self::link_shapes`]' first three, from the
    /// commanded pose instead of the joints.
    fn tool_shapes_at(&self, tcp_t: &Vector3<f64>, axis: &Vector3<f64>) -> [LinkShape; TOOL_LINKS] {
        self.tool_chain(&(tcp_t - axis * self.flange_tcp.translation.vector.z), axis)
    }

    /// The cup, the rod and the EPick body with the flange at `flange` and the tool axis `z`
    /// (base frame), tool tip first.
    fn tool_chain(&self, flange: &Vector3<f64>, z: &Vector3<f64>) -> [LinkShape; TOOL_LINKS] {
        let t = &self.tool;
        let tool = |from: f64, to: f64, radius: f64| LinkShape {
            a: flange + z * from,
            b: flange + z * to,
            radius,
            flat_ends: true,
        };
        [
            tool(
                t.cup_from_m,
                t.cup_to_m - CUP_FACE_ALLOWANCE_M,
                t.cup_radius_m,
            ),
            tool(t.rod_from_m, t.rod_to_m, t.rod_radius_m),
            tool(t.body_from_m, t.body_to_m, t.body_radius_m),
        ]
    }

    /// The first tool link (tool tip first) within its clearance of the pod, and the wall.
    fn tool_hit(&self, shapes: &[LinkShape; TOOL_LINKS]) -> Option<Contact> {
        self.first_contact(shapes, &ArmLink::ALL[..TOOL_LINKS])
    }

    /// The tool chain at every sample of the Cartesian path of grasp point `p`, approach `v`
    /// ([`ToolPath`]), the samples [`Self::check_pose`] follows: the entry (tool along the bin
    /// axis), the entry path (the axis turned from the bin axis onto v), the approach (along
    /// v).
    fn trace_tool_path(&self, p: &Vector3<f64>, v: &Vector3<f64>) -> ToolPath {
        let mut path = ToolPath::CLEAR;
        let pts = self.path_points(p, v);
        let n = self.approach_samples;
        // The entry orientation is the grasp's turned by the least rotation taking v onto the
        // bin axis; along the entry path the orientation slerps back to the grasp's, so the
        // tool axis is that rotation's remaining part applied to v, whatever the roll.
        let turn = if pts.back_m > 0.0 {
            match UnitQuaternion::rotation_between(v, &self.bin_axis) {
                Some(r) => r,
                // check_pose refuses every roll before its first contact check.
                None => return path,
            }
        } else {
            UnitQuaternion::identity()
        };
        let mut record = |i: usize, hit: Option<Contact>| {
            path.hits[i] = hit;
            path.blocked |= hit.is_some();
        };
        record(
            0,
            self.tool_hit(&self.tool_shapes_at(&pts.entry_t, &(turn * v))),
        );
        if pts.back_m > 0.0 {
            for k in 1..=n {
                let s = k as f64 / n as f64;
                let axis = UnitQuaternion::identity().slerp(&turn, 1.0 - s) * v;
                let tcp_t = pts.entry_t.lerp(&pts.pre_t, s);
                record(k, self.tool_hit(&self.tool_shapes_at(&tcp_t, &axis)));
            }
        }
        for k in 1..=n {
            let s = k as f64 / n as f64;
            let tcp_t = p - v * (self.pregrasp_m * (1.0 - s));
            record(n + k, self.tool_hit(&self.tool_shapes_at(&tcp_t, v)));
        }
        path
    }

    /// Follow a Cartesian path sampled at `n` points after `start` (`pose_at(s)`, s in
    /// (0, 1]), continuing on the IK branch of the previous sample; returns the last joints.
    /// Sample k is path sample `first_index + k - 1` ([`ToolPath`]).
    fn follow(
        &mut self,
        start: Joints,
        n: usize,
        first_index: usize,
        pose_at: impl Fn(f64) -> Isometry3<f64>,
    ) -> Result<Joints, DecisionStatus> {
        let mut prev = start;
        for k in 1..=n {
            let q = self.solve_near(&pose_at(k as f64 / n as f64), &prev)?;
            let step = q
                .iter()
                .zip(&prev)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            if step > MAX_APPROACH_STEP_RAD
                || q[4].sin().abs() < MIN_SINGULAR_SIN
                || q[2].sin().abs() < MIN_SINGULAR_SIN
            {
                return Err(DecisionStatus::Singular);
            }
            self.path_contact_at(&q, first_index + k - 1)?;
            prev = q;
        }
        Ok(prev)
    }

    fn check_pose(
        &mut self,
        tcp: &Isometry3<f64>,
        v: &Vector3<f64>,
        state: &ArmState,
    ) -> Result<ReachPlan, DecisionStatus> {
        // The entry: back out along the bin axis, the tool turned onto the axis (least
        // rotation).
        let PathPoints {
            pre_t,
            entry_t,
            back_m: back,
        } = self.path_points(&tcp.translation.vector, v);
        let entry_rot = if back > 0.0 {
            UnitQuaternion::rotation_between(v, &self.bin_axis)
                .ok_or(DecisionStatus::Unreachable)?
                * tcp.rotation
        } else {
            tcp.rotation
        };
        let entry = Isometry3::from_parts(Translation3::from(entry_t), entry_rot);
        self.last_phase = ReachPhase::Entry;
        let q_entry = self.solve_near(&entry, &state.q)?;
        self.path_contact_at(&q_entry, 0)?;
        self.last_phase = ReachPhase::EntryPath;
        let n = self.approach_samples;
        let pregrasp = if back > 0.0 {
            self.follow(q_entry, n, 1, |s| {
                Isometry3::from_parts(
                    Translation3::from(entry_t.lerp(&pre_t, s)),
                    entry_rot.slerp(&tcp.rotation, s),
                )
            })?
        } else {
            q_entry
        };
        let standoff = self.pregrasp_m;
        self.last_phase = ReachPhase::Approach;
        let grasp = self.follow(pregrasp, n, n + 1, |s| {
            Isometry3::from_parts(
                Translation3::from(tcp.translation.vector - v * (standoff * (1.0 - s))),
                tcp.rotation,
            )
        })?;
        self.last_phase = ReachPhase::Trajectory;
        let duration_s = self.trajectory_to(state, &q_entry)?;
        self.last_joints = Some(grasp);
        Ok(ReachPlan {
            tcp_pose: *tcp,
            entry: q_entry,
            pregrasp,
            grasp,
            duration_s,
        })
    }

    /// Compute the jerk-limited trajectory from `state` to rest at `target` and check it
    /// against the position limits. Returns its duration.
    pub fn trajectory_to(
        &mut self,
        state: &ArmState,
        target: &Joints,
    ) -> Result<f64, DecisionStatus> {
        let mut start_acceleration = state.ddq;
        for (j, a_start) in start_acceleration.iter_mut().enumerate() {
            // Ruckig rejects a start beyond its limits. A velocity beyond them is the caller's
            // error; a measured acceleration is a derivative estimate (the robot bridge's,
            // from consecutive velocities) whose noise can exceed what the arm can do, so it
            // is clamped to the limit and counted.
            if state.dq[j].abs() > self.v_max[j]
                || !state.ddq[j].is_finite()
                || self.j_max[j].is_nan()
                || self.j_max[j] <= 0.0
            {
                return Err(DecisionStatus::TrajectoryError);
            }
            if state.ddq[j].abs() > self.a_max[j] {
                *a_start = state.ddq[j].clamp(-self.a_max[j], self.a_max[j]);
                self.counts.clamped_start_accelerations += 1;
            }
        }
        let duration = self
            .trajectory
            .calculate(&state.q, &state.dq, &start_acceleration, target)
            .map_err(|_| DecisionStatus::TrajectoryError)?;
        if !duration.is_finite() {
            return Err(DecisionStatus::TrajectoryError);
        }
        self.trajectory_duration_s = duration;
        for k in 0..=TRAJECTORY_CHECKS {
            let (q, _, _) = self
                .trajectory
                .at_time(duration * k as f64 / TRAJECTORY_CHECKS as f64);
            let outside = q
                .iter()
                .zip(self.q_min.iter().zip(&self.q_max))
                .any(|(v, (lo, hi))| *v < lo - 1e-9 || *v > hi + 1e-9);
            if outside {
                return Err(DecisionStatus::TrajectoryError);
            }
            self.contact_at(&q)?;
        }
        Ok(duration)
    }

    /// Samples (t, q, dq, ddq) of the last computed trajectory every `dt` seconds (tools and
    /// tests; allocates).
    pub fn trajectory_samples(&self, dt: f64) -> Vec<TrajectorySample> {
        let d = self.trajectory_duration_s;
        let n = (d / dt).ceil() as usize;
        (0..=n)
            .map(|k| {
                let t = (k as f64 * dt).min(d);
                let (q, dq, ddq) = self.trajectory.at_time(t);
                (t, q.to_vec(), dq.to_vec(), ddq.to_vec())
            })
            .collect()
    }

    /// Velocity, acceleration and jerk limits.
    pub fn dynamic_limits(&self) -> (&Joints, &Joints, &Joints) {
        (&self.v_max, &self.a_max, &self.j_max)
    }
}
