//! The DYNAMO-GRASP suction-picking simulator on rapier3d (thesis chapter 3.5).
//!
//! Read top to bottom: [`config`] (every parameter), [`world`] (a bin scene as physics,
//! settled), [`grasp`] (one attempt: approach sweep, push, force ramp, seal), [`episode`]
//! (seed -> settled, observed, cropped scene through the pipeline's own code), [`label`]
//! (candidates and labels of one scene), [`dataset`] (sharded generation and merge),
//! [`eval`] (the thesis' Table 3.4 protocol), [`raster`] and [`show`] (pictures).

pub mod config;
pub mod dataset;
pub mod episode;
pub mod eval;
pub mod grasp;
pub mod label;
pub mod raster;
pub mod show;
pub mod world;
