//! A bin scene as a rapier3d world, and settling it by physics.
//!
//! The bin's five walls (the face toward the robot is open) are fixed 20 mm boxes around the
//! interior; each object is a dynamic body with its randomised mass and friction. Rapier's
//! cylinders stand along their local y, ours along local z, so cylinder colliders carry a
//! 90 degree rotation about x. Gravity is -z in the robot base frame.
//!
//! Settling drops the generator's placement from a few millimetres and steps until every
//! object has been at rest for a few steps. A scene that does not come to rest in time, loses
//! an object out of the bin, or has an object shift further than a stable placement would
//! (it toppled or slid off its support) is rejected: the caller draws another one.

use crate::config::SimConfig;
use dynamo_capture::scene::{Bin, Scene, SceneObject, Shape};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::*;

/// Bin wall thickness in the physics world, metres.
const WALL_M: f32 = 0.02;

/// Physical properties drawn per object (domain randomisation).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ObjectProps {
    /// Mass after the +- jitter, kilograms.
    pub mass_kg: f32,
    /// Friction coefficient.
    pub friction: f32,
}

/// A scene at rest, ready for grasp attempts.
#[derive(Debug, Clone)]
pub struct SettledScene {
    /// The scene with the settled object poses (what the camera sees).
    pub scene: Scene,
    /// Per object (same order as `scene.objects`).
    pub props: Vec<ObjectProps>,
    /// Physics steps the settling took.
    pub settle_steps: usize,
}

/// Why a placement was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SettleFailure {
    /// Still moving at the end of `settle_max_s`.
    #[error("still moving after the settling horizon")]
    NotAtRest,
    /// An object left the bin.
    #[error("an object left the bin")]
    LeftBin,
    /// An object moved further than `settle_max_shift_m`.
    #[error("an object shifted while settling")]
    Shifted,
}

/// The rapier world of one scene with the handle of each object.
pub struct PhysicsScene {
    /// The world (public: grasp execution steps it and applies forces).
    pub world: PhysicsWorld,
    /// Body and collider per object, in `scene.objects` order.
    pub objects: Vec<(u8, RigidBodyHandle, ColliderHandle)>,
}

/// Draw the domain randomisation of each object deterministically from `seed`.
pub fn draw_props(scene: &Scene, cfg: &SimConfig, seed: u64) -> Vec<ObjectProps> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7072_6f70);
    scene
        .objects
        .iter()
        .map(|o| {
            let jitter = if cfg.mass_jitter > 0.0 {
                rng.random_range(-cfg.mass_jitter..=cfg.mass_jitter)
            } else {
                0.0
            };
            let [lo, hi] = cfg.friction_range;
            let friction = if hi > lo {
                rng.random_range(lo..=hi)
            } else {
                lo
            };
            ObjectProps {
                mass_kg: o.mass_kg * (1.0 + jitter),
                friction,
            }
        })
        .collect()
}

fn object_collider(o: &SceneObject, p: &ObjectProps) -> ColliderBuilder {
    let b = match o.shape {
        Shape::Cuboid { half } => ColliderBuilder::cuboid(half.x, half.y, half.z),
        Shape::Cylinder {
            radius,
            half_height,
        } => ColliderBuilder::cylinder(half_height, radius).rotation(Vec3::new(
            std::f32::consts::FRAC_PI_2,
            0.0,
            0.0,
        )),
    };
    b.mass(p.mass_kg).friction(p.friction).restitution(0.0)
}

/// Scene (glam 0.30) vector -> physics (rapier's glam) vector.
pub fn to_physics(v: glam::Vec3) -> Vec3 {
    Vec3::from_array(v.to_array())
}

/// Physics vector -> scene vector.
pub fn to_scene(v: Vec3) -> glam::Vec3 {
    glam::Vec3::from_array(v.to_array())
}

/// The object pose as a rapier pose.
pub fn pose_of(o: &SceneObject) -> Pose {
    let q = glam::Quat::from_mat3(&o.rotation).normalize();
    Pose::from_parts(to_physics(o.position), Quat::from_array(q.to_array()))
}

/// A physics rotation as a scene rotation matrix.
pub fn rotation_to_scene(q: Quat) -> glam::Mat3 {
    glam::Mat3::from_quat(glam::Quat::from_array(q.to_array()))
}

/// Build the world: fixed bin walls and one dynamic body per object, raised by `lift_m`.
pub fn build_world(
    bin: &Bin,
    objects: &[SceneObject],
    props: &[ObjectProps],
    cfg: &SimConfig,
    lift_m: f32,
) -> PhysicsScene {
    let mut world = PhysicsWorld::new();
    world.gravity = Vec3::new(0.0, 0.0, -9.81);
    world.integration_parameters.dt = cfg.step_s;
    world.integration_parameters.num_solver_iterations = cfg.solver_iterations;
    let (lo, hi) = (to_physics(bin.min), to_physics(bin.max));
    let c = (lo + hi) * 0.5;
    let h = (hi - lo) * 0.5;
    let w = WALL_M * 0.5;
    // (centre, half extents): floor, ceiling, back, two sides; each overlaps the corners.
    let walls = [
        (
            Vec3::new(c.x, c.y, lo.z - w),
            Vec3::new(h.x + WALL_M, h.y + WALL_M, w),
        ),
        (
            Vec3::new(c.x, c.y, hi.z + w),
            Vec3::new(h.x + WALL_M, h.y + WALL_M, w),
        ),
        (
            Vec3::new(hi.x + w, c.y, c.z),
            Vec3::new(w, h.y + WALL_M, h.z + WALL_M),
        ),
        (
            Vec3::new(c.x, lo.y - w, c.z),
            Vec3::new(h.x + WALL_M, w, h.z + WALL_M),
        ),
        (
            Vec3::new(c.x, hi.y + w, c.z),
            Vec3::new(h.x + WALL_M, w, h.z + WALL_M),
        ),
    ];
    for (centre, half) in walls {
        world.insert(
            RigidBodyBuilder::fixed().translation(centre),
            ColliderBuilder::cuboid(half.x, half.y, half.z).friction(cfg.bin_friction),
        );
    }
    let mut handles = Vec::with_capacity(objects.len());
    for (o, p) in objects.iter().zip(props) {
        let mut pose = pose_of(o);
        pose.translation.z += lift_m;
        let (body, collider) = world.insert(
            RigidBodyBuilder::dynamic()
                .pose(pose)
                .can_sleep(false)
                .ccd_enabled(false),
            object_collider(o, p),
        );
        handles.push((o.id, body, collider));
    }
    PhysicsScene {
        world,
        objects: handles,
    }
}

impl PhysicsScene {
    /// The objects of `template` at their current simulated poses.
    pub fn current_objects(&self, template: &[SceneObject]) -> Vec<SceneObject> {
        template
            .iter()
            .zip(&self.objects)
            .map(|(o, &(_, body, _))| {
                let b = &self.world.bodies[body];
                SceneObject {
                    position: to_scene(b.translation()),
                    rotation: rotation_to_scene(*b.rotation()),
                    ..*o
                }
            })
            .collect()
    }

    /// True when every object moves slower than the rest thresholds.
    pub fn at_rest(&self, cfg: &SimConfig) -> bool {
        self.objects.iter().all(|&(_, body, _)| {
            let b = &self.world.bodies[body];
            b.linvel().length() < cfg.rest_speed_m_s && b.angvel().length() < cfg.rest_angular_rad_s
        })
    }
}

fn inside_bin(bin: &Bin, p: glam::Vec3) -> bool {
    let slack = glam::Vec3::splat(0.01);
    p.cmpge(bin.min - slack).all() && p.cmple(bin.max + slack).all()
}

/// Settle a generated scene. `seed` draws the object properties.
pub fn settle(scene: &Scene, cfg: &SimConfig, seed: u64) -> Result<SettledScene, SettleFailure> {
    let props = draw_props(scene, cfg, seed);
    let mut phys = build_world(&scene.bin, &scene.objects, &props, cfg, cfg.drop_height_m);
    let max_steps = (cfg.settle_max_s / cfg.step_s).ceil() as usize;
    let mut still = 0usize;
    let mut steps = 0usize;
    while steps < max_steps {
        phys.world.step();
        steps += 1;
        if phys.at_rest(cfg) {
            still += 1;
            if still >= cfg.rest_steps {
                break;
            }
        } else {
            still = 0;
        }
    }
    let settled = phys.current_objects(&scene.objects);
    for (before, after) in scene.objects.iter().zip(&settled) {
        if !inside_bin(&scene.bin, after.position) {
            return Err(SettleFailure::LeftBin);
        }
        if (after.position - before.position).length() > cfg.settle_max_shift_m + cfg.drop_height_m
        {
            return Err(SettleFailure::Shifted);
        }
    }
    if still < cfg.rest_steps {
        return Err(SettleFailure::NotAtRest);
    }
    Ok(SettledScene {
        scene: Scene {
            objects: settled,
            ..scene.clone()
        },
        props,
        settle_steps: steps,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use dynamo_capture::scene::generate_scene;

    fn bin() -> Bin {
        Bin::from_center_size([0.75, -0.18, 0.30], [0.30, 0.40, 0.25])
    }

    #[test]
    fn generated_scenes_mostly_settle_in_place_and_deterministically() {
        let cfg = SimConfig::default();
        let mut ok = 0;
        for seed in 0..30 {
            let s = generate_scene(seed, bin());
            let a = settle(&s, &cfg, seed);
            let b = settle(&s, &cfg, seed);
            match (a, b) {
                (Ok(a), Ok(b)) => {
                    assert_eq!(a.scene, b.scene, "seed {seed} not deterministic");
                    ok += 1;
                    for (o0, o1) in s.objects.iter().zip(&a.scene.objects) {
                        // Resting placements stay within a few millimetres.
                        assert!((o0.position - o1.position).length() < 0.035);
                    }
                }
                (Err(a), Err(b)) => assert_eq!(a, b),
                _ => panic!("seed {seed}: settling differs between runs"),
            }
        }
        assert!(ok >= 20, "only {ok} of 30 scenes settled");
    }
}
