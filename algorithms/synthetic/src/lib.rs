//! Synthetic camera frames: procedural bin scenes ([`scene`]) seen from the configured
//! camera, exactly as the capture stage and the simulator observe them.
//!
//! The camera pose of a frame is fixed (`camera.mount = "base"`, the original's back camera)
//! or FK(q at exposure) * T_flange_camera (`"wrist"`, hand-eye). Scenes live in the bin frame
//! ([`BinPlacement`]); the camera is moved into it to render. With `camera.colour = true` the
//! frame also carries an aligned RGB8 image ([`colour`]).

pub mod colour;
pub mod scene;

use dynamo_contract::{CameraFrame, CameraFrameBuf, PlaneLayout, COLOUR_NONE, COLOUR_RGB8};
use dynamo_geometry::kinematics::UrKinematics;
use dynamo_io::recording::{FrameMeta, RecordedFrame};
use dynamo_rt_config::Config;
use glam::{Mat3, Vec3};
use scene::{Bin, CameraModel, Noise, Scene};

fn mat3_of(r: &nalgebra::Rotation3<f64>) -> Mat3 {
    let m = r.matrix();
    Mat3::from_cols(
        Vec3::new(m[(0, 0)] as f32, m[(1, 0)] as f32, m[(2, 0)] as f32),
        Vec3::new(m[(0, 1)] as f32, m[(1, 1)] as f32, m[(2, 1)] as f32),
        Vec3::new(m[(0, 2)] as f32, m[(1, 2)] as f32, m[(2, 2)] as f32),
    )
}

/// The camera optical frame in the robot base frame for a joint state.
pub fn camera_pose_base(cfg: &Config, joints_rad: &[f64; 6]) -> nalgebra::Isometry3<f64> {
    dynamo_geometry::cell::camera_pose(
        &cfg.camera,
        &UrKinematics::new(cfg.robot.dh_params()),
        joints_rad,
    )
}

/// Camera model for a joint state in the robot base frame: intrinsics from `camera.*`, pose
/// from the mount.
pub fn camera_model(cfg: &Config, joints_rad: &[f64; 6]) -> CameraModel {
    let c = &cfg.camera;
    let [fx, fy, cx, cy] = c.intrinsics();
    let base_cam = camera_pose_base(cfg, joints_rad);
    let t = base_cam.translation.vector;
    CameraModel {
        width: c.width,
        height: c.height,
        fx: fx as f32,
        fy: fy as f32,
        cx: cx as f32,
        cy: cy as f32,
        rotation: mat3_of(&base_cam.rotation.to_rotation_matrix()),
        position: Vec3::new(t.x as f32, t.y as f32, t.z as f32),
    }
}

/// Where the bin frame sits in the robot base frame (`cell.bin_origin_m`, `bin_rotvec_rad`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BinPlacement {
    /// Bin frame -> base frame rotation.
    pub rotation: Mat3,
    /// Bin frame origin in the base frame, metres.
    pub origin: Vec3,
}

impl BinPlacement {
    /// From the cell configuration.
    pub fn of(cfg: &Config) -> Self {
        let pose = dynamo_geometry::cell::bin_pose(cfg);
        let t = pose.translation.vector;
        Self {
            rotation: mat3_of(&pose.rotation.to_rotation_matrix()),
            origin: Vec3::new(t.x as f32, t.y as f32, t.z as f32),
        }
    }

    /// A bin-frame point in the base frame.
    pub fn point_to_base(&self, p: Vec3) -> Vec3 {
        self.rotation * p + self.origin
    }

    /// A base-frame point in the bin frame.
    pub fn point_to_bin(&self, p: Vec3) -> Vec3 {
        self.rotation.transpose() * (p - self.origin)
    }

    /// A bin-frame direction in the base frame.
    pub fn dir_to_base(&self, v: Vec3) -> Vec3 {
        self.rotation * v
    }

    /// A base-frame direction in the bin frame.
    pub fn dir_to_bin(&self, v: Vec3) -> Vec3 {
        self.rotation.transpose() * v
    }

    /// A base-frame camera model moved into the bin frame.
    pub fn camera_to_bin(&self, cam: &CameraModel) -> CameraModel {
        CameraModel {
            rotation: self.rotation.transpose() * cam.rotation,
            position: self.point_to_bin(cam.position),
            ..*cam
        }
    }
}

/// The bin interior the scenes use, in the bin frame.
pub fn scene_bin(cfg: &Config) -> Bin {
    Bin::from_size(cfg.cell.bin_size_m)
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
    /// Aligned RGB8 colour, 3 bytes a pixel, when the source has it.
    pub colour: Option<Vec<u8>>,
}

impl PreparedFrame {
    /// Write into a (loaned) camera frame in place. A frame the sample cannot hold gets its
    /// meta data only, so that it is rejected as `frame_too_large` downstream (never a
    /// truncated image); sources check their frames against the capacity at start-up.
    pub fn write_into(&self, sequence: u64, capture_time_ns: u64, out: &mut CameraFrame) {
        let m = out.meta_mut();
        m.sequence = sequence;
        m.capture_time_ns = capture_time_ns;
        m.joint_positions_rad = self.joints_rad;
        m.width = self.width;
        m.height = self.height;
        m.target_id = self.target_id;
        m.colour_format = if self.colour.is_some() {
            COLOUR_RGB8
        } else {
            COLOUR_NONE
        };
        [m.fx, m.fy, m.cx, m.cy] = self.intrinsics;
        m.depth_unit_m = self.depth_unit_m;
        m.reserved = 0;
        if out.required_words() > out.words().len() {
            return;
        }
        out.depth_pixels_mut().copy_from_slice(&self.depth);
        out.mask_pixels_mut().copy_from_slice(&self.mask);
        if let (Some(src), Some(dst)) = (&self.colour, out.colour_pixels_mut()) {
            dst.copy_from_slice(src);
        }
    }

    /// Words of a camera sample that holds this frame.
    pub fn required_words(&self) -> usize {
        PlaneLayout::of(self.width, self.height).words(self.colour.is_some())
    }

    /// This frame in a heap buffer of its own size (tools, tests, offline decisions).
    pub fn to_frame_buf(&self, sequence: u64, capture_time_ns: u64) -> CameraFrameBuf {
        let mut buf = CameraFrameBuf::for_size(self.width, self.height, self.colour.is_some());
        self.write_into(sequence, capture_time_ns, &mut buf);
        buf
    }

    /// Its meta data in the recording format (file names left for `write_frame` to set).
    pub fn frame_meta(&self) -> FrameMeta {
        let [fx, fy, cx, cy] = self.intrinsics;
        FrameMeta {
            width: self.width,
            height: self.height,
            fx,
            fy,
            cx,
            cy,
            depth_unit_m: self.depth_unit_m,
            target_id: self.target_id,
            joint_positions_rad: self.joints_rad,
            capture_time_ns: 0,
            depth: String::new(),
            mask: String::new(),
            colour: None,
        }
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
            colour: f.colour.clone(),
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
/// With `camera.colour`, the colour image of the scene's [`colour::Look`] comes along.
pub fn observe_scene(cfg: &Config, scene: &Scene, noise_seed: u64) -> Option<PreparedFrame> {
    let c = &cfg.camera;
    let joints = c.observation_pose_rad;
    let cam_base = camera_model(cfg, &joints);
    let cam = BinPlacement::of(cfg).camera_to_bin(&cam_base);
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
        colour: c.colour.then(|| {
            colour::render_colour(scene, &cam, &colour::look_of(scene, scene.seed), noise_seed)
        }),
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
