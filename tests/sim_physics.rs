//! Physics sanity of grasp execution against the thesis' qualitative findings: a box
//! against the back wall pushed at its centre seals; a tall free-standing cylinder pushed near
//! its top topples; the same cylinder pushed low does not topple and moves less per unit of
//! success (it slides to the wall and seals, or moves less).

use dynamo_capture::scene::{Bin, Scene, SceneObject, Shape};
use dynamo_sim::config::SimConfig;
use dynamo_sim::grasp::{execute, GraspCommand, Outcome};
use dynamo_sim::world::{settle, SettledScene};
use glam::{Mat3, Vec3};
use rapier3d::glamx::Vec3 as PVec3;

fn bin() -> Bin {
    Bin::from_center_size([0.75, -0.18, 0.30], [0.30, 0.40, 0.25])
}

/// Deterministic: no controller or seal-force noise, exact masses and frictions.
fn quiet() -> SimConfig {
    SimConfig {
        controller_position_sigma_m: 0.0,
        controller_angle_sigma_deg: 0.0,
        seal_force_noise: false,
        mass_jitter: 0.0,
        friction_range: [0.5, 0.5],
        ..SimConfig::default()
    }
}

fn settled(objects: Vec<SceneObject>, cfg: &SimConfig) -> SettledScene {
    let scene = Scene {
        seed: 0,
        bin: bin(),
        objects,
    };
    settle(&scene, cfg, 0).expect("a resting placement settles")
}

fn push_x(at: Vec3) -> GraspCommand {
    GraspCommand {
        point_m: PVec3::from_array(at.to_array()),
        approach: PVec3::X,
    }
}

#[test]
fn box_against_the_back_wall_pushed_at_its_centre_seals() {
    let cfg = quiet();
    let b = bin();
    let half = Vec3::new(0.04, 0.06, 0.04);
    let centre = Vec3::new(b.max.x - half.x - 0.001, -0.18, b.min.z + half.z);
    let s = settled(
        vec![SceneObject {
            id: 1,
            shape: Shape::Cuboid { half },
            rotation: Mat3::IDENTITY,
            position: centre,
            mass_kg: 0.4,
        }],
        &cfg,
    );
    let face = s.scene.objects[0].position - Vec3::X * half.x;
    let r = execute(&s, 1, &push_x(face), &cfg, 1, false);
    assert_eq!(r.outcome, Outcome::Success, "{r:?}");
    assert!(r.s_deform > 0.95, "flat face seals well: {r:?}");
    assert!(
        r.p_move < 0.02,
        "supported by the wall, it barely moves: {r:?}"
    );
    assert!(r.score > 0.98);
}

fn tall_cylinder(cfg: &SimConfig) -> (SettledScene, f32, f32) {
    let b = bin();
    let (radius, half_height) = (0.035f32, 0.0775f32);
    let centre = Vec3::new(b.min.x + 0.12, -0.18, b.min.z + half_height);
    let s = settled(
        vec![SceneObject {
            id: 1,
            shape: Shape::Cylinder {
                radius,
                half_height,
            },
            rotation: Mat3::IDENTITY,
            position: centre,
            mass_kg: 0.3,
        }],
        cfg,
    );
    (s, radius, half_height)
}

#[test]
fn tall_cylinder_pushed_near_its_top_topples() {
    let cfg = quiet();
    let (s, radius, hh) = tall_cylinder(&cfg);
    let c = s.scene.objects[0].position;
    let high = Vec3::new(c.x - radius, c.y, c.z + hh - 0.015);
    let r = execute(&s, 1, &push_x(high), &cfg, 1, false);
    assert_eq!(r.outcome, Outcome::Toppled, "{r:?}");
    assert_eq!(r.score, 0.0);
}

#[test]
fn tall_cylinder_pushed_low_does_not_topple_and_moves_less() {
    let cfg = quiet();
    let (s, radius, hh) = tall_cylinder(&cfg);
    let c = s.scene.objects[0].position;
    let high = Vec3::new(c.x - radius, c.y, c.z + hh - 0.015);
    let low = Vec3::new(c.x - radius, c.y, c.z - hh + 0.025);
    let r_high = execute(&s, 1, &push_x(high), &cfg, 1, false);
    let r_low = execute(&s, 1, &push_x(low), &cfg, 1, false);
    assert_ne!(r_low.outcome, Outcome::Toppled, "{r_low:?}");
    assert!(
        r_low.outcome == Outcome::Success || r_low.p_move < r_high.p_move,
        "low {r_low:?} vs high {r_high:?}"
    );
    assert!(r_low.score > r_high.score);
}
