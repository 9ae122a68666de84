//! One scene from seed to tensor: spawn, settle, observe, crop; and grasp commands from
//! tensor cells through the pipeline's own geometry.
//!
//! The observation is `dynamo_synthetic::observe_scene` of the settled scene (what the capture
//! stage would publish), the tensor is `dynamo_grasp::crop::crop` with the pipeline's crop config,
//! normals are `dynamo_grasp::normals`, and reachability is the reach stage's
//! `ReachPlanner::try_candidate` from the observation pose. One implementation of each.
//! Candidates and the reach stage work in the robot base frame; physics in the bin frame, so
//! a command goes camera -> base -> bin.

use crate::config::SimConfig;
use crate::grasp::{GraspCommand, Outcome, ReachRefusal};
use crate::world::spawn_scene;
use crate::world::{settle, SettledScene};
use dynamo_contract::{boxed_zeroed, CropTensor, DecisionStatus, GraspCandidate, GRID};
use dynamo_grasp::crop::crop;
use dynamo_grasp::crop::CountsDepth;
use dynamo_grasp::crop::CropScratch;
use dynamo_grasp::crop::ImageView;
use dynamo_grasp::normals::normal_at;
use dynamo_grasp::planner::{ArmState, ReachPlanner};
use dynamo_rt_config::Config;
use dynamo_synthetic::noise_seed_of;
use dynamo_synthetic::observe_scene;
use dynamo_synthetic::scene_bin;
use dynamo_synthetic::BinPlacement;
use dynamo_synthetic::PreparedFrame;
use nalgebra::{Isometry3, Point3, Vector3};
use rapier3d::glamx::Vec3;

/// Draws of one seed before it gives up (a draw fails when its scene does not settle, shows
/// no target, or its crop is empty).
pub const MAX_DRAWS: u64 = 16;

/// A settled, observed and cropped scene.
pub struct Episode {
    /// The seed asked for.
    pub seed: u64,
    /// The seed actually drawn (`seed + k << 40` after k rejected draws).
    pub scene_seed: u64,
    /// Rejected draws before this one, with why.
    pub rejected: Vec<String>,
    /// The scene at rest with its physical properties.
    pub settled: SettledScene,
    /// The camera frame (what the capture stage publishes).
    pub frame: PreparedFrame,
    /// The crop tensor (what the inference stage consumes).
    pub tensor: Box<CropTensor>,
    /// Camera pose in the base frame at exposure.
    pub camera: Isometry3<f64>,
    /// The bin frame in the base frame.
    pub bin: BinPlacement,
}

/// Why no episode came out of a seed.
#[derive(Debug, thiserror::Error)]
#[error("seed {seed}: no usable scene in {MAX_DRAWS} draws (last: {last})")]
pub struct EpisodeError {
    /// The seed.
    pub seed: u64,
    /// The last rejection.
    pub last: String,
}

/// The crop of a prepared frame with the pipeline's crop settings.
pub fn crop_frame(
    cfg: &Config,
    frame: &PreparedFrame,
    scratch: &mut CropScratch,
    out: &mut CropTensor,
) -> Result<(), dynamo_contract::RejectReason> {
    let view = ImageView {
        width: frame.width as usize,
        height: frame.height as usize,
        intrinsics: frame.intrinsics,
        depth: CountsDepth {
            counts: &frame.depth,
            unit_m: frame.depth_unit_m,
        },
        mask: &frame.mask,
        target_id: frame.target_id,
    };
    out.joint_positions_rad = frame.joints_rad;
    crop(&view, &cfg.crop, scratch, out)?;
    dynamo_grasp::crop::fill_colour(
        frame.colour.as_deref(),
        frame.width as usize,
        frame.height as usize,
        out,
    );
    Ok(())
}

/// Prepare the scene of `seed`.
pub fn prepare(
    cfg: &Config,
    sim: &SimConfig,
    planner: &ReachPlanner,
    scratch: &mut CropScratch,
    seed: u64,
) -> Result<Episode, EpisodeError> {
    let mut rejected = Vec::new();
    for k in 0..MAX_DRAWS {
        let s = seed.wrapping_add(k << 40);
        let scene = spawn_scene(s, scene_bin(cfg), sim);
        let settled = match settle(&scene, sim, s) {
            Ok(x) => x,
            Err(e) => {
                rejected.push(format!("draw {k}: {e}"));
                continue;
            }
        };
        let Some(frame) = observe_scene(cfg, &settled.scene, noise_seed_of(s)) else {
            rejected.push(format!("draw {k}: no target visible enough"));
            continue;
        };
        // The original redraws a scene in which any object shows fewer than 1000 pixels.
        let mut px = [0usize; 256];
        for (&m, &d) in frame.mask.iter().zip(&frame.depth) {
            if d > 0 {
                px[m as usize] += 1;
            }
        }
        if let Some(o) = settled
            .scene
            .objects
            .iter()
            .find(|o| px[o.id as usize] < sim.min_visible_px)
        {
            rejected.push(format!(
                "draw {k}: object {} ({}) shows {} px < {}",
                o.id, o.name, px[o.id as usize], sim.min_visible_px
            ));
            continue;
        }
        let mut tensor = boxed_zeroed::<CropTensor>();
        if let Err(r) = crop_frame(cfg, &frame, scratch, &mut tensor) {
            rejected.push(format!("draw {k}: crop rejected ({r:?})"));
            continue;
        }
        let camera = planner.camera_pose(&frame.joints_rad);
        return Ok(Episode {
            seed,
            scene_seed: s,
            rejected,
            settled,
            frame,
            tensor,
            camera,
            bin: BinPlacement::of(cfg),
        });
    }
    Err(EpisodeError {
        seed,
        last: rejected.pop().unwrap_or_default(),
    })
}

/// A grasp at a tensor cell: the pipeline's candidate (camera frame) and the command in the
/// base frame.
#[derive(Debug, Clone, Copy)]
pub struct CellGrasp {
    /// Grid cell (row * 256 + col).
    pub cell: usize,
    /// As the reach stage would receive it (camera frame).
    pub candidate: GraspCandidate,
    /// Bin-frame point and approach for the simulator.
    pub command: GraspCommand,
}

/// Camera-frame candidate -> bin-frame command (through the base frame).
pub fn command_of(ep: &Episode, c: &GraspCandidate) -> GraspCommand {
    let base = base_command_of(&ep.camera, c);
    let p = ep
        .bin
        .point_to_bin(glam::Vec3::from_array(base.point_m.to_array()));
    let v = ep
        .bin
        .dir_to_bin(glam::Vec3::from_array(base.approach.to_array()));
    GraspCommand {
        point_m: Vec3::from_array(p.to_array()),
        approach: Vec3::from_array(v.to_array()),
    }
}

/// Camera-frame candidate -> base-frame point and approach.
pub fn base_command_of(camera: &Isometry3<f64>, c: &GraspCandidate) -> GraspCommand {
    let p = camera
        * Point3::new(
            c.point_m[0] as f64,
            c.point_m[1] as f64,
            c.point_m[2] as f64,
        );
    let v = camera.rotation
        * Vector3::new(
            c.approach[0] as f64,
            c.approach[1] as f64,
            c.approach[2] as f64,
        );
    let v = v.normalize();
    GraspCommand {
        point_m: Vec3::new(p.x as f32, p.y as f32, p.z as f32),
        approach: Vec3::new(v.x as f32, v.y as f32, v.z as f32),
    }
}

/// The grasp at `cell` with approach minus the surface normal there (normals from the
/// configured radius), or `None` without a surface or normal.
pub fn grasp_at_cell(
    ep: &Episode,
    cell: usize,
    normal_radius_m: f32,
    seal_score: f32,
) -> Option<CellGrasp> {
    let t = &*ep.tensor;
    if t.valid[cell] == 0 {
        return None;
    }
    let (r, c) = (cell / GRID, cell % GRID);
    let n = normal_at(t, r, c, normal_radius_m)?;
    let (u, v) = t.grid_to_pixel.pixel(r as f32, c as f32);
    let candidate = GraspCandidate {
        pixel_u: u,
        pixel_v: v,
        cell_row: r as f32,
        cell_col: c as f32,
        point_m: t.point(cell),
        approach: [-n[0], -n[1], -n[2]],
        score: 1.0,
        seal_score,
        cluster_size: 1,
        reserved: 0,
    };
    Some(CellGrasp {
        cell,
        candidate,
        command: command_of(ep, &candidate),
    })
}

/// `Ok` when the reach stage would accept the candidate from the observation pose, else the
/// simulator outcome of its refusal and the reach stage's reason.
pub fn reachable(
    planner: &mut ReachPlanner,
    ep: &Episode,
    c: &GraspCandidate,
) -> Result<(), (Outcome, ReachRefusal)> {
    match planner.try_candidate(c, &ep.camera, &ArmState::at_rest(ep.frame.joints_rad)) {
        Ok(_) => Ok(()),
        Err(status) => {
            let contact = planner.last_contact();
            let refusal = ReachRefusal {
                status: status.name(),
                phase: planner.last_phase().name(),
                link: contact.map(|c| c.link.name()),
                wall: contact.map(|c| c.wall.name()),
            };
            let outcome = if status == DecisionStatus::Collision {
                Outcome::ArmCollision
            } else {
                Outcome::Unreachable
            };
            Err((outcome, refusal))
        }
    }
}
