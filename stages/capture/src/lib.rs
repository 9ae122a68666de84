//! Capture stage: where camera frames come from.
//!
//! - [`SyntheticSource`] (the embedded default): procedural bin scenes ([`scene`]), ray cast
//!   at start-up ("render ahead") and played in a loop at the camera rate, so rendering is not
//!   part of the measured path. Filling a frame is the copy a camera driver's DMA would do.
//! - [`ReplaySource`]: a recorded directory ([`recording`]), decoded ahead at start-up.
//! - External: a driver process publishes into the camera service itself (docs/contract.md);
//!   then no capture thread runs here and the crop stage validates what arrives.
//!
//! The camera pose of every frame is FK(q at exposure) * T_flange_camera (hand-eye).

pub mod recording;
pub mod scene;

use dynamo_pipeline::frames::{CameraFrame, MAX_PIXELS};
use dynamo_pipeline::runtime::Source;
use dynamo_pipeline::PipelineError;
use dynamo_reach::kinematics::{pose_from_xyz_rotvec, UrKinematics};
use dynamo_rt_config::Config;
use glam::{Mat3, Vec3};
use recording::{MetaOverrides, RecordedFrame, Recording};
use scene::{Bin, CameraModel, Noise, Scene};

/// Camera model for a joint state: intrinsics from `camera.*`, pose = FK(q) * hand-eye.
pub fn camera_model(cfg: &Config, joints_rad: &[f64; 6]) -> CameraModel {
    let c = &cfg.camera;
    let mut cam = CameraModel::with_hfov(c.width, c.height, c.hfov_deg);
    let kin = UrKinematics::new(cfg.robot.dh_params());
    let base_cam = kin.fk(joints_rad)
        * pose_from_xyz_rotvec(c.flange_camera_xyz_m, c.flange_camera_rotvec_rad);
    let r = base_cam.rotation.to_rotation_matrix();
    let m = r.matrix();
    cam.rotation = Mat3::from_cols(
        Vec3::new(m[(0, 0)] as f32, m[(1, 0)] as f32, m[(2, 0)] as f32),
        Vec3::new(m[(0, 1)] as f32, m[(1, 1)] as f32, m[(2, 1)] as f32),
        Vec3::new(m[(0, 2)] as f32, m[(1, 2)] as f32, m[(2, 2)] as f32),
    );
    let t = base_cam.translation.vector;
    cam.position = Vec3::new(t.x as f32, t.y as f32, t.z as f32);
    cam
}

/// The bin the synthetic scenes use (the same box the reach stage checks collisions with).
pub fn scene_bin(cfg: &Config) -> Bin {
    Bin::from_center_size(cfg.reach.bin_center_m, cfg.reach.bin_size_m)
}

/// A frame ready to copy into shared memory.
#[derive(Debug, Clone)]
pub struct PreparedFrame {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// fx, fy, cx, cy.
    pub intrinsics: [f32; 4],
    /// Metres per count.
    pub depth_unit_m: f32,
    /// Target id.
    pub target_id: u32,
    /// Joint state at exposure.
    pub joints_rad: [f64; 6],
    /// Depth counts.
    pub depth: Vec<u16>,
    /// Instance ids.
    pub mask: Vec<u8>,
}

impl PreparedFrame {
    /// Write into a (loaned) camera frame in place.
    pub fn write_into(&self, sequence: u64, capture_time_ns: u64, out: &mut CameraFrame) {
        let n = (self.width as usize * self.height as usize).min(MAX_PIXELS);
        out.sequence = sequence;
        out.capture_time_ns = capture_time_ns;
        out.joint_positions_rad = self.joints_rad;
        out.width = self.width;
        out.height = self.height;
        out.target_id = self.target_id;
        out.reserved = 0;
        [out.fx, out.fy, out.cx, out.cy] = self.intrinsics;
        out.depth_unit_m = self.depth_unit_m;
        out.reserved2 = 0;
        out.depth[..n].copy_from_slice(&self.depth[..n]);
        out.mask[..n].copy_from_slice(&self.mask[..n]);
    }

    /// From a recorded frame (depth converted to counts of its unit).
    pub fn from_recorded(f: &RecordedFrame) -> Self {
        let unit = if f.meta.depth_unit_m > 0.0 {
            f.meta.depth_unit_m
        } else {
            0.00025
        };
        Self {
            width: f.meta.width,
            height: f.meta.height,
            intrinsics: [f.meta.fx, f.meta.fy, f.meta.cx, f.meta.cy],
            depth_unit_m: unit,
            target_id: f.meta.target_id,
            joints_rad: f.meta.joint_positions_rad,
            depth: f.depth_counts(unit),
            mask: f.mask.clone(),
        }
    }
}

/// One synthetic scene with its rendering and target.
#[derive(Debug, Clone)]
pub struct SyntheticFrame {
    /// The scene.
    pub scene: Scene,
    /// The frame as the camera delivers it.
    pub frame: PreparedFrame,
}

/// What the capture stage sees of `scene` from the observation pose: the rendered frame
/// (noise seeded by `noise_seed`) with a target chosen among the objects showing at least
/// `width * height / 500` pixels, or `None` when no object is visible enough. The simulator
/// renders its settled scenes through this function, so datasets see what the pipeline sees.
pub fn observe_scene(cfg: &Config, scene: &Scene, noise_seed: u64) -> Option<PreparedFrame> {
    let c = &cfg.camera;
    let joints = c.observation_pose_rad;
    let cam = camera_model(cfg, &joints);
    let min_pixels = (c.width * c.height / 500).max(20);
    let noise = Noise {
        sigma_m: c.noise_sigma_m as f32,
        dropout: c.dropout as f32,
    };
    let rendered = scene::render(scene, &cam, noise, noise_seed);
    let target = scene::choose_target(scene, &rendered, min_pixels)?;
    Some(PreparedFrame {
        width: c.width as u32,
        height: c.height as u32,
        intrinsics: [cam.fx, cam.fy, cam.cx, cam.cy],
        depth_unit_m: c.depth_unit_m as f32,
        target_id: target as u32,
        joints_rad: joints,
        depth: rendered.depth_counts(c.depth_unit_m as f32),
        mask: rendered.mask,
    })
}

/// The noise seed of scene `seed`'s rendering.
pub fn noise_seed_of(seed: u64) -> u64 {
    seed ^ 0x006e_6f69_7365
}

/// A synthetic frame for `seed`: the scene generated from it as placed (no physics), seen
/// from the observation pose. Seeds whose scene shows no target move on by 2^32.
pub fn synthetic_frame(cfg: &Config, seed: u64) -> SyntheticFrame {
    let mut s = seed;
    loop {
        let scene = scene::generate_scene(s, scene_bin(cfg));
        if let Some(frame) = observe_scene(cfg, &scene, noise_seed_of(s)) {
            return SyntheticFrame { scene, frame };
        }
        s = s.wrapping_add(0x1_0000_0000);
    }
}

pub struct SyntheticSource {
    frames: Vec<PreparedFrame>,
}

impl SyntheticSource {
    /// Render `camera.scene_count` scenes (seeds `camera.seed + k`) at start-up.
    pub fn new(cfg: &Config) -> Self {
        let frames = (0..cfg.camera.scene_count as u64)
            .map(|k| synthetic_frame(cfg, cfg.camera.seed + k).frame)
            .collect();
        Self { frames }
    }

    /// From already prepared frames (tests, fault injection).
    pub fn from_frames(frames: Vec<PreparedFrame>) -> Self {
        assert!(!frames.is_empty(), "a source needs at least one frame");
        Self { frames }
    }
}

impl Source for SyntheticSource {
    fn produce(
        &mut self,
        sequence: u64,
        capture_time_ns: u64,
        out: &mut CameraFrame,
    ) -> Result<bool, PipelineError> {
        let f = &self.frames[(sequence % self.frames.len() as u64) as usize];
        f.write_into(sequence, capture_time_ns, out);
        Ok(true)
    }
}

/// A recording decoded ahead at start-up.
pub struct ReplaySource {
    frames: Vec<PreparedFrame>,
    looping: bool,
}

impl ReplaySource {
    /// Load every frame of a recording (fails at start-up on any bad file).
    pub fn open(
        dir: &std::path::Path,
        overrides: MetaOverrides,
        looping: bool,
    ) -> Result<Self, PipelineError> {
        let rec =
            Recording::open(dir, overrides).map_err(|e| PipelineError::Startup(e.to_string()))?;
        let mut frames = Vec::with_capacity(rec.len());
        for i in 0..rec.len() {
            let f = rec
                .load(i)
                .map_err(|e| PipelineError::Startup(e.to_string()))?;
            frames.push(PreparedFrame::from_recorded(&f));
        }
        Ok(Self { frames, looping })
    }

    /// Frames loaded.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// True if empty (never after `open`).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

impl Source for ReplaySource {
    fn produce(
        &mut self,
        sequence: u64,
        capture_time_ns: u64,
        out: &mut CameraFrame,
    ) -> Result<bool, PipelineError> {
        let n = self.frames.len() as u64;
        if !self.looping && sequence >= n {
            return Ok(false);
        }
        self.frames[(sequence % n) as usize].write_into(sequence, capture_time_ns, out);
        Ok(true)
    }
}
