//! The EPick's registers (Robotiq EPick manual, section 4.4-4.5), as plain structs.
//!
//! Pressures are absolute, kPa, as the gripper speaks them: atmosphere is 100 kPa, so a
//! request of 40 asks for 60 kPa of vacuum; below 100 is a grip, 100 a passive release,
//! above 100 an active release (blow-off).
//!
//! Action request, three registers from [`ACTION_ADDRESS`] (bytes, high first):
//! `[action, reserved, reserved, rPR, rSP, rFR]` with action = rACT (bit 0), rMOD (bits 1-2:
//! 0 automatic, 1 advanced), rGTO (bit 3: regulate), rATR (bit 4: automatic release); rPR the
//! requested pressure, rSP the grip timeout in 100 ms, rFR the pressure below which an object
//! counts as held.
//!
//! Status, three registers from [`STATUS_ADDRESS`]: `[status, gVAS, gFLT, gPR, gPO,
//! reserved]` with status = gACT (bit 0), gMOD (bits 1-2), gGTO (bit 3), gSTA (bits 4-5: 3
//! operational), gOBJ (bits 6-7); gVAS the actuator, gFLT the fault, gPR the echoed request,
//! gPO the measured pressure.

use serde::Serialize;

/// The EPick's default Modbus slave address.
pub const SLAVE: u8 = 9;
/// First action-request register (written with function 16).
pub const ACTION_ADDRESS: u16 = 0x03E8;
/// First status register (read with function 4).
pub const STATUS_ADDRESS: u16 = 0x07D0;
/// Registers in the request and in the status block this module uses.
pub const REGISTERS: usize = 3;
/// Atmospheric pressure on the gripper's scale, kPa.
pub const ATMOSPHERE_KPA: u8 = 100;

/// gMOD / rMOD.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Mode {
    /// The gripper picks its own vacuum level and timeout.
    Automatic,
    /// rPR, rSP and rFR apply.
    Advanced,
}

/// The action request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct EpickRequest {
    /// rACT: 1 activates; 0 resets (and clears a fault).
    pub activate: bool,
    /// rMOD.
    pub mode: Mode,
    /// rGTO: follow the pressure request (0: the vacuum generator stops).
    pub regulate: bool,
    /// rATR: automatic release (an emergency release; the gripper then needs a reset).
    pub automatic_release: bool,
    /// rPR: requested pressure, absolute kPa (below 100: grip).
    pub pressure_request_kpa: u8,
    /// rSP: grip timeout, units of 100 ms (0-255: up to 25.5 s).
    pub timeout_100ms: u8,
    /// rFR: an object is held below this pressure, absolute kPa.
    pub min_pressure_kpa: u8,
}

impl EpickRequest {
    /// All zero: not activated (the reset that clears a fault).
    pub const RESET: Self = Self {
        activate: false,
        mode: Mode::Automatic,
        regulate: false,
        automatic_release: false,
        pressure_request_kpa: 0,
        timeout_100ms: 0,
        min_pressure_kpa: 0,
    };

    /// Activated, advanced mode, nothing requested (the vacuum generator off, atmosphere).
    pub fn idle() -> Self {
        Self {
            activate: true,
            mode: Mode::Advanced,
            pressure_request_kpa: ATMOSPHERE_KPA,
            min_pressure_kpa: ATMOSPHERE_KPA,
            ..Self::RESET
        }
    }

    /// Grip: regulate toward `max_vacuum_kpa` of vacuum; an object is held once the vacuum
    /// exceeds `min_vacuum_kpa`; no object within `timeout_s` is reported as none.
    pub fn grip(max_vacuum_kpa: f64, min_vacuum_kpa: f64, timeout_s: f64) -> Self {
        let absolute = |v: f64| (ATMOSPHERE_KPA as f64 - v).round().clamp(0.0, 99.0) as u8;
        Self {
            regulate: true,
            pressure_request_kpa: absolute(max_vacuum_kpa),
            min_pressure_kpa: absolute(min_vacuum_kpa),
            timeout_100ms: (timeout_s * 10.0).round().clamp(0.0, 255.0) as u8,
            ..Self::idle()
        }
    }

    /// Passive release: the valve opens to atmosphere.
    pub fn release() -> Self {
        Self {
            regulate: true,
            ..Self::idle()
        }
    }

    /// The three registers.
    pub fn to_registers(&self) -> [u16; REGISTERS] {
        let action = self.activate as u16
            | (matches!(self.mode, Mode::Advanced) as u16) << 1
            | (self.regulate as u16) << 3
            | (self.automatic_release as u16) << 4;
        [
            action << 8,
            self.pressure_request_kpa as u16,
            (self.timeout_100ms as u16) << 8 | self.min_pressure_kpa as u16,
        ]
    }

    /// From the three registers (the emulator's side).
    pub fn from_registers(r: &[u16; REGISTERS]) -> Self {
        let action = (r[0] >> 8) as u8;
        Self {
            activate: action & 1 != 0,
            mode: if (action >> 1) & 3 == 1 {
                Mode::Advanced
            } else {
                Mode::Automatic
            },
            regulate: action & 8 != 0,
            automatic_release: action & 16 != 0,
            pressure_request_kpa: (r[1] & 0xFF) as u8,
            timeout_100ms: (r[2] >> 8) as u8,
            min_pressure_kpa: (r[2] & 0xFF) as u8,
        }
    }
}

/// gOBJ: what the gripper knows of an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum ObjectDetection {
    /// 0: regulating toward the request; nothing known yet.
    Regulating,
    /// 1: object detected, the minimum vacuum (rFR) reached.
    DetectedAtMinVacuum,
    /// 2: object detected, the requested vacuum (rPR) reached.
    DetectedAtMaxVacuum,
    /// 3: no object: lost, dropped, or the grip timed out.
    NoObject,
}

impl ObjectDetection {
    fn from_bits(b: u8) -> Self {
        match b & 3 {
            0 => Self::Regulating,
            1 => Self::DetectedAtMinVacuum,
            2 => Self::DetectedAtMaxVacuum,
            _ => Self::NoObject,
        }
    }

    fn bits(self) -> u8 {
        match self {
            Self::Regulating => 0,
            Self::DetectedAtMinVacuum => 1,
            Self::DetectedAtMaxVacuum => 2,
            Self::NoObject => 3,
        }
    }

    /// Whether an object is held (a seal).
    pub fn holds(self) -> bool {
        matches!(self, Self::DetectedAtMinVacuum | Self::DetectedAtMaxVacuum)
    }
}

/// gVAS: the vacuum actuator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Actuator {
    /// 0: standby.
    Standby,
    /// 1: gripping.
    Gripping,
    /// 2: passive release.
    PassiveReleasing,
    /// 3: active release.
    ActiveReleasing,
}

/// gFLT: the fault register (0: none). Codes 5-7 are minor (the request was not acted on);
/// 8 and above are major and need a reset (rACT 0 then 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Fault(pub u8);

impl Fault {
    /// Whether a fault is present.
    pub fn is_fault(self) -> bool {
        self.0 != 0 && self.0 != 0x0F
    }

    /// The manual's name for the code.
    pub fn name(self) -> &'static str {
        match self.0 {
            0x00 => "none",
            0x03 => "porous_material_detected",
            0x05 => "action_delayed",
            0x06 => "grip_timeout",
            0x07 => "activation_bit_not_set",
            0x08 => "maximum_temperature_exceeded",
            0x09 => "no_communication_for_1s",
            0x0A => "under_minimum_voltage",
            0x0B => "automatic_release_in_progress",
            0x0C => "internal_fault",
            0x0F => "automatic_release_completed",
            _ => "unknown_fault",
        }
    }
}

/// The status registers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct EpickStatus {
    /// gACT: the activation request echoed.
    pub activated: bool,
    /// gMOD.
    pub mode: Mode,
    /// gGTO: regulating.
    pub regulating: bool,
    /// gSTA: 0 not activated, 3 operational.
    pub activation_status: u8,
    /// gOBJ.
    pub object: ObjectDetection,
    /// gVAS.
    pub actuator: Actuator,
    /// gFLT.
    pub fault: Fault,
    /// gPR: the pressure request echoed, absolute kPa.
    pub pressure_request_kpa: u8,
    /// gPO: the measured pressure, absolute kPa.
    pub pressure_kpa: u8,
}

impl EpickStatus {
    /// Activated and ready (gSTA 3).
    pub fn is_operational(&self) -> bool {
        self.activated && self.activation_status == 3
    }

    /// The measured vacuum below atmosphere, kPa.
    pub fn vacuum_kpa(&self) -> f64 {
        ATMOSPHERE_KPA as f64 - self.pressure_kpa as f64
    }

    /// From the three registers.
    pub fn from_registers(r: &[u16; REGISTERS]) -> Self {
        let status = (r[0] >> 8) as u8;
        Self {
            activated: status & 1 != 0,
            mode: if (status >> 1) & 3 == 1 {
                Mode::Advanced
            } else {
                Mode::Automatic
            },
            regulating: status & 8 != 0,
            activation_status: (status >> 4) & 3,
            object: ObjectDetection::from_bits(status >> 6),
            actuator: match r[0] & 3 {
                0 => Actuator::Standby,
                1 => Actuator::Gripping,
                2 => Actuator::PassiveReleasing,
                _ => Actuator::ActiveReleasing,
            },
            fault: Fault((r[1] >> 8) as u8 & 0x0F),
            pressure_request_kpa: (r[1] & 0xFF) as u8,
            pressure_kpa: (r[2] >> 8) as u8,
        }
    }

    /// The three registers (the emulator's side).
    pub fn to_registers(&self) -> [u16; REGISTERS] {
        let status = self.activated as u8
            | (matches!(self.mode, Mode::Advanced) as u8) << 1
            | (self.regulating as u8) << 3
            | (self.activation_status & 3) << 4
            | self.object.bits() << 6;
        let actuator = match self.actuator {
            Actuator::Standby => 0,
            Actuator::Gripping => 1,
            Actuator::PassiveReleasing => 2,
            Actuator::ActiveReleasing => 3,
        };
        [
            (status as u16) << 8 | actuator,
            (self.fault.0 as u16) << 8 | self.pressure_request_kpa as u16,
            (self.pressure_kpa as u16) << 8,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_and_status_round_trip_and_match_the_manual() {
        // Activation as in the manual's example: action byte 0x01 -> register 0x0100.
        let act = EpickRequest {
            activate: true,
            ..EpickRequest::RESET
        };
        assert_eq!(act.to_registers(), [0x0100, 0, 0]);
        let g = EpickRequest::grip(60.0, 10.0, 2.0);
        assert_eq!(g.to_registers(), [0x0B00, 40, 20 << 8 | 90]);
        assert_eq!(EpickRequest::from_registers(&g.to_registers()), g);
        // Operational (gSTA 3), advanced, regulating, object at max vacuum, gripping.
        let r = [0xBB01, 0x0028, 0x2900];
        let s = EpickStatus::from_registers(&r);
        assert!(s.is_operational());
        assert_eq!(s.object, ObjectDetection::DetectedAtMaxVacuum);
        assert_eq!(s.actuator, Actuator::Gripping);
        assert_eq!((s.pressure_request_kpa, s.pressure_kpa), (40, 41));
        assert_eq!(s.vacuum_kpa(), 59.0);
        assert_eq!(s.to_registers(), r);
        assert_eq!(Fault(6).name(), "grip_timeout");
    }
}
