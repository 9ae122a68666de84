//! The grasp-decision algorithms of DYNAMO-GRASP, free of any transport or stage runtime:
//! they read and write the plain frame types of [`dynamo_contract`] and nothing else.
//!
//! In decision order:
//! - [`crop`]: depth image -> the model's 4x256x256 tensor ([`normals`]: surface normals on
//!   the tensor);
//! - [`scorer`]: tensor -> affordance map (centroid, [`seal`] for the DexNet 3.0 stand-in,
//!   [`onnx`] for the learned model);
//! - [`selection`] ([`dbscan`]) and [`candidates`]: map -> ranked grasp candidates (p, v;
//!   [`approach`]: v turned by GRASP-OPT's roll and pitch maps);
//! - [`planner`]: candidates -> the first one the UR arm can execute, with its motion;
//! - [`decider`]: the four steps as one, for the stages, the tools and the simulator.

pub mod approach;
pub mod candidates;
pub mod crop;
pub mod dbscan;
pub mod decider;
pub mod direct_conv;
pub mod direct_rows;
pub mod normals;
pub mod onnx;
pub mod planner;
pub mod scorer;
pub mod seal;
pub mod segment;
pub mod selection;
pub mod synthetic;
pub mod trajectory;

pub use decider::Decider;
