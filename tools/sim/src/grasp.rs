//! One suction grasp attempt, executed in physics (thesis chapter 3.5).
//!
//! Given a grasp point p and approach v (unit, base frame) on a settled scene:
//! 1. controller noise shifts the cup's line sideways and tilts v;
//! 2. the tool (cup + shaft, a cylinder of the cup radius) sweeps along v from
//!    `approach_start_m` before p: if it touches anything but the target first (another
//!    object, a bin wall), the attempt fails with `Collision`; if the cup's centre line does
//!    not meet the target, with `MissedTarget`;
//! 3. from first contact, every physics step:
//!    - the contact is where the cup's centre line meets the target's current surface; the
//!      eight rim points of the cup circle are cast along v onto the target, and S_deform is
//!      computed from their heights (`dynamo_infer::seal::score_from_rim_heights`, the same
//!      formula as the analytic scorer); a rim point off the target gives S = 0;
//!    - while the target moves, the cup pushes with the constant force f_c; once it has been
//!      at rest for `rest_steps` steps (supported), the force ramps at `ramp_n_per_s` until
//!      it reaches F(S_deform) (seal formed: success), or the target moves again (back to
//!      f_c);
//!    - the target's tilt beyond `topple_deg` fails with `Toppled`; losing the centre line
//!      contact with `LostContact`; the horizon with `Timeout`;
//! 4. a success scores `1 - p_move`, p_move = clamp(sum_t |dtran| + (1 - |q_t+1 . q_t|), 0,
//!    0.3) over the target's motion; a failure scores 0.
//!
//! Reachability (the reach stage's IK, joint limits, bin collision of the arm) is checked by
//! the caller before physics, with the pipeline's own planner.

use crate::config::SimConfig;
use crate::world::{build_world, PhysicsScene, SettledScene};
use dynamo_capture::scene::Shape;
use dynamo_infer::seal::{score_from_rim_heights, seal_force_n, tangent_basis, RIM_POINTS};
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
    /// The arm or tool body would hit the bin on the approach (the reach stage's check).
    ArmCollision,
    /// The cup's centre line does not meet the target.
    MissedTarget,
    /// The target turned away from under the cup (the centre line left it).
    LostContact,
    /// The target tilted beyond `topple_deg`.
    Toppled,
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
        Outcome::Toppled,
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
            Outcome::Toppled => "toppled",
            Outcome::Timeout => "timeout",
        }
    }
}

/// One commanded grasp in the base frame.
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

/// The result of one attempt.
#[derive(Debug, Clone, Serialize)]
pub struct GraspResult {
    /// How it ended.
    pub outcome: Outcome,
    /// Label: `1 - p_move` on success, else 0.
    pub score: f32,
    /// The thesis' p_move (clamped), 0 before contact.
    pub p_move: f32,
    /// S_deform at the end (at the seal on success).
    pub s_deform: f32,
    /// Force at the end, newtons.
    pub force_n: f32,
    /// Physics steps from first contact.
    pub steps: u32,
    /// Why the reach stage refused the grasp (`unreachable` / `arm_collision` outcomes).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reach_refusal: Option<ReachRefusal>,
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
    /// For `collision`: the link.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub link: Option<&'static str>,
    /// For `collision`: the wall.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wall: Option<&'static str>,
}

impl ReachRefusal {
    /// One line for tables: `collision tool_body/floor` or the status alone.
    pub fn label(&self) -> String {
        match (self.link, self.wall) {
            (Some(l), Some(w)) => format!("{} {l}/{w}", self.status),
            _ => self.status.to_string(),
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
            s_deform: 0.0,
            force_n: 0.0,
            steps: 0,
            reach_refusal: None,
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

/// The first collider the tool touches sweeping from `start` along `dir` over `travel_m`.
fn first_touch(
    phys: &PhysicsScene,
    start: Vec3,
    dir: Vec3,
    travel_m: f32,
    cfg: &SimConfig,
) -> Option<(ColliderHandle, f32)> {
    // The tool: a cylinder of the cup radius whose front face is at `start`.
    let tool = Cylinder::new(cfg.tool_length_m * 0.5, cfg.cup_radius_m);
    let rot = Quat::from_rotation_arc(Vec3::Y, -dir);
    let pose = Pose::from_parts(start - dir * (cfg.tool_length_m * 0.5), rot);
    let opts = ShapeCastOptions::with_max_time_of_impact(travel_m);
    let mut best: Option<(ColliderHandle, f32)> = None;
    for (handle, c) in phys.world.colliders.iter() {
        if let Ok(Some(hit)) =
            cast_shapes(&pose, dir, &tool, c.position(), Vec3::ZERO, c.shape(), opts)
        {
            if best.is_none_or(|(_, t)| hit.time_of_impact < t) {
                best = Some((handle, hit.time_of_impact));
            }
        }
    }
    best
}

/// How far the target turned over, radians. A cuboid: the tilt of its initially vertical
/// local axis. A cylinder: the change of its axis' angle to the vertical, so a lying
/// cylinder rolling about its own axis (it moves, and pays p_move) does not count as toppled.
fn topple_angle_rad(shape: &Shape, initial: Quat, now: Quat) -> f32 {
    match shape {
        Shape::Cuboid { .. } => {
            let up_local = initial.inverse() * Vec3::Z;
            (now * up_local).dot(Vec3::Z).clamp(-1.0, 1.0).acos()
        }
        Shape::Cylinder { .. } => {
            let elevation = |q: Quat| (q * Vec3::Z).dot(Vec3::Z).abs().clamp(0.0, 1.0).acos();
            (elevation(now) - elevation(initial)).abs()
        }
    }
}

/// Execute one grasp on `settled` (reset to its settled state first). `seed` draws the
/// controller and seal-force noise; `trace` keeps every step for inspection.
pub fn execute(
    settled: &SettledScene,
    target_id: u8,
    command: &GraspCommand,
    cfg: &SimConfig,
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
    let line_origin = cmd.point_m - v * cfg.approach_start_m;
    let travel = cfg.approach_start_m + 0.05;
    match first_touch(&phys, line_origin, v, travel, cfg) {
        Some((c, _)) if c == target_collider => {}
        Some(_) => return GraspResult::from_outcome(Outcome::Collision),
        None => return GraspResult::from_outcome(Outcome::MissedTarget),
    }
    if cast_onto(&phys, target_collider, line_origin, v, travel).is_none() {
        return GraspResult::from_outcome(Outcome::MissedTarget);
    }
    let (t1, t2) = tangent_basis(v.to_array());
    let (t1, t2) = (Vec3::from(t1), Vec3::from(t2));
    let rim: [Vec3; RIM_POINTS] = std::array::from_fn(|k| {
        let a = k as f32 * std::f32::consts::TAU / RIM_POINTS as f32;
        (t1 * a.cos() + t2 * a.sin()) * cfg.cup_radius_m
    });
    let initial_rot = *phys.world.bodies[target_body].rotation();
    let target_shape = settled
        .scene
        .objects
        .iter()
        .find(|o| o.id == target_id)
        .map(|o| o.shape)
        .expect("the target is a scene object");
    let mut prev_t = phys.world.bodies[target_body].translation();
    let mut prev_q = initial_rot;
    let mut movement = 0.0f32;
    let mut force = cfg.push_force_n;
    let mut ramping = false;
    let mut window = vec![(prev_t, prev_q); cfg.rest_steps];
    let move_angle = cfg.move_threshold_deg.to_radians();
    let mut samples = Vec::new();
    let topple = cfg.topple_deg.to_radians();
    let mut s_deform = 0.0f32;
    let horizon = cfg.horizon_steps();
    let finish = |outcome: Outcome, movement: f32, s: f32, f: f32, steps: usize, samples| {
        let p_move = movement.clamp(0.0, MAX_P_MOVE);
        GraspResult {
            outcome,
            score: if outcome == Outcome::Success {
                1.0 - p_move
            } else {
                0.0
            },
            p_move,
            s_deform: s,
            force_n: f,
            steps: steps as u32,
            reach_refusal: None,
            trace: samples,
        }
    };
    for step in 0..horizon {
        // Contact and seal on the target's current surface.
        let Some(toi) = cast_onto(&phys, target_collider, line_origin, v, 1.0) else {
            return finish(Outcome::LostContact, movement, 0.0, force, step, samples);
        };
        let contact = line_origin + v * toi;
        let mut heights = [0.0f32; RIM_POINTS];
        let mut rim_on_target = true;
        for (h, r) in heights.iter_mut().zip(&rim) {
            match cast_onto(&phys, target_collider, line_origin + *r, v, 1.0) {
                Some(t) if (t - toi).abs() < 2.0 * cfg.cup_height_m => *h = t,
                _ => {
                    rim_on_target = false;
                    break;
                }
            }
        }
        s_deform = if rim_on_target {
            score_from_rim_heights(&heights, cfg.cup_height_m)
        } else {
            0.0
        };
        let required = seal_force_n(s_deform).map(|(mean, sd)| (mean + force_noise * sd).max(0.5));
        // Force control: constant push while moving, ramp once supported. Motion is judged
        // over a window of steps, so contact jitter against a wall is not "moving".
        let (t_now, q_now) = {
            let b = &phys.world.bodies[target_body];
            (b.translation(), *b.rotation())
        };
        let slot = step % window.len();
        let (t_then, q_then) = window[slot];
        let full = step >= window.len();
        let moving = full
            && ((t_now - t_then).length() > cfg.move_threshold_m
                || q_now.angle_between(q_then) > move_angle);
        window[slot] = (t_now, q_now);
        if moving {
            ramping = false;
            force = cfg.push_force_n;
        } else if full {
            ramping = true;
        }
        if ramping {
            if let Some(req) = required {
                if force >= req {
                    return finish(Outcome::Success, movement, s_deform, force, step, samples);
                }
            }
            force += cfg.ramp_n_per_s * cfg.step_s;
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
        movement += (t - prev_t).length() + (1.0 - q.dot(prev_q).abs());
        prev_t = t;
        prev_q = q;
        if topple_angle_rad(&target_shape, initial_rot, q) > topple {
            return finish(
                Outcome::Toppled,
                movement,
                s_deform,
                force,
                step + 1,
                samples,
            );
        }
    }
    finish(
        Outcome::Timeout,
        movement,
        s_deform,
        force,
        horizon,
        samples,
    )
}
