//! The Robotiq EPick vacuum gripper over Modbus RTU.
//!
//! On a UR e-Series arm the EPick hangs on the tool connector's RS485 lines; UR's RS485
//! URCap (or the ROS driver's `use_tool_communication`) exposes them as a raw byte stream on
//! TCP port 54321 of the controller. Any RS485-to-Ethernet gateway (or `socat` in front of a
//! USB adapter) does the same for a gripper wired to the PC. Over that stream travel plain
//! Modbus RTU frames: slave 9, function 16 to the action registers at 0x03E8, function 4
//! from the status registers at 0x07D0 (Robotiq's EPick manual, section 4).
//!
//! - [`rtu`]: the frames and their CRC (only what the EPick uses: functions 4 and 16 and
//!   exception answers);
//! - [`registers`]: the request and status registers as plain structs;
//! - [`client`]: activate, grip, release, read the status, with deadlines;
//! - [`emulator`]: a gripper on a TCP port with a vacuum model, for tests and HIL.

pub mod client;
pub mod emulator;
pub mod registers;
pub mod rtu;

pub use client::{EpickClient, EpickError};
pub use registers::{Actuator, EpickRequest, EpickStatus, Fault, ObjectDetection};
