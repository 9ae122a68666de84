//! Executing a grasp decision on the arm, opt-in: the state machine the robot bridge runs
//! once per RTDE package (2 ms) when `robot.execute` is set and the run was started with
//! `--execute`.
//!
//! A grasp decision is taken only when the arm is idle and the controller lets it move:
//! `robot_mode` running, `safety_status` normal or reduced, the servo program playing
//! (`runtime_state` 2), and, with a gripper configured, the gripper operational, fresh,
//! faultless and holding nothing. Then, phase by phase:
//!
//! 1. **Approach**: the motion is planned afresh from the arm's measured state with the
//!    reach stage's own planner and limits: the jerk-limited trajectory to the decision's
//!    entry, then to the pre-grasp (joint space; both checked against the position limits
//!    and the pod at their samples), sampled every control cycle; each cycle sends the next
//!    sample as the servo target. Without a gripper the motion ends here and holds.
//! 2. **Push** (DYNAMO-GRASP, `robot.push`): vacuum on, then force mode along the approach
//!    v: the constant force f_c (`contact_force_n`) while the object moves under the cup;
//!    once it stands still (slower than `still_speed_m_s` along v) the force ramps at
//!    `ramp_n_per_s` up to `max_force_n` until the gripper reports the object held (gOBJ 1
//!    or 2): the seal.
//! 3. **Retract**: from where the arm stands straight back along -v to the pre-grasp (the
//!    way the cup came in), then the planned leg to the entry, out of the bin with the
//!    object; there the vacuum is released (placing the object is the application's) and
//!    the pick's outcome recorded.
//!
//! Every phase aborts, and the arm command goes off (the servo program leaves force mode and
//! stops), on a protective or other stop, on a lost controller, on a tracking error above
//! `robot.max_tracking_error_rad` (the arm farther than that from every target of the last
//! 100 ms), and on a TCP force above `push.max_free_force_n` outside the push (an
//! unexpected contact). The push also aborts on a push force 50 % over `max_force_n`, no
//! seal within `timeout_s`, travel `max_overtravel_m` past the decided grasp point, the
//! gripper reporting no object (its grip timeout), a gripper fault, or a gripper status
//! older than `max_gripper_age_ms`. An abort releases the vacuum only when nothing is held:
//! an object held in the air is never dropped by a fault.
//!
//! Each pick ends in a [`PickOutcome`] joined to its decision by sequence number: the
//! outcome (`held`, `dropped`, `no_seal`, `aborted`, or `reached_pregrasp` without a
//! gripper), where the cup met the object, how far the object moved under the push, the
//! force at the seal and the vacuum.

use dynamo_epick::{EpickRequest, EpickStatus, ObjectDetection};
use dynamo_geometry::kinematics::UrKinematics;
use dynamo_grasp::planner::{ArmState, ReachPlanner};
use dynamo_pipeline::frames::{
    DecisionStatus, GraspDecision, UR_ROBOT_MODE_RUNNING, UR_SAFETY_MOVING,
};
use dynamo_rt_config::{Config, PushConfig};
use dynamo_rtde::ControllerSample;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::Serialize;
use std::time::Duration;

/// The controller's control cycle, s.
pub const CYCLE_S: f64 = 0.002;
/// URScript `runtime_state` of a playing program.
pub const RUNTIME_PLAYING: u32 = 2;
/// The arm trails its servo targets (the network, the controller's cycle, servoj's
/// look-ahead): the tracking error is the distance to the nearest of the targets sent in the
/// last this many cycles (100 ms).
pub const TRACKING_WINDOW: usize = 50;
/// Most pick outcomes kept for the run's summary (a long run's outcomes go to the picks
/// log as they happen).
pub const OUTCOMES_KEPT: usize = 4096;

/// Why a decision was not executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// Not a grasp.
    NotAGrasp,
    /// Another motion is running.
    Busy,
    /// `robot_mode` is not running.
    NotRunning,
    /// `safety_status` forbids motion.
    SafetyStop,
    /// The servo program is not playing on the controller.
    ProgramNotPlaying,
    /// A gripper is configured but not operational, faulted, silent, or still holding.
    GripperNotReady,
    /// The fresh plan from the measured state failed.
    Plan(DecisionStatus),
}

impl Refusal {
    /// Name for tallies.
    pub fn name(self) -> &'static str {
        match self {
            Self::NotAGrasp => "not_a_grasp",
            Self::Busy => "busy",
            Self::NotRunning => "robot_not_running",
            Self::SafetyStop => "safety_stop",
            Self::ProgramNotPlaying => "program_not_playing",
            Self::GripperNotReady => "gripper_not_ready",
            Self::Plan(_) => "plan_failed",
        }
    }
}

/// Why a motion stopped before its end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Abort {
    /// A protective (or other) stop or a mode change.
    Stopped {
        /// `safety_status`.
        safety_status: i32,
        /// `robot_mode`.
        robot_mode: i32,
    },
    /// The arm is too far from the last target.
    TrackingError {
        /// The joint.
        joint: usize,
        /// |actual - target|, rad.
        error_rad: f64,
    },
    /// A TCP force above `push.max_free_force_n` outside the push.
    UnexpectedForce {
        /// |F|, N.
        force_n: f64,
    },
    /// A push force 50 % over `push.max_force_n`.
    ExcessForce {
        /// The push force, N.
        force_n: f64,
    },
    /// No seal within `push.timeout_s`.
    PushTimeout,
    /// Travel `push.max_overtravel_m` past the decided grasp point.
    Overtravel {
        /// Travel from the pre-grasp, m.
        travel_m: f64,
    },
    /// The gripper reported no object while pushing (its grip timeout).
    NoSeal,
    /// The gripper reported a fault.
    GripperFault {
        /// gFLT's name.
        fault: &'static str,
    },
    /// No fresh gripper status.
    GripperStale,
    /// The retract could not be planned (inverse kinematics off the limits or jumping): the
    /// arm stays where it is, the object on the cup.
    RetractFailed,
    /// The RTDE connection failed.
    ConnectionLost,
    /// The bridge was stopped (end of the run).
    Shutdown,
}

impl Abort {
    /// Name for tallies.
    pub fn name(self) -> &'static str {
        match self {
            Self::Stopped { .. } => "stopped",
            Self::TrackingError { .. } => "tracking_error",
            Self::UnexpectedForce { .. } => "unexpected_force",
            Self::ExcessForce { .. } => "excess_force",
            Self::PushTimeout => "push_timeout",
            Self::Overtravel { .. } => "overtravel",
            Self::NoSeal => "no_seal",
            Self::GripperFault { .. } => "gripper_fault",
            Self::GripperStale => "gripper_stale",
            Self::RetractFailed => "retract_failed",
            Self::ConnectionLost => "connection_lost",
            Self::Shutdown => "shutdown",
        }
    }
}

/// What to send this cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Servo {
    /// Servo to this joint target.
    Target([f64; 6]),
    /// Force mode along `direction` (base frame, unit) with `force_n`, at most `speed_m_s`.
    Push {
        /// The approach v, base frame.
        direction: [f64; 3],
        /// The force to push with, N.
        force_n: f64,
        /// Speed limit along v, m/s.
        speed_m_s: f64,
    },
    /// No motion: servo off (hold; leaves force mode).
    Off,
}

/// The gripper's latest status and its age, as the link hands it over.
pub type GripperReading = Option<(EpickStatus, Duration)>;

/// One executed decision's result, joined to it by sequence number.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PickOutcome {
    /// The decision's sequence number (the camera frame's).
    pub decision_sequence: u64,
    /// The frame's capture time, CLOCK_MONOTONIC ns.
    pub capture_time_ns: u64,
    /// `held` (the object came out of the bin on the cup), `dropped` (held, then lost on
    /// the way out), `no_seal`, `aborted`, `reached_pregrasp` (no gripper configured).
    pub outcome: String,
    /// The abort's name, if any.
    pub abort: Option<String>,
    /// The abort's details.
    pub abort_detail: Option<String>,
    /// The decided grasp point (TCP), base frame, m.
    pub tcp_position_m: [f64; 3],
    /// The approach v, base frame.
    pub approach: [f64; 3],
    /// The candidate's grid cell (row, col) in the crop tensor, the label's position.
    pub cell: [f32; 2],
    /// The decision's affordance score.
    pub score: f32,
    /// Travel from the pre-grasp to the first contact (push force above half of f_c), m.
    pub contact_travel_m: Option<f64>,
    /// Travel from the first contact until the object stood still: its movement under the
    /// push (the cup's compression included), m.
    pub moved_m: Option<f64>,
    /// Push force when the seal formed, N.
    pub seal_force_n: Option<f64>,
    /// From the start of the push to the seal, s.
    pub time_to_seal_s: Option<f64>,
    /// Largest push force, N.
    pub max_push_force_n: f64,
    /// The vacuum at the end (before the release), kPa.
    pub vacuum_kpa: Option<f64>,
}

/// Counts and measurements of the executions.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ExecutionStats {
    /// Motions started.
    pub started: u64,
    /// Motions that reached the pre-grasp.
    pub reached_pregrasp: u64,
    /// Pushes begun.
    pub pushes: u64,
    /// Pick outcomes by name.
    pub outcomes: Vec<(String, u64)>,
    /// Decisions not executed, by reason.
    pub refused: Vec<(String, u64)>,
    /// Motions aborted, by reason.
    pub aborted: Vec<(String, u64)>,
    /// Servo targets sent.
    pub targets_sent: u64,
    /// Force-mode cycles sent.
    pub push_cycles: u64,
    /// Capture time to the first servo target of each motion, microseconds: p50, p99, max.
    pub capture_to_first_target_us: Option<[f64; 3]>,
    /// Largest tracking error seen while moving, rad.
    pub max_tracking_error_rad: f64,
    /// Targets outside the joint position limits (must be 0).
    pub targets_outside_limits: u64,
}

fn bump(list: &mut Vec<(String, u64)>, name: &str) {
    match list.iter_mut().find(|(k, _)| k == name) {
        Some((_, n)) => *n += 1,
        None => list.push((name.to_string(), 1)),
    }
}

/// Where the motion is.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Idle,
    Approach,
    Push(PushState),
    Retract,
}

/// The push under way.
#[derive(Debug, Clone, Copy, PartialEq)]
struct PushState {
    started_s: f64,
    start_m: Vector3<f64>,
    direction: Vector3<f64>,
    /// Travel from the pre-grasp to the decided grasp point, m.
    standoff_m: f64,
    force_cmd_n: f64,
    last_travel_m: f64,
    last_s: f64,
    /// Consecutive cycles in contact and still.
    still_cycles: u32,
    /// The ramp has begun (it does not go back to f_c: the cup creeps as the force rises).
    ramping: bool,
}

/// Cycles in contact and slower than `still_speed_m_s` before the object counts as still
/// (20 ms).
const STILL_CYCLES: u32 = 10;

/// The execution state machine.
pub struct Executor {
    planner: ReachPlanner,
    kinematics: UrKinematics,
    push: PushConfig,
    has_gripper: bool,
    q_min: [f64; 6],
    q_max: [f64; 6],
    max_speed_rad_s: [f64; 6],
    max_tracking_error_rad: f64,
    samples: Vec<[f64; 6]>,
    next: usize,
    phase: Phase,
    decision: GraspDecision,
    capture_ns: u64,
    pick: PickOutcome,
    latencies_us: Vec<f64>,
    gripper_request: Option<EpickRequest>,
    /// The gripper's latest reading (an abort without one, on a lost controller, must still
    /// know whether an object is held).
    last_gripper: GripperReading,
    /// The outcomes so far (the first [`OUTCOMES_KEPT`]).
    pub outcomes: Vec<PickOutcome>,
    /// Picks finished (outcomes recorded, kept or not).
    pub picks_finished: u64,
    /// The tally.
    pub stats: ExecutionStats,
}

impl Executor {
    /// For the cell `cfg` (the reach stage's limits and pod; `robot.gripper` and
    /// `robot.push`).
    pub fn new(cfg: &Config) -> Self {
        let (lo, hi) = cfg.robot.position_limits_rad();
        Self {
            planner: ReachPlanner::new(cfg),
            kinematics: UrKinematics::new(cfg.robot.dh_params()),
            push: cfg.robot.push.clone(),
            has_gripper: !cfg.robot.gripper.is_empty(),
            q_min: lo,
            q_max: hi,
            max_speed_rad_s: cfg.robot.max_speed_rad_s(),
            max_tracking_error_rad: cfg.robot.max_tracking_error_rad,
            samples: Vec::with_capacity(1 << 14),
            next: 0,
            phase: Phase::Idle,
            decision: GraspDecision::default(),
            capture_ns: 0,
            pick: PickOutcome::default(),
            latencies_us: Vec::with_capacity(1 << 12),
            gripper_request: None,
            last_gripper: None,
            outcomes: Vec::with_capacity(OUTCOMES_KEPT),
            picks_finished: 0,
            stats: ExecutionStats::default(),
        }
    }

    /// Whether a motion is running.
    pub fn is_moving(&self) -> bool {
        self.phase != Phase::Idle
    }

    /// The gripper request to post, once (vacuum on at the push, off after the pick).
    pub fn take_gripper_request(&mut self) -> Option<EpickRequest> {
        self.gripper_request.take()
    }

    /// Offer decision number `sequence` (captured at `capture_ns`) with the arm as `now`
    /// reports it and the gripper as `gripper` does.
    pub fn offer(
        &mut self,
        d: &GraspDecision,
        sequence: u64,
        capture_ns: u64,
        now: &ControllerSample,
        gripper: GripperReading,
    ) -> Result<(), Refusal> {
        let r = self.plan(d, now, gripper);
        match r {
            Ok(()) => {
                self.phase = Phase::Approach;
                self.next = 0;
                self.capture_ns = capture_ns;
                self.decision = *d;
                self.pick = PickOutcome {
                    decision_sequence: sequence,
                    capture_time_ns: capture_ns,
                    tcp_position_m: d.tcp_position_m,
                    approach: approach_of(d).into(),
                    cell: [d.candidate.cell_row, d.candidate.cell_col],
                    score: d.candidate.score,
                    ..Default::default()
                };
                self.stats.started += 1;
            }
            Err(e) => bump(&mut self.stats.refused, e.name()),
        }
        r
    }

    fn plan(
        &mut self,
        d: &GraspDecision,
        now: &ControllerSample,
        gripper: GripperReading,
    ) -> Result<(), Refusal> {
        if d.status != DecisionStatus::Grasp as u32 {
            return Err(Refusal::NotAGrasp);
        }
        if self.is_moving() {
            return Err(Refusal::Busy);
        }
        if now.robot_mode != UR_ROBOT_MODE_RUNNING {
            return Err(Refusal::NotRunning);
        }
        if !UR_SAFETY_MOVING.contains(&now.safety_status) {
            return Err(Refusal::SafetyStop);
        }
        if now.runtime_state != RUNTIME_PLAYING {
            return Err(Refusal::ProgramNotPlaying);
        }
        if self.has_gripper {
            let ready = gripper.is_some_and(|(s, age)| {
                // Vented: a vacuum left over from the last pick would read as a seal.
                s.is_operational()
                    && !s.fault.is_fault()
                    && !s.object.holds()
                    && s.vacuum_kpa() < 0.5 * self.push.hold_vacuum_kpa
                    && age.as_secs_f64() * 1e3 <= self.push.max_gripper_age_ms
            });
            if !ready {
                return Err(Refusal::GripperNotReady);
            }
        }
        let state = ArmState {
            q: now.actual_q,
            dq: now.actual_qd,
            ddq: [0.0; 6],
        };
        self.samples.clear();
        self.append_leg(&state, &d.entry_joints_rad)?;
        self.append_leg(
            &ArmState::at_rest(d.entry_joints_rad),
            &d.pregrasp_joints_rad,
        )?;
        Ok(())
    }

    /// Plan `from` -> rest at `to` (the reach stage's checks) and append its samples, one per
    /// control cycle, without its start.
    fn append_leg(&mut self, from: &ArmState, to: &[f64; 6]) -> Result<(), Refusal> {
        self.planner
            .trajectory_to(from, to)
            .map_err(Refusal::Plan)?;
        let leg = self.planner.trajectory_samples(CYCLE_S);
        self.samples.extend(leg.iter().skip(1).map(|s| to6(&s.1)));
        Ok(())
    }

    /// One control cycle with the arm as `now` reports it, at host time `now_ns`, the
    /// gripper as `gripper` reports it.
    pub fn step(
        &mut self,
        now: &ControllerSample,
        now_ns: u64,
        gripper: GripperReading,
    ) -> Result<Servo, Abort> {
        if gripper.is_some() {
            self.last_gripper = gripper;
        }
        if self.phase == Phase::Idle {
            return Ok(Servo::Off);
        }
        if now.robot_mode != UR_ROBOT_MODE_RUNNING || !UR_SAFETY_MOVING.contains(&now.safety_status)
        {
            return Err(self.abort(
                Abort::Stopped {
                    safety_status: now.safety_status,
                    robot_mode: now.robot_mode,
                },
                gripper,
            ));
        }
        match self.phase {
            Phase::Push(p) => self.push_step(p, now, gripper),
            _ => self.servo_step(now, now_ns, gripper),
        }
    }

    /// Approach and retract: follow the samples.
    fn servo_step(
        &mut self,
        now: &ControllerSample,
        now_ns: u64,
        gripper: GripperReading,
    ) -> Result<Servo, Abort> {
        let force_n = Vector3::new(now.tcp_force[0], now.tcp_force[1], now.tcp_force[2]).norm();
        // Leaving the push, the cup still presses on the object for a few cycles.
        let leaving_contact = self.phase == Phase::Retract && self.next < TRACKING_WINDOW;
        if force_n > self.push.max_free_force_n && !leaving_contact {
            return Err(self.abort(Abort::UnexpectedForce { force_n }, gripper));
        }
        if self.next > 0 {
            // Distance to the nearest recent target (largest joint error), and its joint.
            let from = self.next.saturating_sub(TRACKING_WINDOW);
            let (error, joint) = self.samples[from..self.next]
                .iter()
                .map(|t| {
                    (0..6)
                        .map(|k| ((now.actual_q[k] - t[k]).abs(), k))
                        .fold((0.0, 0), |a, b| if b.0 > a.0 { b } else { a })
                })
                .fold((f64::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a });
            self.stats.max_tracking_error_rad = self.stats.max_tracking_error_rad.max(error);
            if error > self.max_tracking_error_rad {
                return Err(self.abort(
                    Abort::TrackingError {
                        joint,
                        error_rad: error,
                    },
                    gripper,
                ));
            }
        } else if self.phase == Phase::Approach
            && self.latencies_us.len() < self.latencies_us.capacity()
        {
            self.latencies_us
                .push(now_ns.saturating_sub(self.capture_ns) as f64 / 1e3);
        }
        if self.phase == Phase::Retract {
            if let Some((s, _)) = gripper {
                if self.pick.outcome == "held" && s.object == ObjectDetection::NoObject {
                    self.pick.outcome = "dropped".into();
                }
            }
        }
        if self.next >= self.samples.len() {
            return Ok(self.leg_done(now, gripper));
        }
        let q = self.samples[self.next];
        self.next += 1;
        if q.iter()
            .zip(self.q_min.iter().zip(&self.q_max))
            .any(|(v, (lo, hi))| *v < lo - 1e-9 || *v > hi + 1e-9)
        {
            self.stats.targets_outside_limits += 1;
        }
        self.stats.targets_sent += 1;
        Ok(Servo::Target(q))
    }

    /// The samples ran out: the pre-grasp (push next, or the end without a gripper) or the
    /// entry after the retract (release, the pick's end).
    fn leg_done(&mut self, now: &ControllerSample, gripper: GripperReading) -> Servo {
        match self.phase {
            Phase::Approach => {
                self.stats.reached_pregrasp += 1;
                if !self.has_gripper {
                    self.pick.outcome = "reached_pregrasp".into();
                    self.finish();
                    return Servo::Off;
                }
                let start = self.kinematics.fk(&now.actual_q).translation.vector;
                let grasp = self
                    .kinematics
                    .fk(&self.decision.grasp_joints_rad)
                    .translation
                    .vector;
                let direction = approach_of(&self.decision);
                self.gripper_request = Some(EpickRequest::grip(
                    self.push.vacuum_kpa,
                    self.push.hold_vacuum_kpa,
                    self.push.timeout_s,
                ));
                self.stats.pushes += 1;
                let p = PushState {
                    started_s: now.timestamp_s,
                    start_m: start,
                    direction,
                    standoff_m: (grasp - start).dot(&direction),
                    force_cmd_n: self.push.contact_force_n,
                    last_travel_m: 0.0,
                    last_s: now.timestamp_s,
                    still_cycles: 0,
                    ramping: false,
                };
                self.phase = Phase::Push(p);
                self.push_command(&p)
            }
            _ => {
                if let Some((s, _)) = gripper {
                    self.pick.vacuum_kpa = Some(s.vacuum_kpa());
                    if !s.object.holds() && self.pick.outcome == "held" {
                        self.pick.outcome = "dropped".into();
                    }
                }
                self.gripper_request = Some(EpickRequest::release());
                self.finish();
                Servo::Off
            }
        }
    }

    fn push_command(&mut self, p: &PushState) -> Servo {
        self.stats.push_cycles += 1;
        Servo::Push {
            direction: p.direction.into(),
            force_n: p.force_cmd_n,
            speed_m_s: self.push.speed_m_s,
        }
    }

    /// One force-mode cycle: watch the gripper and the force, adjust the force command.
    fn push_step(
        &mut self,
        mut p: PushState,
        now: &ControllerSample,
        gripper: GripperReading,
    ) -> Result<Servo, Abort> {
        let max_age_s = self.push.max_gripper_age_ms * 1e-3;
        let Some((status, _)) = gripper.filter(|(_, age)| age.as_secs_f64() <= max_age_s) else {
            return Err(self.abort(Abort::GripperStale, gripper));
        };
        if status.fault.is_fault() {
            return Err(self.abort(
                Abort::GripperFault {
                    fault: status.fault.name(),
                },
                gripper,
            ));
        }
        let flange = self.kinematics.fk(&now.actual_q).translation.vector;
        let travel_m = (flange - p.start_m).dot(&p.direction);
        let f = Vector3::new(now.tcp_force[0], now.tcp_force[1], now.tcp_force[2]);
        let push_force_n = -f.dot(&p.direction);
        let elapsed_s = now.timestamp_s - p.started_s;
        self.pick.max_push_force_n = self.pick.max_push_force_n.max(push_force_n);
        if push_force_n > 1.5 * self.push.max_force_n {
            return Err(self.abort(
                Abort::ExcessForce {
                    force_n: push_force_n,
                },
                gripper,
            ));
        }
        // Across the push, nothing should press: the tool has hit something else.
        let lateral_n = (f + p.direction * push_force_n).norm();
        if lateral_n > self.push.max_free_force_n {
            return Err(self.abort(Abort::UnexpectedForce { force_n: lateral_n }, gripper));
        }
        if status.object.holds() {
            // The seal: out of the bin the way the cup came, with the object.
            self.pick.outcome = "held".into();
            self.pick.seal_force_n = Some(push_force_n);
            self.pick.time_to_seal_s = Some(elapsed_s);
            self.pick.vacuum_kpa = Some(status.vacuum_kpa());
            if self.pick.moved_m.is_none() {
                self.pick.moved_m = self.pick.contact_travel_m.map(|c| travel_m - c);
            }
            if self.plan_retract(&now.actual_q).is_err() {
                // The arm stays where it is, the object on the cup: a person takes over.
                return Err(self.abort(Abort::RetractFailed, gripper));
            }
            self.phase = Phase::Retract;
            return self.servo_step(now, 0, gripper);
        }
        if status.object == ObjectDetection::NoObject {
            return Err(self.abort(Abort::NoSeal, gripper));
        }
        if elapsed_s > self.push.timeout_s {
            return Err(self.abort(Abort::PushTimeout, gripper));
        }
        if travel_m > p.standoff_m + self.push.max_overtravel_m {
            return Err(self.abort(Abort::Overtravel { travel_m }, gripper));
        }
        if self.pick.contact_travel_m.is_none() && push_force_n >= 0.5 * self.push.contact_force_n {
            self.pick.contact_travel_m = Some(travel_m);
        }
        let dt = (now.timestamp_s - p.last_s).max(1e-6);
        let speed = (travel_m - p.last_travel_m) / dt;
        if !p.ramping && self.pick.contact_travel_m.is_some() {
            // f_c while the object moves; still for STILL_CYCLES: it rests on support.
            p.still_cycles = if speed < self.push.still_speed_m_s {
                p.still_cycles + 1
            } else {
                0
            };
            if p.still_cycles >= STILL_CYCLES {
                p.ramping = true;
                self.pick.moved_m = self.pick.contact_travel_m.map(|c| travel_m - c);
            }
        }
        if p.ramping {
            p.force_cmd_n =
                (p.force_cmd_n + self.push.ramp_n_per_s * dt).min(self.push.max_force_n);
        }
        p.last_travel_m = travel_m;
        p.last_s = now.timestamp_s;
        self.phase = Phase::Push(p);
        Ok(self.push_command(&p))
    }

    /// The retract's samples: from the flange at `from_q` back along the push's line to the
    /// pre-grasp (the way the cup came in, free by construction; a joint-space move from
    /// inside the bin could sweep the tool into a wall), minimum-jerk timed to at most
    /// `retract_speed_m_s`, each sample the inverse kinematics nearest the previous one; then
    /// the planner's leg from the pre-grasp to the entry. Fails when a sample leaves the joint
    /// limits, a joint would jump (faster than twice its limit), or the line does not end on
    /// the decision's pre-grasp joints.
    fn plan_retract(&mut self, from_q: &[f64; 6]) -> Result<(), ()> {
        let pregrasp = self.decision.pregrasp_joints_rad;
        let start = self.kinematics.fk(from_q);
        let end = self.kinematics.fk(&pregrasp);
        let distance_m = (end.translation.vector - start.translation.vector).norm();
        let duration_s = (1.875 * distance_m / self.push.retract_speed_m_s).max(0.1);
        let n = (duration_s / CYCLE_S).ceil() as usize;
        self.samples.clear();
        self.next = 0;
        let mut q = *from_q;
        for i in 1..=n {
            let tau = i as f64 / n as f64;
            let s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau));
            let pose = nalgebra::Isometry3::from_parts(
                start
                    .translation
                    .vector
                    .lerp(&end.translation.vector, s)
                    .into(),
                start.rotation.slerp(&end.rotation, s),
            );
            let next = self
                .kinematics
                .ik_nearest(&pose, &q, &self.q_min, &self.q_max)
                .ok_or(())?;
            let jump =
                (0..6).any(|k| (next[k] - q[k]).abs() > 2.0 * self.max_speed_rad_s[k] * CYCLE_S);
            if jump {
                return Err(());
            }
            q = next;
            self.samples.push(q);
        }
        if (0..6).any(|k| (q[k] - pregrasp[k]).abs() > 1e-3) {
            return Err(());
        }
        let entry = self.decision.entry_joints_rad;
        self.append_leg(&ArmState::at_rest(pregrasp), &entry)
            .map_err(|_| ())
    }

    /// The connection to the controller ended: failed, or closed at shutdown.
    pub fn connection_ended(&mut self, failed: bool) {
        if self.is_moving() {
            self.abort(
                if failed {
                    Abort::ConnectionLost
                } else {
                    Abort::Shutdown
                },
                None,
            );
        }
    }

    fn abort(&mut self, a: Abort, gripper: GripperReading) -> Abort {
        bump(&mut self.stats.aborted, a.name());
        // Without a fresh reading, the last one: holding or not, never guessed as "not".
        let holding = gripper
            .or(self.last_gripper)
            .is_some_and(|(s, _)| s.object.holds());
        if self.pick.outcome == "held" && holding {
            // Out of the bin or not, the object stays on the cup: no release on a fault.
        } else {
            self.pick.outcome = if a == Abort::NoSeal {
                "no_seal".into()
            } else {
                "aborted".into()
            };
            if self.has_gripper && !holding {
                self.gripper_request = Some(EpickRequest::release());
            }
        }
        self.pick.abort = Some(a.name().into());
        self.pick.abort_detail = Some(format!("{a:?}"));
        self.finish();
        a
    }

    /// Record the pick and go idle.
    fn finish(&mut self) {
        bump(&mut self.stats.outcomes, &self.pick.outcome);
        self.picks_finished += 1;
        if self.outcomes.len() < OUTCOMES_KEPT {
            self.outcomes.push(self.pick.clone());
        }
        self.phase = Phase::Idle;
    }

    /// The latest pick's outcome (valid once the executor is idle again).
    pub fn last_outcome(&self) -> &PickOutcome {
        &self.pick
    }

    /// The tally with the latency percentiles.
    pub fn summary(&self) -> ExecutionStats {
        let mut s = self.stats.clone();
        s.capture_to_first_target_us = crate::report::p50_p99_max(&mut self.latencies_us.clone());
        s
    }
}

/// The decision's approach v in the base frame: the TCP's z axis at the grasp.
fn approach_of(d: &GraspDecision) -> Vector3<f64> {
    let [w, x, y, z] = d.tcp_orientation_wxyz;
    UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)) * Vector3::z()
}

fn to6(q: &[f64]) -> [f64; 6] {
    [q[0], q[1], q[2], q[3], q[4], q[5]]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn running(q: [f64; 6]) -> ControllerSample {
        ControllerSample {
            actual_q: q,
            robot_mode: UR_ROBOT_MODE_RUNNING,
            safety_status: 1,
            runtime_state: RUNTIME_PLAYING,
            ..Default::default()
        }
    }

    fn grasp(cfg: &Config, offset_rad: f64) -> GraspDecision {
        let mut d = GraspDecision {
            status: DecisionStatus::Grasp as u32,
            ..Default::default()
        };
        let mut entry = cfg.robot.home_pose_rad;
        entry[0] += offset_rad;
        let mut pre = entry;
        pre[5] += 0.02;
        d.entry_joints_rad = entry;
        d.pregrasp_joints_rad = pre;
        d
    }

    #[test]
    fn unsafe_states_are_refused_by_name() {
        let cfg = Config::default();
        let mut x = Executor::new(&cfg);
        let home = cfg.robot.home_pose_rad;
        let d = grasp(&cfg, 0.05);
        let mut s = running(home);
        s.robot_mode = 5;
        assert_eq!(x.offer(&d, 0, 0, &s, None), Err(Refusal::NotRunning));
        let mut s = running(home);
        s.safety_status = 3;
        assert_eq!(x.offer(&d, 0, 0, &s, None), Err(Refusal::SafetyStop));
        let mut s = running(home);
        s.runtime_state = 1;
        assert_eq!(x.offer(&d, 0, 0, &s, None), Err(Refusal::ProgramNotPlaying));
        let not = GraspDecision::default();
        assert_eq!(
            x.offer(&not, 0, 0, &running(home), None),
            Err(Refusal::NotAGrasp)
        );
        assert!(!x.is_moving());
        assert_eq!(x.step(&running(home), 0, None), Ok(Servo::Off));
    }

    #[test]
    fn a_motion_follows_its_samples_and_stops_on_a_protective_stop() {
        let cfg = Config::default();
        let mut x = Executor::new(&cfg);
        let d = grasp(&cfg, 0.05);
        x.offer(&d, 0, 0, &running(cfg.robot.home_pose_rad), None)
            .unwrap();
        assert_eq!(
            x.offer(&d, 0, 0, &running(cfg.robot.home_pose_rad), None),
            Err(Refusal::Busy)
        );
        // The arm follows each target exactly for a while.
        let mut q = cfg.robot.home_pose_rad;
        for _ in 0..50 {
            match x.step(&running(q), 0, None).unwrap() {
                Servo::Target(t) => q = t,
                other => panic!("ended early: {other:?}"),
            }
        }
        // A protective stop: aborted, named, servo off from then on.
        let mut s = running(q);
        s.safety_status = 3;
        assert!(matches!(
            x.step(&s, 0, None),
            Err(Abort::Stopped {
                safety_status: 3,
                ..
            })
        ));
        assert_eq!(x.step(&running(q), 0, None), Ok(Servo::Off));
        // A new motion from where the arm stands runs to its end: the pre-grasp.
        x.offer(&d, 0, 0, &running(q), None).unwrap();
        let mut last = q;
        while let Servo::Target(t) = x.step(&running(last), 0, None).unwrap() {
            last = t;
        }
        assert!(last
            .iter()
            .zip(&d.pregrasp_joints_rad)
            .all(|(a, b)| (a - b).abs() < 1e-6));
        let st = x.summary();
        assert_eq!((st.started, st.reached_pregrasp), (2, 1));
        assert_eq!(st.aborted, vec![("stopped".to_string(), 1)]);
        assert_eq!(st.targets_outside_limits, 0);
    }

    #[test]
    fn an_arm_that_does_not_follow_is_a_tracking_error() {
        let cfg = Config::default();
        let mut x = Executor::new(&cfg);
        let home = cfg.robot.home_pose_rad;
        x.offer(&grasp(&cfg, 0.3), 0, 0, &running(home), None)
            .unwrap();
        // The arm stays at home while the targets move on.
        let err = (0..2000).find_map(|_| x.step(&running(home), 0, None).err());
        assert!(matches!(err, Some(Abort::TrackingError { .. })), "{err:?}");
    }

    /// A gripper status: operational, `object`, at `pressure_kpa`.
    fn epick(object: ObjectDetection, pressure_kpa: u8) -> GripperReading {
        Some((
            EpickStatus {
                activated: true,
                mode: dynamo_epick::registers::Mode::Advanced,
                regulating: true,
                activation_status: 3,
                object,
                actuator: dynamo_epick::Actuator::Gripping,
                fault: dynamo_epick::Fault(0),
                pressure_request_kpa: 40,
                pressure_kpa,
            },
            Duration::ZERO,
        ))
    }

    fn with_gripper() -> Config {
        let mut cfg = Config::default();
        cfg.robot.gripper = "epick://127.0.0.1".into();
        cfg
    }

    /// Run the approach with the arm following exactly; the first push command.
    fn to_the_push(x: &mut Executor, cfg: &Config, d: &GraspDecision) -> ([f64; 6], Servo) {
        let idle = epick(ObjectDetection::Regulating, 100);
        x.offer(d, 7, 0, &running(cfg.robot.home_pose_rad), idle)
            .unwrap();
        let mut q = cfg.robot.home_pose_rad;
        loop {
            match x.step(&running(q), 0, idle).unwrap() {
                Servo::Target(t) => q = t,
                push @ Servo::Push { .. } => return (q, push),
                Servo::Off => panic!("no push"),
            }
        }
    }

    /// The arm at `q` feeling a push force `f_n` against v = base z (the test decisions'
    /// approach).
    fn pressing(q: [f64; 6], f_n: f64, t_s: f64) -> ControllerSample {
        let mut s = running(q);
        s.tcp_force[2] = -f_n;
        s.timestamp_s = t_s;
        s
    }

    /// Through the approach and the push to the seal: the retract has begun. The arm's
    /// joints and the gripper's reading (holding).
    fn retracting_with_the_object(x: &mut Executor, cfg: &Config) -> ([f64; 6], GripperReading) {
        let (q, _) = to_the_push(x, cfg, &pushed(cfg));
        x.take_gripper_request();
        let held = epick(ObjectDetection::DetectedAtMaxVacuum, 40);
        assert!(matches!(
            x.step(&pressing(q, 9.0, 0.002), 0, held),
            Ok(Servo::Target(_))
        ));
        (q, held)
    }

    fn pushed(cfg: &Config) -> GraspDecision {
        let mut d = grasp(cfg, 0.05);
        d.tcp_orientation_wxyz = [1.0, 0.0, 0.0, 0.0];
        d.grasp_joints_rad = d.pregrasp_joints_rad;
        d
    }

    #[test]
    fn the_push_ramps_until_the_seal_then_retracts_and_releases() {
        let cfg = with_gripper();
        let mut x = Executor::new(&cfg);
        let d = pushed(&cfg);
        let (q, first) = to_the_push(&mut x, &cfg, &d);
        assert_eq!(
            first,
            Servo::Push {
                direction: [0.0, 0.0, 1.0],
                force_n: cfg.robot.push.contact_force_n,
                speed_m_s: cfg.robot.push.speed_m_s
            }
        );
        let grip = x.take_gripper_request().expect("vacuum on at the push");
        assert!(grip.regulate && grip.pressure_request_kpa == 40);
        // The cup rests on the object pressing with f_c: still, so the force ramps.
        let regulating = epick(ObjectDetection::Regulating, 97);
        let mut t = 0.0;
        let mut force = 0.0;
        for _ in 0..200 {
            t += CYCLE_S;
            match x.step(&pressing(q, force, t), 0, regulating).unwrap() {
                Servo::Push { force_n, .. } => force = force_n,
                other => panic!("{other:?}"),
            }
        }
        // 10 still cycles, then 190 of ramp at 30 N/s.
        let expected = 3.0 + 30.0 * CYCLE_S * 190.0;
        assert!((force - expected).abs() < 0.1, "{force} vs {expected}");
        // The seal: the retract to the pre-grasp and the entry, then the release.
        let held = epick(ObjectDetection::DetectedAtMaxVacuum, 40);
        let Ok(Servo::Target(mut last)) = x.step(&pressing(q, force, t), 0, held) else {
            panic!("no retract");
        };
        while let Servo::Target(tq) = x.step(&pressing(last, 0.0, t), 0, held).unwrap() {
            last = tq;
        }
        assert!(last
            .iter()
            .zip(&d.entry_joints_rad)
            .all(|(a, b)| (a - b).abs() < 1e-6));
        let release = x.take_gripper_request().expect("released at the entry");
        assert_eq!(release, EpickRequest::release());
        let o = x.last_outcome();
        assert_eq!((o.decision_sequence, o.outcome.as_str()), (7, "held"));
        assert!((o.seal_force_n.unwrap() - force).abs() < 1e-9);
        assert_eq!(o.vacuum_kpa, Some(60.0));
        assert_eq!(x.summary().outcomes, vec![("held".to_string(), 1)]);
    }

    #[test]
    fn a_silent_gripper_aborts_the_push_and_vents() {
        let cfg = with_gripper();
        let mut x = Executor::new(&cfg);
        let (q, _) = to_the_push(&mut x, &cfg, &pushed(&cfg));
        x.take_gripper_request();
        let old =
            epick(ObjectDetection::Regulating, 97).map(|(s, _)| (s, Duration::from_millis(150)));
        assert_eq!(
            x.step(&pressing(q, 1.0, 0.002), 0, old),
            Err(Abort::GripperStale)
        );
        assert_eq!(x.take_gripper_request(), Some(EpickRequest::release()));
        assert_eq!(x.last_outcome().outcome, "aborted");
        assert_eq!(x.step(&running(q), 0, old), Ok(Servo::Off));
    }

    #[test]
    fn a_stop_while_holding_keeps_the_vacuum_and_the_next_pick_waits() {
        let cfg = with_gripper();
        let mut x = Executor::new(&cfg);
        let (q, held) = retracting_with_the_object(&mut x, &cfg);
        let mut s = running(q);
        s.safety_status = 3;
        assert!(matches!(x.step(&s, 0, held), Err(Abort::Stopped { .. })));
        // Never dropped by a fault: no release.
        assert_eq!(x.take_gripper_request(), None);
        assert_eq!(x.last_outcome().outcome, "held");
        // Still holding, or a vacuum not yet vented: the next decision waits.
        let d = pushed(&cfg);
        assert_eq!(
            x.offer(&d, 8, 0, &running(q), held),
            Err(Refusal::GripperNotReady)
        );
        assert_eq!(
            x.offer(
                &d,
                8,
                0,
                &running(q),
                epick(ObjectDetection::Regulating, 70)
            ),
            Err(Refusal::GripperNotReady)
        );
    }

    #[test]
    fn a_lost_controller_while_holding_keeps_the_vacuum() {
        let cfg = with_gripper();
        let mut x = Executor::new(&cfg);
        let _ = retracting_with_the_object(&mut x, &cfg);
        // The RTDE connection fails mid-retract: no gripper reading comes with it.
        x.connection_ended(true);
        assert_eq!(x.take_gripper_request(), None, "never dropped");
        assert_eq!(x.last_outcome().outcome, "held");
        assert_eq!(x.last_outcome().abort.as_deref(), Some("connection_lost"));
    }

    #[test]
    fn a_force_across_the_push_is_an_unexpected_contact() {
        let cfg = with_gripper();
        let mut x = Executor::new(&cfg);
        let (q, _) = to_the_push(&mut x, &cfg, &pushed(&cfg));
        let mut s = pressing(q, 2.0, 0.002);
        s.tcp_force[0] = 40.0;
        let r = x.step(&s, 0, epick(ObjectDetection::Regulating, 97));
        assert!(
            matches!(r, Err(Abort::UnexpectedForce { force_n }) if (force_n - 40.0).abs() < 1e-9),
            "{r:?}"
        );
    }
}
