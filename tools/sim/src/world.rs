//! A bin scene as a rapier3d world: the original's spawn, settling, and the re-spawn check.
//!
//! Everything is in the bin frame (x into the bin from its opening, z up, gravity -z). The
//! bin's five walls (the opening is open) are fixed 20 mm boxes around the interior; each
//! object is a dynamic body with its mass and friction. Rapier's cylinders stand along their
//! local y, ours along local z, so cylinder colliders carry a 90 degree rotation about x.
//!
//! Spawning follows the original DYNAMO-GRASP environment: 1-3 catalogue objects, each in a
//! uniformly random orientation (three Euler angles in [0, 2 pi)), centred in a small region
//! near the back of the bin, all released at once. The original places them at one height and
//! lets PhysX push overlapping bodies apart; ours are raised until they overlap nothing and
//! fall from there (rapier's depenetration of interpenetrating bodies is not PhysX's).
//! Settling steps until every object has been at rest for a few steps; a scene that does not
//! come to rest in time or loses an object out of the bin is redrawn, and so is one whose
//! settled poses, placed again at rest, drift by more than a few millimetres (the original's
//! stability check by re-spawning).

use crate::config::SimConfig;
use dynamo_synthetic::scene::{draw_objects, Bin, Scene, SceneObject, Shape, FIRST_OBJECT_ID};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::*;

/// Bin wall thickness in the physics world, metres.
pub(crate) const WALL_M: f32 = 0.02;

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
    /// The settled poses drift when placed again at rest.
    #[error("the settled poses are not stable when re-spawned")]
    Unstable,
}

/// The rapier world of one scene with the handle of each object.
pub struct PhysicsScene {
    /// The world (public: grasp execution steps it and applies forces).
    pub world: PhysicsWorld,
    /// Body and collider per object, in `scene.objects` order.
    pub objects: Vec<(u8, RigidBodyHandle, ColliderHandle)>,
    /// The bin walls' colliders and names (the reach stage's: `floor`, `ceiling`, `back`,
    /// `side_-y`, `side_+y`).
    pub walls: Vec<(ColliderHandle, &'static str)>,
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

/// The object's collision shape and its pose in the object's frame.
pub fn object_shape(o: &SceneObject) -> (SharedShape, Pose) {
    match o.shape {
        Shape::Cuboid { half } => (SharedShape::cuboid(half.x, half.y, half.z), Pose::IDENTITY),
        Shape::Cylinder {
            radius,
            half_height,
        } => (
            SharedShape::cylinder(half_height, radius),
            Pose::from_parts(
                Vec3::ZERO,
                Quat::from_rotation_x(std::f32::consts::FRAC_PI_2),
            ),
        ),
    }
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
    // The floor, ceiling and sides run from `overhang` in front of the opening (x = lo.x)
    // to the back wall's far face; `cx` and `hx` are their centre and half length in x.
    let overhang = cfg.wall_overhang_m;
    // (Written as offsets from the interior's centre and half length so that an overhang
    // of WALL_M gives bit for bit the boxes the datasets before 2026-12-25 were labelled in.)
    let (cx, hx) = (
        c.x + (WALL_M - overhang) * 0.5,
        h.x + (WALL_M + overhang) * 0.5,
    );
    // (name, centre, half extents): floor, ceiling, back, two sides; each overlaps the
    // corners.
    let walls = [
        (
            "floor",
            Vec3::new(cx, c.y, lo.z - w),
            Vec3::new(hx, h.y + WALL_M, w),
        ),
        (
            "ceiling",
            Vec3::new(cx, c.y, hi.z + w),
            Vec3::new(hx, h.y + WALL_M, w),
        ),
        (
            "back",
            Vec3::new(hi.x + w, c.y, c.z),
            Vec3::new(w, h.y + WALL_M, h.z + WALL_M),
        ),
        (
            "side_-y",
            Vec3::new(cx, lo.y - w, c.z),
            Vec3::new(hx, w, h.z + WALL_M),
        ),
        (
            "side_+y",
            Vec3::new(cx, hi.y + w, c.z),
            Vec3::new(hx, w, h.z + WALL_M),
        ),
    ];
    let mut wall_handles = Vec::with_capacity(walls.len());
    for (name, centre, half) in walls {
        let (_, collider) = world.insert(
            RigidBodyBuilder::fixed().translation(centre),
            ColliderBuilder::cuboid(half.x, half.y, half.z).friction(cfg.bin_friction),
        );
        wall_handles.push((collider, name));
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
        walls: wall_handles,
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

/// Whether two objects' shapes overlap (exact, parry).
fn overlaps(a: &SceneObject, b: &SceneObject) -> bool {
    let (sa, la) = object_shape(a);
    let (sb, lb) = object_shape(b);
    let pa = pose_of(a) * la;
    let pb = pose_of(b) * lb;
    rapier3d::parry::query::intersection_test(&pa, sa.as_ref(), &pb, sb.as_ref())
        .map(|r| r.intersecting)
        .unwrap_or(true)
}

/// Clearance kept to the walls and between spawned objects, metres.
const SPAWN_MARGIN_M: f32 = 0.002;
/// Orientation draws per object before it is left out.
const SPAWN_TRIES: usize = 50;
/// Height step while raising an object clear of the others, metres.
const RAISE_STEP_M: f32 = 0.002;

/// The original's spawn of scene `seed` (see the module docs): objects in random
/// orientations near the back of the bin, clear of the walls and of each other, not settled.
pub fn spawn_scene(seed: u64, bin: Bin, cfg: &SimConfig) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let drawn = draw_objects(&mut rng);
    let m = SPAWN_MARGIN_M;
    let mut objects: Vec<SceneObject> = Vec::with_capacity(drawn.len());
    let uniform = |rng: &mut ChaCha8Rng, [lo, hi]: [f32; 2]| {
        if hi > lo {
            rng.random_range(lo..hi)
        } else {
            lo
        }
    };
    for &(kind, mass_kg) in &drawn {
        for _ in 0..SPAWN_TRIES {
            let tau = std::f32::consts::TAU;
            let (ax, ay, az) = (
                rng.random_range(0.0..tau),
                rng.random_range(0.0..tau),
                rng.random_range(0.0..tau),
            );
            let mut obj = SceneObject {
                id: FIRST_OBJECT_ID + objects.len() as u8,
                name: kind.name,
                shape: kind.shape,
                rotation: glam::Mat3::from_euler(glam::EulerRot::XYZ, ax, ay, az),
                position: glam::Vec3::ZERO,
                mass_kg,
            };
            let h = obj.aabb_half();
            let x = uniform(&mut rng, cfg.spawn_x_m);
            let y = uniform(&mut rng, cfg.spawn_y_m);
            let (x_lo, x_hi) = (bin.min.x + h.x + m, bin.max.x - h.x - m);
            let (y_lo, y_hi) = (bin.min.y + h.y + m, bin.max.y - h.y - m);
            if x_lo > x_hi || y_lo > y_hi {
                continue; // does not fit the bin this way round
            }
            obj.position = glam::Vec3::new(
                x.clamp(x_lo, x_hi),
                y.clamp(y_lo, y_hi),
                (bin.min.z + cfg.spawn_z_m).max(bin.min.z + h.z + m),
            );
            while obj.position.z + h.z <= bin.max.z - m && objects.iter().any(|o| overlaps(&obj, o))
            {
                obj.position.z += RAISE_STEP_M;
            }
            if obj.position.z + h.z > bin.max.z - m {
                continue; // no room under the ceiling
            }
            objects.push(obj);
            break;
        }
    }
    if objects.is_empty() {
        // 50 orientations of the first object into an empty bin cannot all fail for the
        // catalogue's sizes; keep the function total anyway.
        let (kind, mass_kg) = drawn[0];
        let mut obj = SceneObject {
            id: FIRST_OBJECT_ID,
            name: kind.name,
            shape: kind.shape,
            rotation: glam::Mat3::IDENTITY,
            position: glam::Vec3::ZERO,
            mass_kg,
        };
        let h = obj.aabb_half();
        obj.position = glam::Vec3::new(
            (bin.min.x + bin.max.x) * 0.5,
            (bin.min.y + bin.max.y) * 0.5,
            bin.min.z + h.z + m,
        );
        objects.push(obj);
    }
    Scene { seed, bin, objects }
}

/// Step until every object has been at rest for `rest_steps` steps or `max_steps` passed;
/// returns the steps taken and whether it came to rest.
fn run_until_rest(phys: &mut PhysicsScene, cfg: &SimConfig, max_steps: usize) -> (usize, bool) {
    let mut still = 0usize;
    for step in 1..=max_steps {
        phys.world.step();
        if phys.at_rest(cfg) {
            still += 1;
            if still >= cfg.rest_steps {
                return (step, true);
            }
        } else {
            still = 0;
        }
    }
    (max_steps, false)
}

/// Settle a spawned scene. `seed` draws the object properties.
pub fn settle(scene: &Scene, cfg: &SimConfig, seed: u64) -> Result<SettledScene, SettleFailure> {
    let props = draw_props(scene, cfg, seed);
    let mut phys = build_world(&scene.bin, &scene.objects, &props, cfg, 0.0);
    let max_steps = (cfg.settle_max_s / cfg.step_s).ceil() as usize;
    let (steps, rested) = run_until_rest(&mut phys, cfg, max_steps);
    let settled = phys.current_objects(&scene.objects);
    if settled.iter().any(|o| !inside_bin(&scene.bin, o.position)) {
        return Err(SettleFailure::LeftBin);
    }
    if !rested {
        return Err(SettleFailure::NotAtRest);
    }
    // The re-spawn check: the settled poses, placed again at rest, must stay put.
    let mut again = build_world(&scene.bin, &settled, &props, cfg, 0.0);
    let check_steps = (cfg.stability_check_s / cfg.step_s).ceil() as usize;
    for _ in 0..check_steps {
        again.world.step();
    }
    let drift: f32 = settled
        .iter()
        .zip(again.current_objects(&settled))
        .map(|(a, b)| (a.position - b.position).length())
        .sum();
    if drift.is_nan() || drift > cfg.stability_max_shift_m {
        return Err(SettleFailure::Unstable);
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

    fn bin() -> Bin {
        Bin::from_size(dynamo_rt_config::DYNAMO_GRASP_BIN_SIZE_M)
    }

    /// The walls containing a bin-frame point.
    fn walls_at(phys: &PhysicsScene, p: Vec3) -> Vec<&'static str> {
        phys.walls
            .iter()
            .filter(|(h, _)| {
                let c = &phys.world.colliders[*h];
                c.shape().contains_point(c.position(), p)
            })
            .map(|&(_, name)| name)
            .collect()
    }

    #[test]
    fn walls_reach_in_front_of_the_opening_only_by_the_configured_overhang() {
        let b = bin();
        // 10 mm in front of the opening's plane, 5 mm below the floor's top, mid-width.
        let in_front = Vec3::new(b.min.x - 0.01, 0.0, b.min.z - 0.005);
        // The same point 10 mm inside the bin is floor either way.
        let inside = Vec3::new(b.min.x + 0.01, 0.0, b.min.z - 0.005);
        let world = |overhang_m: f32| {
            let cfg = SimConfig {
                wall_overhang_m: overhang_m,
                ..SimConfig::default()
            };
            build_world(&b, &[], &[], &cfg, 0.0)
        };
        let overhanging = world(WALL_M);
        assert_eq!(walls_at(&overhanging, in_front), ["floor"]);
        let flush = world(SimConfig::default().wall_overhang_m);
        assert!(walls_at(&flush, in_front).is_empty());
        assert_eq!(walls_at(&flush, inside), ["floor"]);
        assert_eq!(walls_at(&overhanging, inside), ["floor"]);
    }

    #[test]
    fn spawned_scenes_overlap_nothing_and_settle_deterministically() {
        let cfg = SimConfig::default();
        let mut ok = 0;
        for seed in 0..30 {
            let s = spawn_scene(seed, bin(), &cfg);
            assert_eq!(s, spawn_scene(seed, bin(), &cfg));
            assert!((1..=3).contains(&s.objects.len()));
            for (i, a) in s.objects.iter().enumerate() {
                let h = a.aabb_half();
                assert!(
                    a.position.z - h.z >= s.bin.min.z,
                    "seed {seed}: below the floor"
                );
                assert!(
                    a.position.z + h.z <= s.bin.max.z,
                    "seed {seed}: above the ceiling"
                );
                for b in &s.objects[i + 1..] {
                    assert!(!overlaps(a, b), "seed {seed}: spawned objects overlap");
                }
            }
            match (settle(&s, &cfg, seed), settle(&s, &cfg, seed)) {
                (Ok(a), Ok(b)) => {
                    assert_eq!(a.scene, b.scene, "seed {seed} not deterministic");
                    ok += 1;
                }
                (Err(a), Err(b)) => assert_eq!(a, b),
                _ => panic!("seed {seed}: settling differs between runs"),
            }
        }
        assert!(ok >= 15, "only {ok} of 30 scenes settled");
    }
}
