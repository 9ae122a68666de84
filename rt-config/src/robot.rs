//! The arm: Universal Robots e-Series DH parameters by model name, and joint limits.
//!
//! DH values are UR's published nominal tables (the same as ROS `ur_description`). Real arms
//! carry factory-calibrated offsets of 1-15 mm; put the calibrated values into `[robot.dh]`.
//!
//! Acceleration and jerk: UR publishes no joint acceleration limits. The defaults are
//! 4 rad/s^2 (below the 5 rad/s^2 MoveIt configs use, leaving margin for a 16 kg payload)
//! and 20 rad/s^3 (full acceleration reached in 0.2 s, which keeps the approach smooth for the
//! suction cup and well inside what the controller tracks at 500 Hz).

use crate::{invalid, ConfigError};
use serde::{Deserialize, Serialize};

/// Joints of a UR arm.
pub const JOINT_COUNT: usize = 6;

/// Supported Universal Robots models.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum UrModel {
    /// UR3e, 500 mm reach.
    Ur3e,
    /// UR5e, 850 mm reach.
    Ur5e,
    /// UR10e, 1300 mm reach.
    Ur10e,
    /// UR16e, 900 mm reach, 16 kg: the thesis' arm.
    Ur16e,
    /// UR20, 1750 mm reach.
    Ur20,
    /// UR30, 1300 mm reach.
    Ur30,
}

impl UrModel {
    /// Parse a model name (`ur16e`, case-insensitive).
    pub fn from_name(name: &str) -> Option<Self> {
        match name.to_ascii_lowercase().as_str() {
            "ur3e" => Some(Self::Ur3e),
            "ur5e" => Some(Self::Ur5e),
            "ur10e" => Some(Self::Ur10e),
            "ur16e" => Some(Self::Ur16e),
            "ur20" => Some(Self::Ur20),
            "ur30" => Some(Self::Ur30),
            _ => None,
        }
    }

    /// Nominal DH parameters (UR's published table).
    pub fn dh(self) -> DhParams {
        let (d1, a2, a3, d4, d5, d6) = match self {
            Self::Ur3e => (0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921),
            Self::Ur5e => (0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996),
            Self::Ur10e => (0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655),
            Self::Ur16e => (0.1807, -0.4784, -0.36, 0.17415, 0.11985, 0.11655),
            Self::Ur20 => (0.2363, -0.862, -0.7287, 0.201, 0.1593, 0.1543),
            Self::Ur30 => (0.2363, -0.637, -0.5037, 0.201, 0.1593, 0.1543),
        };
        DhParams {
            d1,
            a2,
            a3,
            d4,
            d5,
            d6,
        }
    }

    /// Collision envelope radii of the links, metres: upper arm, forearm, wrist 1, 2, 3
    /// housings. From the UR16e's outer dimensions (shoulder and elbow joints ~150 mm, forearm
    /// tube ~120 mm, wrist joints ~90 mm across), scaled by reach for the other models.
    pub fn link_radii_m(self) -> [f64; 5] {
        let s = match self {
            Self::Ur3e => 0.6,
            Self::Ur5e => 0.8,
            Self::Ur10e | Self::Ur16e => 1.0,
            Self::Ur20 | Self::Ur30 => 1.3,
        };
        [0.075 * s, 0.06 * s, 0.046 * s, 0.046 * s, 0.046 * s]
    }

    /// Maximum joint speeds in deg/s from the data sheets (base, shoulder, elbow, wrists).
    pub fn max_speed_deg_s(self) -> [f64; 6] {
        match self {
            Self::Ur3e => [180.0, 180.0, 180.0, 360.0, 360.0, 360.0],
            Self::Ur5e => [180.0; 6],
            Self::Ur10e | Self::Ur16e => [120.0, 120.0, 180.0, 180.0, 180.0, 180.0],
            Self::Ur20 | Self::Ur30 => [120.0, 120.0, 150.0, 210.0, 210.0, 210.0],
        }
    }
}

/// The six non-zero DH parameters of a UR arm, metres (a1 = a4 = a5 = a6 = 0,
/// alpha = [pi/2, 0, 0, pi/2, -pi/2, 0]).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DhParams {
    /// Base to shoulder height.
    pub d1: f64,
    /// Upper-arm length (negative by UR's convention).
    pub a2: f64,
    /// Forearm length (negative by UR's convention).
    pub a3: f64,
    /// Wrist 1 offset.
    pub d4: f64,
    /// Wrist 2 offset.
    pub d5: f64,
    /// Wrist 3 to flange.
    pub d6: f64,
}

/// The arm's kinematics and limits.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Model name; fills `dh` and `max_speed_deg_s` unless those are given.
    pub model: UrModel,
    /// DH parameters; none = the model's nominal table.
    pub dh: Option<DhParams>,
    /// Lower joint position limits, degrees.
    pub min_position_deg: [f64; 6],
    /// Upper joint position limits, degrees.
    pub max_position_deg: [f64; 6],
    /// Joint speed limits, deg/s; none = the model's data sheet.
    pub max_speed_deg_s: Option<[f64; 6]>,
    /// Joint acceleration limits, rad/s^2.
    pub max_acceleration_rad_s2: [f64; 6],
    /// Joint jerk limits, rad/s^3.
    pub max_jerk_rad_s3: [f64; 6],
    /// Joint state (radians) used when no robot-state service is configured.
    pub home_pose_rad: [f64; 6],
    /// Take the current joint state from the `robot_state` service (a robot bridge or the
    /// emulator publishes it at 500 Hz); false = the arm rests at `home_pose_rad`.
    pub state_from_service: bool,
    /// With `state_from_service`: a joint state older than this (or none) is stale, and the
    /// decision says so (`robot_state_stale`) instead of planning from a guessed pose,
    /// milliseconds (25 control cycles at 500 Hz).
    pub max_state_age_ms: f64,
    /// Let the robot bridge execute grasp decisions on the arm (also needs `--execute` on the
    /// command line; off by default). See docs/robot.md.
    pub execute: bool,
    /// While executing: the arm farther than this from the last servo target (any joint)
    /// aborts the motion, rad.
    pub max_tracking_error_rad: f64,
    /// The suction gripper executing the grasp: `""` none (a motion then ends at the
    /// pre-grasp), `epick://HOST[:PORT]` a Robotiq EPick over Modbus RTU on a TCP byte stream
    /// (the UR tool connector's RS485 socket, port 54321 by default).
    pub gripper: String,
    /// The DYNAMO-GRASP push, with a gripper.
    pub push: PushConfig,
}

/// The DYNAMO-GRASP push (thesis ch. 3): from the pre-grasp along the approach v in force
/// mode, a constant force while the object moves under the cup, then a ramp until the
/// gripper reports the seal, then the retract out of the bin. Defaults follow the
/// simulator's controller (tools/sim: approach speed, push force, ramp, its limit).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PushConfig {
    /// The constant push force f_c while the object moves, N.
    pub contact_force_n: f64,
    /// Speed limit along v in force mode, m/s.
    pub speed_m_s: f64,
    /// Once the object stands still (slower than `still_speed_m_s` along v), the force
    /// rises at this rate, N/s...
    pub ramp_n_per_s: f64,
    /// ... up to this, N; a measured push force above it by 50 % aborts (excess force).
    pub max_force_n: f64,
    /// The object counts as still below this speed along v, m/s.
    pub still_speed_m_s: f64,
    /// No seal this long after the push began aborts it, s.
    pub timeout_s: f64,
    /// Travel past the decided grasp point that aborts the push (the object is not where it
    /// was seen, or slid away), m.
    pub max_overtravel_m: f64,
    /// Outside the push (approach, retract), a TCP force above this aborts the motion
    /// (unexpected contact), N.
    pub max_free_force_n: f64,
    /// Vacuum the gripper regulates to, kPa below atmosphere.
    pub vacuum_kpa: f64,
    /// An object counts as held above this vacuum, kPa.
    pub hold_vacuum_kpa: f64,
    /// A gripper status older than this is a gripper fault, ms.
    pub max_gripper_age_ms: f64,
    /// After the seal, the cup backs out along -v to the pre-grasp (the way it came) at
    /// most this fast, m/s.
    pub retract_speed_m_s: f64,
}

impl Default for PushConfig {
    fn default() -> Self {
        Self {
            contact_force_n: 3.0,
            speed_m_s: 0.15,
            ramp_n_per_s: 30.0,
            max_force_n: 30.0,
            still_speed_m_s: 0.005,
            timeout_s: 4.0,
            max_overtravel_m: 0.03,
            max_free_force_n: 25.0,
            vacuum_kpa: 60.0,
            hold_vacuum_kpa: 15.0,
            max_gripper_age_ms: 100.0,
            retract_speed_m_s: 0.1,
        }
    }
}

impl PushConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        let range = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v > lo && v <= hi {
                Ok(())
            } else {
                Err(invalid(
                    format!("robot.push.{name}"),
                    v,
                    format!("must be in ({lo}, {hi}]"),
                ))
            }
        };
        range("contact_force_n", self.contact_force_n, 0.0, 50.0)?;
        range("speed_m_s", self.speed_m_s, 0.0, 0.25)?;
        range("ramp_n_per_s", self.ramp_n_per_s, 0.0, 200.0)?;
        range("max_force_n", self.max_force_n, self.contact_force_n, 100.0)?;
        range("still_speed_m_s", self.still_speed_m_s, 0.0, 0.1)?;
        range("timeout_s", self.timeout_s, 0.0, 30.0)?;
        range("max_overtravel_m", self.max_overtravel_m, 0.0, 0.2)?;
        range("max_free_force_n", self.max_free_force_n, 0.0, 150.0)?;
        range("vacuum_kpa", self.vacuum_kpa, 0.0, 99.0)?;
        range(
            "hold_vacuum_kpa",
            self.hold_vacuum_kpa,
            0.0,
            self.vacuum_kpa,
        )?;
        range("max_gripper_age_ms", self.max_gripper_age_ms, 0.0, 5000.0)?;
        range("retract_speed_m_s", self.retract_speed_m_s, 0.0, 0.25)
    }
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            model: UrModel::Ur16e,
            dh: None,
            min_position_deg: [-360.0, -360.0, -180.0, -360.0, -360.0, -360.0],
            max_position_deg: [360.0, 360.0, 180.0, 360.0, 360.0, 360.0],
            max_speed_deg_s: None,
            max_acceleration_rad_s2: [4.0; 6],
            max_jerk_rad_s3: [20.0; 6],
            home_pose_rad: crate::cell::DYNAMO_GRASP_HOME_POSE_RAD,
            state_from_service: false,
            max_state_age_ms: 50.0,
            execute: false,
            max_tracking_error_rad: 0.05,
            gripper: String::new(),
            push: PushConfig::default(),
        }
    }
}

impl RobotConfig {
    /// Effective DH parameters.
    pub fn dh_params(&self) -> DhParams {
        self.dh.unwrap_or_else(|| self.model.dh())
    }

    /// Effective speed limits in rad/s.
    pub fn max_speed_rad_s(&self) -> [f64; 6] {
        self.max_speed_deg_s
            .unwrap_or_else(|| self.model.max_speed_deg_s())
            .map(f64::to_radians)
    }

    /// Joint position limits in radians, (min, max).
    pub fn position_limits_rad(&self) -> ([f64; 6], [f64; 6]) {
        (
            self.min_position_deg.map(f64::to_radians),
            self.max_position_deg.map(f64::to_radians),
        )
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        self.push.validate()?;
        if !(self.gripper.is_empty()
            || self.gripper.starts_with("epick://")
            || self.gripper == "epick-emulator")
        {
            return Err(invalid(
                "robot.gripper",
                &self.gripper,
                "must be \"\", epick://HOST[:PORT] or epick-emulator (dynamo hil)",
            ));
        }
        if !(self.max_state_age_ms > 0.0 && self.max_state_age_ms <= 10_000.0) {
            return Err(invalid(
                "robot.max_state_age_ms",
                self.max_state_age_ms,
                "must be in (0, 10000] ms",
            ));
        }
        if !(self.max_tracking_error_rad > 0.0 && self.max_tracking_error_rad <= 0.5) {
            return Err(invalid(
                "robot.max_tracking_error_rad",
                self.max_tracking_error_rad,
                "must be in (0, 0.5] rad",
            ));
        }
        let dh = self.dh_params();
        for (k, v) in [
            ("d1", dh.d1),
            ("a2", dh.a2),
            ("a3", dh.a3),
            ("d4", dh.d4),
            ("d5", dh.d5),
            ("d6", dh.d6),
        ] {
            if !v.is_finite() || v.abs() > 3.0 {
                return Err(invalid(
                    format!("robot.dh.{k}"),
                    v,
                    "must be finite, |v| <= 3 m",
                ));
            }
        }
        for j in 0..JOINT_COUNT {
            let (lo, hi) = (self.min_position_deg[j], self.max_position_deg[j]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi && lo >= -720.0 && hi <= 720.0) {
                return Err(invalid(
                    format!("robot.min_position_deg[{j}] / max_position_deg[{j}]"),
                    format!("{lo} / {hi}"),
                    "need finite -720 <= min < max <= 720",
                ));
            }
            let q = self.home_pose_rad[j];
            if !(q.is_finite() && q >= lo.to_radians() && q <= hi.to_radians()) {
                return Err(invalid(
                    format!("robot.home_pose_rad[{j}]"),
                    q,
                    "must be finite and within the joint limits",
                ));
            }
        }
        for (key, arr) in [
            ("robot.max_speed_deg_s", self.max_speed_rad_s()),
            (
                "robot.max_acceleration_rad_s2",
                self.max_acceleration_rad_s2,
            ),
            ("robot.max_jerk_rad_s3", self.max_jerk_rad_s3),
        ] {
            if let Some((j, v)) = arr
                .iter()
                .enumerate()
                .find(|(_, v)| !(v.is_finite() && **v > 0.0))
            {
                return Err(invalid(format!("{key}[{j}]"), v, "must be finite and > 0"));
            }
        }
        Ok(())
    }
}
