//! One suction grasp attempt, executed in physics as the original DYNAMO-GRASP simulator does
//! (thesis chapter 3.5-3.6; its `calculate_grasp_action`, `detect_target_object_movement`,
//! `evaluate_suction_grasp_success`, `detect_oscillation`).
//!
//! Given a grasp point p and approach v (unit, bin frame) on a settled scene:
//! 1. controller noise shifts the cup's line sideways and tilts v;
//! 2. the tool chain (cup, rod, EPick body: the pipeline's `[tool]`) sweeps along v from the
//!    reach stage's pre-grasp: if anything but the target touches it first (another object, a
//!    bin wall), the attempt fails with `Collision`; if the target is touched first by the rod
//!    or the body instead of the cup, or the cup's centre line misses it, with `MissedTarget`;
//! 3. from first contact, every physics step:
//!    - the contact is where the cup's centre line meets the target's current surface;
//!      S_deform is measured there along v on the target's exact geometry
//!      (`dynamo_grasp::seal::deform_score`, the pipeline's function, with rim rays cast onto
//!      the collider); a rim point off the target gives S = 0;
//!    - while the target moves, the cup is velocity-controlled as the original's arm is: it
//!      pushes with `gain * (speed - target speed along v)`, at most `gain * speed` (3 N), so
//!      a free object is shoved along at about the commanded 0.15 m/s with the force it takes;
//!      once the target has not moved over the last `rest_steps` steps (supported), the force
//!      ramps at `ramp_n_per_s` until it reaches F(S_deform) + the attempt's noise (seal
//!      formed), or the target moves again (back to velocity control); with
//!      `sim.seal_judgement = "first-contact"` (the original's code) F is judged once, from
//!      the first contact's S_deform, and the seal forms only while the current S_deform is
//!      above 0.1;
//!    - losing the centre-line contact is `LostContact`; the horizon is `Timeout`;
//! 4. a seal with a force trace that drops faster than the original's oscillation test
//!    allows is `Oscillation`; otherwise `Success`, labelled with the original's rule on the
//!    target's movement `m = sum |dtran| + (1 - |q_t . q_t+1|)` sampled at 12 Hz: `1 - m`
//!    below 0.3, 0.7 up to 0.8, 0 beyond (the thesis' `s = 1 - p_move`, p_move = min(m, 0.3),
//!    plus the code's cut-off). Toppling is not a failure of its own (it is not in the
//!    original either): a toppled object that ends up supported can still be sealed, and pays
//!    for its movement.
//!
//! Reachability (the reach stage's IK, joint limits, arm and tool vs the pod) is checked by
//! the caller before physics, with the pipeline's own planner.

use crate::config::{SealJudgement, SimConfig};
use crate::world::{build_world, PhysicsScene, SettledScene};
use dynamo_grasp::seal::{
    deform_score, seal_force_n, tangent_basis, RimContact, RimSurface, SealParams,
    MIN_SEALABLE_SCORE,
};
use dynamo_rt_config::{Config, ToolConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::parry::query::{cast_shapes, ShapeCastOptions};
use rapier3d::parry::shape::Cylinder;
use rapier3d::prelude::*;
use serde::Serialize;

/// Largest p_move (the thesis' clamp).
pub const MAX_P_MOVE: f32 = 0.3;
/// Movement beyond which the original's labelling gives a success the label 0.
pub const ZERO_LABEL_MOVEMENT: f32 = 0.8;
/// Rate at which the original sampled the target's pose for the movement sum, Hz (every 5th
/// pose of its 60 Hz loop).
pub const MOVEMENT_SAMPLE_HZ: f32 = 12.0;
/// Rate of the original's force samples (its 60 Hz control loop), Hz.
pub const FORCE_SAMPLE_HZ: f32 = 60.0;
/// Window of the rolling mean in the oscillation test, force samples.
const OSCILLATION_WINDOW: usize = 10;

/// How an attempt ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// The force reached F(S_deform): a seal formed.
    Success,
    /// The tool touched another object or the bin before the target.
    Collision,
    /// The arm cannot reach the grasp pose (IK, joint limits, singular approach).
    Unreachable,
    /// The arm or tool would hit the pod on the way (the reach stage's check).
    ArmCollision,
    /// The cup's centre line does not meet the target, or the tool reaches it before the cup.
    MissedTarget,
    /// The target turned away from under the cup (the centre line left it).
    LostContact,
    /// The seal formed, but the force trace oscillated (the original's test).
    Oscillation,
    /// No seal within the horizon.
    Timeout,
}

impl Outcome {
    /// Every outcome, in report order.
    pub const ALL: [Outcome; 8] = [
        Outcome::Success,
        Outcome::Collision,
        Outcome::Unreachable,
        Outcome::ArmCollision,
        Outcome::MissedTarget,
        Outcome::LostContact,
        Outcome::Oscillation,
        Outcome::Timeout,
    ];

    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Collision => "collision",
            Outcome::Unreachable => "unreachable",
            Outcome::ArmCollision => "arm_collision",
            Outcome::MissedTarget => "missed_target",
            Outcome::LostContact => "lost_contact",
            Outcome::Oscillation => "oscillation",
            Outcome::Timeout => "timeout",
        }
    }
}

/// The tool and where the push starts, from the pipeline's configuration: the simulator
/// executes the same tool the reach stage plans with.
#[derive(Debug, Clone)]
pub struct GraspRig {
    /// The tool chain.
    pub tool: ToolConfig,
    /// The seal model (cup radius and height).
    pub seal: SealParams,
    /// Where the straight push starts, metres before p (the reach stage's pre-grasp).
    pub approach_start_m: f32,
}

impl GraspRig {
    /// From the pipeline configuration.
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            tool: cfg.tool.clone(),
            seal: SealParams::from_config(cfg),
            approach_start_m: cfg.reach.pregrasp_distance_m as f32,
        }
    }
}

/// One commanded grasp in the bin frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspCommand {
    /// Grasp point, metres.
    pub point_m: Vec3,
    /// Approach direction (unit; into the surface).
    pub approach: Vec3,
}

/// One physics step of an attempt (kept when tracing, for `dynamo sim show`).
#[derive(Debug, Clone, Serialize)]
pub struct TraceSample {
    /// Time since first contact, seconds.
    pub t_s: f32,
    /// Commanded cup force, newtons.
    pub force_n: f32,
    /// Force the seal needs now (F(S) plus the attempt's noise), newtons; 0 = none possible.
    pub required_n: f32,
    /// S_deform now.
    pub s_deform: f32,
    /// True while the target counts as supported (force ramping).
    pub ramping: bool,
    /// Object poses: (id, position, rotation xyzw).
    pub poses: Vec<(u8, [f32; 3], [f32; 4])>,
}

/// What the tool touched first when that ended the attempt (`collision`, `missed_target`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct FirstTouch {
    /// The tool part: `cup`, `tool_rod` or `tool_body`.
    pub part: &'static str,
    /// The object's instance id; none = a bin wall.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub object: Option<u8>,
    /// The bin wall (`floor`, `ceiling`, `back`, `side_-y`, `side_+y`); none = an object.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wall: Option<&'static str>,
}

/// The result of one attempt.
#[derive(Debug, Clone, Serialize)]
pub struct GraspResult {
    /// How it ended.
    pub outcome: Outcome,
    /// Label: the original's rule on the movement for a success (see the module docs), else 0.
    pub score: f32,
    /// The thesis' p_move = min(movement, 0.3), 0 before contact.
    pub p_move: f32,
    /// The target's movement sum (12 Hz samples), unclamped.
    pub movement: f32,
    /// Largest rotation of the target from its settled pose during the push, degrees.
    pub max_tilt_deg: f32,
    /// S_deform at the end (at the seal on success).
    pub s_deform: f32,
    /// Force at the end, newtons.
    pub force_n: f32,
    /// Physics steps from first contact.
    pub steps: u32,
    /// Why the reach stage refused the grasp (`unreachable` / `arm_collision` outcomes).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reach_refusal: Option<ReachRefusal>,
    /// What the tool touched first (`collision`, `missed_target` outcomes).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_touch: Option<FirstTouch>,
    /// Steps, when tracing.
    #[serde(skip)]
    pub trace: Vec<TraceSample>,
}

/// The reach stage's reason for refusing a grasp: its decision status and, for a collision,
/// which arm or tool link hit which bin wall first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct ReachRefusal {
    /// The reach stage's status name (`unreachable`, `joint_limit`, `singular`, `collision`, ...).
    pub status: &'static str,
    /// Where in the motion (`entry`, `entry_path`, `approach`, `trajectory`).
    pub phase: &'static str,
    /// For `collision`: the link.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub link: Option<&'static str>,
    /// For `collision`: the wall.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wall: Option<&'static str>,
}

impl FirstTouch {
    /// `part/wall` or `part/object`, for tables.
    pub fn label(&self) -> String {
        format!("{}/{}", self.part, self.wall.unwrap_or("object"))
    }
}

impl ReachRefusal {
    /// One line for tables: `collision tool_body/floor` or the status alone.
    pub fn label(&self) -> String {
        match (self.link, self.wall) {
            (Some(l), Some(w)) => format!("{} @{} {l}/{w}", self.status, self.phase),
            _ => format!("{} @{}", self.status, self.phase),
        }
    }
}

impl GraspResult {
    /// A failure decided before or without physics (reach refusal, no contact, no candidate).
    pub fn from_outcome(outcome: Outcome) -> Self {
        Self {
            outcome,
            score: 0.0,
            p_move: 0.0,
            movement: 0.0,
            max_tilt_deg: 0.0,
            s_deform: 0.0,
            force_n: 0.0,
            steps: 0,
            reach_refusal: None,
            first_touch: None,
            trace: Vec::new(),
        }
    }

    /// A refusal by the reach stage.
    pub fn from_refusal(outcome: Outcome, refusal: ReachRefusal) -> Self {
        Self {
            reach_refusal: Some(refusal),
            ..Self::from_outcome(outcome)
        }
    }
}

fn perturb(cmd: &GraspCommand, cfg: &SimConfig, rng: &mut ChaCha8Rng) -> GraspCommand {
    let v = cmd.approach.normalize();
    let (t1, t2) = tangent_basis(v.to_array());
    let (t1, t2) = (Vec3::from(t1), Vec3::from(t2));
    let sample = |rng: &mut ChaCha8Rng, sigma: f32| {
        if sigma > 0.0 {
            Normal::new(0.0f32, sigma).expect("sigma > 0").sample(rng)
        } else {
            0.0
        }
    };
    let dp = t1 * sample(rng, cfg.controller_position_sigma_m)
        + t2 * sample(rng, cfg.controller_position_sigma_m);
    let a = cfg.controller_angle_sigma_deg.to_radians();
    let tilt =
        Quat::from_axis_angle(t1, sample(rng, a)) * Quat::from_axis_angle(t2, sample(rng, a));
    GraspCommand {
        point_m: cmd.point_m + dp,
        approach: (tilt * v).normalize(),
    }
}

fn cast_onto(
    phys: &PhysicsScene,
    collider: ColliderHandle,
    origin: Vec3,
    dir: Vec3,
    max: f32,
) -> Option<f32> {
    let c = &phys.world.colliders[collider];
    c.shape()
        .cast_ray(c.position(), &Ray::new(origin, dir), max, true)
}

/// The tool's parts as (name, cylinder, distance of its centre behind the cup face).
fn tool_parts(tool: &ToolConfig) -> [(&'static str, Cylinder, f32); 3] {
    let face = tool.cup_to_m as f32;
    let part = |name, r: f64, from: f64, to: f64| {
        let (from, to) = (from as f32, to as f32);
        (
            name,
            Cylinder::new((to - from) * 0.5, r as f32),
            face - (from + to) * 0.5,
        )
    };
    [
        part("cup", tool.cup_radius_m, tool.cup_from_m, tool.cup_to_m),
        part(
            "tool_rod",
            tool.rod_radius_m,
            tool.rod_from_m,
            tool.rod_to_m,
        ),
        part(
            "tool_body",
            tool.body_radius_m,
            tool.body_from_m,
            tool.body_to_m,
        ),
    ]
}

/// The first collider a tool part touches when the tool sweeps with its cup face from `start`
/// along `dir` over `travel_m`: (part name, collider, time of impact). Against the bin walls
/// the cup counts `cup_wall_allowance_m` narrower (its lip gives way).
fn first_touch(
    phys: &PhysicsScene,
    start: Vec3,
    dir: Vec3,
    travel_m: f32,
    tool: &ToolConfig,
    cup_wall_allowance_m: f32,
) -> Option<(&'static str, ColliderHandle, f32)> {
    // Rapier's cylinders stand along their local y: turn y onto the approach.
    let rot = Quat::from_rotation_arc(Vec3::Y, -dir);
    let opts = ShapeCastOptions::with_max_time_of_impact(travel_m);
    let mut best: Option<(&'static str, ColliderHandle, f32)> = None;
    for (name, cyl, behind) in tool_parts(tool) {
        let pose = Pose::from_parts(start - dir * behind, rot);
        let narrow = Cylinder::new(
            cyl.half_height,
            (cyl.radius - cup_wall_allowance_m).max(1e-4),
        );
        for (handle, c) in phys.world.colliders.iter() {
            let is_wall = phys.walls.iter().any(|w| w.0 == handle);
            let shape = if name == "cup" && is_wall {
                &narrow
            } else {
                &cyl
            };
            if let Ok(Some(hit)) =
                cast_shapes(&pose, dir, shape, c.position(), Vec3::ZERO, c.shape(), opts)
            {
                if best.is_none_or(|(_, _, t)| hit.time_of_impact < t) {
                    best = Some((name, handle, hit.time_of_impact));
                }
            }
        }
    }
    best
}

/// The target's exact surface for S_deform: rim rays cast onto its collider along v.
struct ColliderSurface<'a> {
    phys: &'a PhysicsScene,
    collider: ColliderHandle,
    /// Rays start this far behind the rim plane.
    back_m: f32,
    /// A rim contact further than this from the rim plane is not under the cup.
    max_height_m: f32,
}

impl RimSurface for ColliderSurface<'_> {
    fn contact(&mut self, rim: [f32; 3], a: [f32; 3]) -> Option<RimContact> {
        let (rim, a) = (Vec3::from(rim), Vec3::from(a));
        let t = cast_onto(self.phys, self.collider, rim - a * self.back_m, a, 1.0)?;
        let height_m = t - self.back_m;
        (height_m.abs() < self.max_height_m).then_some(RimContact {
            height_m,
            lateral_miss_m: 0.0,
        })
    }
}

/// The original's oscillation test on a 60 Hz force trace: a rolling mean over 10 samples
/// whose gradient (central differences) falls below `-drop` somewhere.
pub fn oscillates(force_60hz: &[f32], drop: f32) -> bool {
    if force_60hz.len() < OSCILLATION_WINDOW + 1 {
        return false;
    }
    let means: Vec<f32> = force_60hz
        .windows(OSCILLATION_WINDOW)
        .map(|w| w.iter().sum::<f32>() / OSCILLATION_WINDOW as f32)
        .collect();
    let n = means.len();
    let interior = (1..n - 1).map(|i| (means[i + 1] - means[i - 1]) * 0.5);
    let last = means[n - 1] - means[n - 2];
    interior.chain([last]).any(|g| g < -drop)
}

/// Physics steps of `step_s` seconds between two samples taken at `rate_hz` (at least 1).
pub fn steps_per_sample(step_s: f32, rate_hz: f32) -> usize {
    ((1.0 / rate_hz) / step_s).round().max(1.0) as usize
}

/// One term of the thesis' movement sum `m`: between two poses of the target 1/12 s apart,
/// the translation (metres) plus `1 - |q0 . q1|` (unit quaternions, either sign).
pub fn movement_term(t0: [f32; 3], q0: [f32; 4], t1: [f32; 3], q1: [f32; 4]) -> f32 {
    let (t0, t1) = (Vec3::from_array(t0), Vec3::from_array(t1));
    let (q0, q1) = (Quat::from_array(q0), Quat::from_array(q1));
    (t1 - t0).length() + (1.0 - q1.dot(q0).abs())
}

/// The movement sum over a recorded pose track (x, y, z, then a unit quaternion, recorded at
/// `pose_hz`), sampled at [`MOVEMENT_SAMPLE_HZ`] from the first pose as the original's
/// preprocessing samples its `object_disp`.
pub fn movement_of_track(poses: &[[f32; 7]], pose_hz: f32) -> f32 {
    let every = steps_per_sample(1.0 / pose_hz, MOVEMENT_SAMPLE_HZ);
    let pose = |p: &[f32; 7]| ([p[0], p[1], p[2]], [p[3], p[4], p[5], p[6]]);
    poses
        .iter()
        .step_by(every)
        .zip(poses.iter().step_by(every).skip(1))
        .map(|(a, b)| {
            let ((t0, q0), (t1, q1)) = (pose(a), pose(b));
            movement_term(t0, q0, t1, q1)
        })
        .sum()
}

/// The label of a success from the target's movement (the original's rule).
pub fn success_label(movement: f32) -> f32 {
    if movement < MAX_P_MOVE {
        1.0 - movement
    } else if movement < ZERO_LABEL_MOVEMENT {
        1.0 - MAX_P_MOVE
    } else {
        0.0
    }
}

/// Execute one grasp on `settled` (reset to its settled state first). `seed` draws the
/// controller and seal-force noise; `trace` keeps every step for inspection.
pub fn execute(
    settled: &SettledScene,
    target_id: u8,
    command: &GraspCommand,
    cfg: &SimConfig,
    rig: &GraspRig,
    seed: u64,
    trace: bool,
) -> GraspResult {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cmd = perturb(command, cfg, &mut rng);
    let force_noise = if cfg.seal_force_noise {
        Normal::new(0.0f32, 1.0)
            .expect("unit normal")
            .sample(&mut rng)
    } else {
        0.0
    };
    let v = cmd.approach;
    let mut phys = build_world(
        &settled.scene.bin,
        &settled.scene.objects,
        &settled.props,
        cfg,
        0.0,
    );
    let Some(&(_, target_body, target_collider)) =
        phys.objects.iter().find(|(id, _, _)| *id == target_id)
    else {
        return GraspResult::from_outcome(Outcome::MissedTarget);
    };
    let line_origin = cmd.point_m - v * rig.approach_start_m;
    let travel = rig.approach_start_m + 0.05;
    let object_of = |c: ColliderHandle| phys.objects.iter().find(|o| o.2 == c).map(|o| o.0);
    let wall_of = |c: ColliderHandle| phys.walls.iter().find(|w| w.0 == c).map(|w| w.1);
    match first_touch(
        &phys,
        line_origin,
        v,
        travel,
        &rig.tool,
        cfg.cup_wall_allowance_m,
    ) {
        Some(("cup", c, _)) if c == target_collider => {}
        Some((part, c, _)) => {
            let outcome = if c == target_collider {
                Outcome::MissedTarget
            } else {
                Outcome::Collision
            };
            return GraspResult {
                first_touch: Some(FirstTouch {
                    part,
                    object: object_of(c),
                    wall: wall_of(c),
                }),
                ..GraspResult::from_outcome(outcome)
            };
        }
        None => return GraspResult::from_outcome(Outcome::MissedTarget),
    }
    if cast_onto(&phys, target_collider, line_origin, v, travel).is_none() {
        return GraspResult::from_outcome(Outcome::MissedTarget);
    }
    let initial_rot = *phys.world.bodies[target_body].rotation();
    let mut window =
        vec![(phys.world.bodies[target_body].translation(), initial_rot); cfg.rest_steps];
    let move_angle = cfg.move_threshold_deg.to_radians();
    let movement_every = steps_per_sample(cfg.step_s, MOVEMENT_SAMPLE_HZ);
    let force_every = steps_per_sample(cfg.step_s, FORCE_SAMPLE_HZ);
    let mut last_pose = window[0];
    let mut movement = 0.0f32;
    let mut max_tilt = 0.0f32;
    let mut force_trace: Vec<f32> = Vec::with_capacity(cfg.horizon_steps() / force_every + 1);
    let max_force = cfg.push_gain_n_s_per_m * cfg.approach_speed_m_s;
    let mut force = max_force;
    let mut samples = Vec::new();
    let mut s_deform = 0.0f32;
    let horizon = cfg.horizon_steps();
    // The force a seal needs at score `s` (this attempt's noise draw), None if no force seals.
    let seal_force = |s: f32| seal_force_n(s).map(|(mean, sd)| (mean + force_noise * sd).max(0.5));
    let mut first_contact_force: Option<Option<f32>> = None;
    let end =
        |outcome: Outcome, movement: f32, tilt: f32, s: f32, f: f32, steps: usize, samples| {
            GraspResult {
                outcome,
                score: if outcome == Outcome::Success {
                    success_label(movement)
                } else {
                    0.0
                },
                p_move: movement.min(MAX_P_MOVE),
                movement,
                max_tilt_deg: tilt.to_degrees(),
                s_deform: s,
                force_n: f,
                steps: steps as u32,
                reach_refusal: None,
                first_touch: None,
                trace: samples,
            }
        };
    for step in 0..horizon {
        // Contact and seal on the target's current surface.
        let Some(toi) = cast_onto(&phys, target_collider, line_origin, v, 1.0) else {
            return end(
                Outcome::LostContact,
                movement,
                max_tilt,
                0.0,
                force,
                step,
                samples,
            );
        };
        let contact = line_origin + v * toi;
        let mut surface = ColliderSurface {
            phys: &phys,
            collider: target_collider,
            back_m: rig.approach_start_m,
            max_height_m: 2.0 * rig.seal.cup_height_m,
        };
        s_deform = deform_score(&mut surface, contact.to_array(), v.to_array(), &rig.seal);
        let required = match cfg.seal_judgement {
            SealJudgement::Continuous => seal_force(s_deform),
            // The first contact's force, while the current contact still seals.
            SealJudgement::FirstContact => {
                let first = *first_contact_force.get_or_insert(seal_force(s_deform));
                first.filter(|_| s_deform > MIN_SEALABLE_SCORE)
            }
        };
        // Is the target moving? Judged over a window of steps, so contact jitter against a
        // wall is not "moving".
        let b = &phys.world.bodies[target_body];
        let (t_now, q_now) = (b.translation(), *b.rotation());
        let speed_along_v = b.velocity_at_point(contact).dot(v);
        let slot = step % window.len();
        let (t_then, q_then) = window[slot];
        let full = step >= window.len();
        let moving = full
            && ((t_now - t_then).length() > cfg.move_threshold_m
                || q_now.angle_between(q_then) > move_angle);
        window[slot] = (t_now, q_now);
        let ramping = full && !moving;
        if !ramping {
            // Velocity control: what it takes to keep the object at the commanded speed.
            force = (cfg.push_gain_n_s_per_m * (cfg.approach_speed_m_s - speed_along_v))
                .clamp(0.0, max_force);
        }
        if ramping {
            if let Some(req) = required {
                if force >= req {
                    let outcome = if oscillates(&force_trace, cfg.oscillation_drop_n) {
                        Outcome::Oscillation
                    } else {
                        Outcome::Success
                    };
                    return end(outcome, movement, max_tilt, s_deform, force, step, samples);
                }
            }
            force = (force + cfg.ramp_n_per_s * cfg.step_s).min(cfg.max_force_n);
        }
        if step % force_every == 0 {
            force_trace.push(force);
        }
        if trace {
            samples.push(TraceSample {
                t_s: step as f32 * cfg.step_s,
                force_n: force,
                required_n: required.unwrap_or(0.0),
                s_deform,
                ramping,
                poses: phys
                    .objects
                    .iter()
                    .map(|&(id, b, _)| {
                        let b = &phys.world.bodies[b];
                        (id, b.translation().to_array(), b.rotation().to_array())
                    })
                    .collect(),
            });
        }
        let body = &mut phys.world.bodies[target_body];
        // Rapier keeps user forces and torques across steps, and resets them separately.
        body.reset_forces(true);
        body.reset_torques(true);
        body.add_force_at_point(v * force, contact, true);
        phys.world.step();
        let body = &phys.world.bodies[target_body];
        let (t, q) = (body.translation(), *body.rotation());
        max_tilt = max_tilt.max(q.angle_between(initial_rot));
        if (step + 1) % movement_every == 0 {
            let (t0, q0) = last_pose;
            movement += movement_term(t0.to_array(), q0.to_array(), t.to_array(), q.to_array());
            last_pose = (t, q);
        }
    }
    end(
        Outcome::Timeout,
        movement,
        max_tilt,
        s_deform,
        force,
        horizon,
        samples,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn oscillation_test_follows_the_original() {
        // A steady ramp does not oscillate; a 10 N collapse within a few samples does.
        let ramp: Vec<f32> = (0..60).map(|i| i as f32 * 0.2).collect();
        assert!(!oscillates(&ramp, 0.8));
        let mut collapse = ramp.clone();
        collapse.extend([2.0; 20]);
        assert!(oscillates(&collapse, 0.8));
        assert!(!oscillates(&[5.0; 5], 0.8));
    }

    #[test]
    fn success_labels_follow_the_originals_rule() {
        assert!((success_label(0.05) - 0.95).abs() < 1e-6);
        assert_eq!(success_label(0.5), 0.7);
        assert_eq!(success_label(0.9), 0.0);
    }
}
