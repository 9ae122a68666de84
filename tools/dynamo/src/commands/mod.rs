//! One module per command group; each holds its clap arguments and its command function.

pub mod bench;
pub mod bench_pipeline;
pub mod camera;
pub mod config;
pub mod doctor;
pub mod frames;
pub mod hil;
pub mod kinematics;
pub mod model;
pub mod pick_dataset;
pub mod report;
pub mod robot;
pub mod run;
pub mod sim;
pub mod top;
pub mod vlm;
