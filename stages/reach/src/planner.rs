//! The reach decision for one frame: the first candidate the arm can execute.
//!
//! For each candidate in rank order ([`ReachPlanner::plan`]):
//! 1. the candidate must be finite with a unit approach (else `unreachable`);
//! 2. camera -> base: `T_base_camera = FK(q at exposure) * T_flange_camera`;
//! 3. grasp pose: TCP at p with its z axis along v; the free rotation about v starts from the
//!    current flange x axis (least wrist-3 motion) and tries 60 deg steps around it;
//! 4. IK at the pre-grasp `p - d v`, each solution wrapped into the joint limits, the one
//!    closest to the current joints kept (`unreachable`, `joint_limit`);
//! 5. the straight approach to the grasp, sampled: IK at each point, continuing on the branch
//!    of the previous sample; a jump or |sin q5|, |sin q3| below 0.05 is `singular`;
//! 6. tool body, cup and wrist capsules against the bin walls at every sample (`collision`);
//! 7. a jerk-limited trajectory (ruckig, one direct calculation) from the current joint state
//!    to the pre-grasp, sampled against the position limits ruckig does not enforce
//!    (`trajectory_error`).
//!
//! Allocation: the planner itself allocates nothing per frame; ruckig allocates inside each
//! `calculate` (its dynamic-DoF vectors) and `at_time` returns Vecs, measured in
//! `dynamo bench reach`.

use crate::collision::{bin_walls, first_wall_hit, Aabb, Capsule, Wall};
use crate::kinematics::{
    closest_within_limits, pose_from_xyz_rotvec, IkFailure, Joints, UrKinematics,
};
use dynamo_pipeline::frames::{DecisionStatus, GraspCandidate, GraspDecision};
use dynamo_rt_config::Config;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Smallest |sin q5| and |sin q3| along the approach (about 2.9 deg from the singularity).
pub const MIN_SINGULAR_SIN: f64 = 0.05;
/// Largest joint change between two approach samples, radians (a branch switch otherwise).
pub const MAX_APPROACH_STEP_RAD: f64 = 0.3;
/// Rotations about the approach tried, in order (degrees from the least-motion roll).
const ROLL_STEPS_DEG: [f64; 6] = [0.0, 60.0, -60.0, 120.0, -120.0, 180.0];
/// Length of the suction cup at the tool tip, metres (the cup may touch the object).
const CUP_LENGTH_M: f64 = 0.03;
/// Radius of the cup capsule, metres.
const CUP_RADIUS_M: f64 = 0.022;
/// Radius of the wrist capsule, metres.
const WRIST_RADIUS_M: f64 = 0.045;
/// Trajectory samples checked against the position limits.
const TRAJECTORY_CHECKS: usize = 64;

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
    /// Joints at the pre-grasp.
    pub pregrasp: Joints,
    /// Joints at the grasp.
    pub grasp: Joints,
    /// Trajectory duration to the pre-grasp, s.
    pub duration_s: f64,
}

/// The arm and tool links checked against the bin.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ArmLink {
    /// Wrist 2 to the flange.
    Wrist,
    /// The tool body from the flange to the cup.
    ToolBody,
    /// The suction cup.
    Cup,
}

impl ArmLink {
    /// Every link, in check order.
    pub const ALL: [ArmLink; 3] = [ArmLink::Wrist, ArmLink::ToolBody, ArmLink::Cup];

    /// Snake-case name for tables and manifests.
    pub fn name(self) -> &'static str {
        match self {
            ArmLink::Wrist => "wrist",
            ArmLink::ToolBody => "tool_body",
            ArmLink::Cup => "cup",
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
    pub by_status: [u64; 8],
    /// Collision refusals per link and wall (`[ArmLink as usize][Wall as usize]`).
    pub contacts: [[u64; 5]; 3],
}

/// Planner state, preallocated at start-up.
pub struct ReachPlanner {
    kin: UrKinematics,
    q_min: Joints,
    q_max: Joints,
    v_max: Joints,
    a_max: Joints,
    j_max: Joints,
    flange_camera: Isometry3<f64>,
    flange_tcp: Isometry3<f64>,
    pregrasp_m: f64,
    approach_samples: usize,
    tool_radius_m: f64,
    walls: [Aabb; 5],
    ruckig: ruckig::Ruckig,
    input: ruckig::InputParameter,
    trajectory: ruckig::Trajectory,
    last_contact: Option<Contact>,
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
        let mut input = ruckig::InputParameter::new(6);
        let v_max = cfg.robot.max_speed_rad_s();
        input.max_velocity = v_max.to_vec();
        input.max_acceleration = cfg.robot.max_acceleration_rad_s2.to_vec();
        input.max_jerk = cfg.robot.max_jerk_rad_s3.to_vec();
        let r = &cfg.reach;
        Self {
            kin: UrKinematics::new(cfg.robot.dh_params()),
            q_min,
            q_max,
            v_max,
            a_max: cfg.robot.max_acceleration_rad_s2,
            j_max: cfg.robot.max_jerk_rad_s3,
            flange_camera: pose_from_xyz_rotvec(
                cfg.camera.flange_camera_xyz_m,
                cfg.camera.flange_camera_rotvec_rad,
            ),
            flange_tcp: pose_from_xyz_rotvec(r.flange_tcp_xyz_m, [0.0; 3]),
            pregrasp_m: r.pregrasp_distance_m,
            approach_samples: r.approach_samples,
            tool_radius_m: r.tool_radius_m,
            walls: bin_walls(r.bin_center_m, r.bin_size_m, r.bin_wall_m),
            ruckig: ruckig::Ruckig::new_direct_and_offline(6),
            input,
            trajectory: ruckig::Trajectory::new_direct(6),
            last_contact: None,
            counts: ReachCounts::default(),
        }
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
        self.kin.fk(q) * self.flange_camera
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

    /// All checks for one candidate.
    pub fn try_candidate(
        &mut self,
        c: &GraspCandidate,
        camera: &Isometry3<f64>,
        state: &ArmState,
    ) -> Result<ReachPlan, DecisionStatus> {
        self.last_contact = None;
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
        let mut failure = DecisionStatus::Unreachable;
        for roll_deg in ROLL_STEPS_DEG {
            let x = UnitQuaternion::from_axis_angle(
                &nalgebra::Unit::new_unchecked(v),
                roll_deg.to_radians(),
            ) * x0;
            let y = v.cross(&x);
            let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
                Matrix3::from_columns(&[x, y, v]),
            ));
            let tcp = Isometry3::from_parts(Translation3::from(p.coords), rot);
            // The reported failure is the last roll's; so is the contact.
            self.last_contact = None;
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

    fn collides(&self, q: &Joints) -> Option<Contact> {
        let frames = self.kin.fk_frames(q);
        let pos = |m: &nalgebra::Matrix4<f64>| Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        let flange = pos(&frames[5]);
        let wrist = pos(&frames[3]);
        let z = Vector3::new(frames[5][(0, 2)], frames[5][(1, 2)], frames[5][(2, 2)]);
        let tip = flange + z * self.flange_tcp.translation.vector.z;
        let body_end = tip - z * CUP_LENGTH_M;
        let capsules = [
            Capsule {
                a: wrist,
                b: flange,
                radius: WRIST_RADIUS_M,
            },
            Capsule {
                a: flange,
                b: body_end,
                radius: self.tool_radius_m,
            },
            Capsule {
                a: body_end,
                b: tip - z * 0.002,
                radius: CUP_RADIUS_M,
            },
        ];
        capsules.iter().zip(ArmLink::ALL).find_map(|(c, link)| {
            first_wall_hit(c, &self.walls).map(|w| Contact {
                link,
                wall: Wall::ALL[w],
            })
        })
    }

    fn check_pose(
        &mut self,
        tcp: &Isometry3<f64>,
        v: &Vector3<f64>,
        state: &ArmState,
    ) -> Result<ReachPlan, DecisionStatus> {
        let pre_tcp = Isometry3::from_parts(
            Translation3::from(tcp.translation.vector - v * self.pregrasp_m),
            tcp.rotation,
        );
        let pregrasp = self.solve_near(&pre_tcp, &state.q)?;
        if let Some(c) = self.collides(&pregrasp) {
            self.last_contact = Some(c);
            return Err(DecisionStatus::Collision);
        }
        let mut prev = pregrasp;
        let n = self.approach_samples;
        for k in 1..=n {
            let s = k as f64 / n as f64;
            let pose = Isometry3::from_parts(
                Translation3::from(tcp.translation.vector - v * (self.pregrasp_m * (1.0 - s))),
                tcp.rotation,
            );
            let q = self.solve_near(&pose, &prev)?;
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
            if let Some(c) = self.collides(&q) {
                self.last_contact = Some(c);
                return Err(DecisionStatus::Collision);
            }
            prev = q;
        }
        let duration_s = self.trajectory_to(state, &pregrasp)?;
        Ok(ReachPlan {
            tcp_pose: *tcp,
            pregrasp,
            grasp: prev,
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
        let inp = &mut self.input;
        inp.current_position.copy_from_slice(&state.q);
        inp.current_velocity.copy_from_slice(&state.dq);
        inp.current_acceleration.copy_from_slice(&state.ddq);
        inp.target_position.copy_from_slice(target);
        inp.target_velocity.iter_mut().for_each(|x| *x = 0.0);
        inp.target_acceleration.iter_mut().for_each(|x| *x = 0.0);
        for j in 0..6 {
            // Ruckig rejects a start beyond its limits; such a state is the caller's error.
            if state.dq[j].abs() > self.v_max[j]
                || state.ddq[j].abs() > self.a_max[j]
                || self.j_max[j].is_nan()
                || self.j_max[j] <= 0.0
            {
                return Err(DecisionStatus::TrajectoryError);
            }
        }
        let r = self.ruckig.calculate(&mut self.input, &mut self.trajectory);
        if !matches!(r, ruckig::Result::Working | ruckig::Result::Finished) {
            return Err(DecisionStatus::TrajectoryError);
        }
        let duration = self.trajectory.get_duration();
        if !duration.is_finite() {
            return Err(DecisionStatus::TrajectoryError);
        }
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
        }
        Ok(duration)
    }

    /// Samples (t, q, dq, ddq) of the last computed trajectory every `dt` seconds (tools and
    /// tests; allocates).
    pub fn trajectory_samples(&self, dt: f64) -> Vec<TrajectorySample> {
        let d = self.trajectory.get_duration();
        let n = (d / dt).ceil() as usize;
        (0..=n)
            .map(|k| {
                let t = (k as f64 * dt).min(d);
                let (q, dq, ddq) = self.trajectory.at_time(t);
                (t, q, dq, ddq)
            })
            .collect()
    }

    /// Velocity, acceleration and jerk limits.
    pub fn dynamic_limits(&self) -> (&Joints, &Joints, &Joints) {
        (&self.v_max, &self.a_max, &self.j_max)
    }
}
