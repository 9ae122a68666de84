//! The robot cell: the shelf bin the arm picks from, the suction tool, and the built-in cell
//! presets.
//!
//! Everything is in the robot's base frame (the UR controller's `base`, the DH base frame).
//! The bin has its own frame, placed by [`CellConfig::bin_origin_m`] and
//! [`CellConfig::bin_rotvec_rad`]: x points into the bin from its opening, z points up
//! (against gravity), y completes a right-handed frame; the origin is the middle of the
//! opening's bottom edge. The interior is `[0, depth] x [-width/2, width/2] x [0, height]`.
//! Scenes, physics and the bin's collision walls live in that frame, so the same code serves
//! an upright arm in front of a table bin and the original's arm hanging in front of a pod.
//!
//! # The `dynamo-grasp` preset (the default)
//!
//! The cell of the original DYNAMO-GRASP simulator (public repository dynamo-grasp/dynamo-grasp,
//! read, not copied; numbers only). There the UR16e hangs upside down (its `base_link` at
//! world z 2.02 m, turned 180 deg about x), and the pod and cameras are given in `base_link`.
//! The DH base frame is `base_link_inertia`, which the URDF places at (-0.05, -0.05, 0.05) in
//! `base_link`, turned 180 deg about z, so a `base_link` point (x, y, z) is
//! (-(x + 0.05), -(y + 0.05), z - 0.05) here:
//! - the bin is the "3F" bin of `configs/pod_collision_primitives.yml`: vertical slices (1 mm)
//!   at `base_link` y 0.0574 and 0.2859, shelf plates at z 0.5334 and 0.7556 (z points down in
//!   the world), the slices' front edge at x 0.5914 and the back plane's front face at
//!   x 0.7404. Interior: 0.149 m deep, 0.2275 m wide, 0.2212 m tall;
//! - the "back cam" (70 deg horizontal field of view, 1280x786, fx = 914.0148 px) is fixed to
//!   `base_link` at (-0.48, 0.05, 0.60), looking along `base_link` +x with image down = world
//!   down; the saved images are its rows 180..660, cols 410..1050, so the 640x480 frames have
//!   their principal point at (230, 213). The depth of the bin back in those frames is 1.2203
//!   m and of the pod front 1.0714 m, as in the shared sample frames;
//! - the arm starts every grasp from one of two recorded pick poses; the second, which points
//!   the tool straight into the bin, is the home pose here.

use crate::{invalid, ConfigError};
use serde::{Deserialize, Serialize};

/// A built-in cell: a named set of defaults for `[cell]`, `[tool]`, `[camera]` and the arm's
/// home pose. Keys given in a file or with `--set` override the preset's.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum CellPreset {
    /// The original DYNAMO-GRASP simulator cell (see the module docs).
    DynamoGrasp,
}

impl CellPreset {
    /// Every preset.
    pub const ALL: [CellPreset; 1] = [CellPreset::DynamoGrasp];

    /// Its name in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            CellPreset::DynamoGrasp => "dynamo-grasp",
        }
    }

    /// Parse a preset name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }
}

/// The pod bin in the robot base frame (see the module docs for the bin frame).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CellConfig {
    /// The built-in cell the defaults come from.
    pub preset: CellPreset,
    /// Bin frame origin in the base frame (middle of the opening's bottom edge), metres.
    pub bin_origin_m: [f64; 3],
    /// Bin frame orientation in the base frame, rotation vector, radians (x into the bin, z up).
    pub bin_rotvec_rad: [f64; 3],
    /// Bin interior: depth (along bin x), width (y), height (z), metres.
    pub bin_size_m: [f64; 3],
    /// How far the pod's solid face reaches beyond the bin's walls, metres. The arm must enter
    /// through the bin's own opening; the neighbouring bins count as solid.
    pub pod_margin_m: f64,
}

/// The original cell's bin frame origin in the DH base frame (see the module docs).
pub const DYNAMO_GRASP_BIN_ORIGIN_M: [f64; 3] = [-0.6414, -0.22165, 0.7051];
/// The original cell's bin orientation: bin x = base -x, bin z (up) = base -z.
pub const DYNAMO_GRASP_BIN_ROTVEC_RAD: [f64; 3] = [0.0, std::f64::consts::PI, 0.0];
/// The original cell's bin interior: depth, width, height, metres.
pub const DYNAMO_GRASP_BIN_SIZE_M: [f64; 3] = [0.149, 0.2275, 0.2212];
/// The original's back camera in the DH base frame, metres.
pub const DYNAMO_GRASP_CAMERA_XYZ_M: [f64; 3] = [0.43, -0.10, 0.55];
/// The back camera's optical frame in the DH base frame: optical axis = base -x, image right
/// = base -y, image down = base +z (world down). Rotation vector, radians.
pub const DYNAMO_GRASP_CAMERA_ROTVEC_RAD: [f64; 3] = [
    1.209_199_576_156_145,
    -1.209_199_576_156_145,
    -1.209_199_576_156_145,
];
/// The saved 640x480 images' intrinsics: fx, fy, cx, cy in pixels.
pub const DYNAMO_GRASP_INTRINSICS_PX: [f64; 4] = [914.0148, 914.0148, 230.0, 213.0];
/// The original's second pick pose (tool straight into the bin), radians.
pub const DYNAMO_GRASP_HOME_POSE_RAD: [f64; 6] = [0.4511, -1.9977, 1.3855, 0.5800, 2.0622, 2.3844];

impl Default for CellConfig {
    fn default() -> Self {
        Self {
            preset: CellPreset::DynamoGrasp,
            bin_origin_m: DYNAMO_GRASP_BIN_ORIGIN_M,
            bin_rotvec_rad: DYNAMO_GRASP_BIN_ROTVEC_RAD,
            bin_size_m: DYNAMO_GRASP_BIN_SIZE_M,
            pod_margin_m: 0.5,
        }
    }
}

/// The suction tool as the original's collision chain, each part a cylinder on the flange's
/// z axis from `*_from_m` to `*_to_m` (distances from the flange). The Robotiq EPick with the
/// original's rod and 40 mm cup: a fat body close to the flange, a slim rod, the cup. The TCP
/// is the centre of the cup's face, `cup_to_m` out.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ToolConfig {
    /// EPick body radius, metres.
    pub body_radius_m: f64,
    /// EPick body start, metres from the flange.
    pub body_from_m: f64,
    /// EPick body end, metres from the flange.
    pub body_to_m: f64,
    /// Rod radius, metres.
    pub rod_radius_m: f64,
    /// Rod start, metres from the flange.
    pub rod_from_m: f64,
    /// Rod end, metres from the flange.
    pub rod_to_m: f64,
    /// Suction cup radius, metres (also the seal model's rim radius).
    pub cup_radius_m: f64,
    /// Cup start, metres from the flange.
    pub cup_from_m: f64,
    /// Cup face (the TCP), metres from the flange.
    pub cup_to_m: f64,
    /// Height of the cup's compliant lip, metres: normalises S_deform (0.023 in the original).
    pub cup_height_m: f64,
}

impl Default for ToolConfig {
    fn default() -> Self {
        Self {
            body_radius_m: 0.0385,
            body_from_m: 0.015,
            body_to_m: 0.115,
            rod_radius_m: 0.0065,
            rod_from_m: 0.091,
            rod_to_m: 0.169,
            cup_radius_m: 0.020,
            cup_from_m: 0.178,
            cup_to_m: 0.188,
            cup_height_m: 0.023,
        }
    }
}

impl ToolConfig {
    /// Flange -> TCP distance along the flange z axis, metres.
    pub fn tcp_m(&self) -> f64 {
        self.cup_to_m
    }

    /// The three parts as (name, radius, from, to).
    pub fn parts(&self) -> [(&'static str, f64, f64, f64); 3] {
        [
            (
                "tool.body",
                self.body_radius_m,
                self.body_from_m,
                self.body_to_m,
            ),
            (
                "tool.rod",
                self.rod_radius_m,
                self.rod_from_m,
                self.rod_to_m,
            ),
            (
                "tool.cup",
                self.cup_radius_m,
                self.cup_from_m,
                self.cup_to_m,
            ),
        ]
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        for (key, r, from, to) in self.parts() {
            if !(r.is_finite() && r > 0.0 && r < 0.2) {
                return Err(invalid(
                    format!("{key}_radius_m"),
                    r,
                    "must be in (0, 0.2) metres",
                ));
            }
            if !(from.is_finite() && to.is_finite() && 0.0 <= from && from < to && to < 1.0) {
                return Err(invalid(
                    format!("{key}_from_m / {key}_to_m"),
                    format!("{from} / {to}"),
                    "need 0 <= from < to < 1 metre",
                ));
            }
        }
        if self.rod_to_m > self.cup_from_m + 1e-9 || self.body_to_m > self.cup_from_m + 1e-9 {
            return Err(invalid(
                "tool.cup_from_m",
                self.cup_from_m,
                "the cup must be the outermost part (body_to_m and rod_to_m <= cup_from_m)",
            ));
        }
        if !(self.cup_height_m > 0.0 && self.cup_height_m < 0.5) {
            return Err(invalid(
                "tool.cup_height_m",
                self.cup_height_m,
                "must be in (0, 0.5) metres",
            ));
        }
        Ok(())
    }
}

impl CellConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        crate::finite3("cell.bin_origin_m", &self.bin_origin_m)?;
        crate::finite3("cell.bin_rotvec_rad", &self.bin_rotvec_rad)?;
        for (axis, v) in ["depth", "width", "height"].iter().zip(self.bin_size_m) {
            if !(v > 0.02 && v < 3.0) {
                return Err(invalid(
                    format!("cell.bin_size_m ({axis})"),
                    v,
                    "must be in (0.02, 3) metres",
                ));
            }
        }
        if !(self.pod_margin_m > 0.0 && self.pod_margin_m <= 5.0) {
            return Err(invalid(
                "cell.pod_margin_m",
                self.pod_margin_m,
                "must be in (0, 5] metres",
            ));
        }
        Ok(())
    }
}
