//! dynamo-rt configuration: the TOML schema, its built-in defaults and its validation.
//!
//! `dynamo run` needs no file: [`Config::default`] is the embedded set-up (synthetic camera,
//! seal scorer, UR16e). A file only names what differs; unknown keys are an error
//! (`deny_unknown_fields`), so a typo never silently falls back to a default.
//!
//! Validation ([`Config::validate`]) runs before any stage starts and reports the first bad
//! key with its value, e.g. `stages.crop.budget_us = 0: a budget must be > 0`.

mod cell;
pub mod files;
mod robot;

pub use cell::*;
pub use robot::{DhParams, PushConfig, RobotConfig, UrModel, JOINT_COUNT};

use serde::{Deserialize, Serialize};
use std::path::Path;

/// A configuration problem, always naming the key and the offending value.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// File path as given.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The TOML did not parse or did not match the schema (unknown key, wrong type).
    #[error("config file {path}: {message}")]
    Parse {
        /// File path as given.
        path: String,
        /// The parser's message, which names the key and its line.
        message: String,
    },
    /// A key parsed but its value is not allowed.
    #[error("{key} = {value}: {why}")]
    Invalid {
        /// Dotted key path, e.g. `stages.crop.core`.
        key: String,
        /// The offending value as written.
        value: String,
        /// What is allowed instead.
        why: String,
    },
}

fn invalid(key: impl Into<String>, value: impl ToString, why: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.into(),
        value: value.to_string(),
        why: why.into(),
    }
}

/// The whole configuration of one pipeline instance (one robot cell).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Global settings: service prefix, rates, end-to-end budget, real-time privileges.
    pub pipeline: PipelineConfig,
    /// The robot cell: the bin's place and size, the built-in preset.
    pub cell: CellConfig,
    /// The suction tool's geometry.
    pub tool: ToolConfig,
    /// Per-stage thread placement, priority, budget and wake-up mode.
    pub stages: StagesConfig,
    /// Where frames come from.
    pub camera: CameraConfig,
    /// Point-cloud crop into the model's 4x256x256 tensor.
    pub crop: CropConfig,
    /// Where the instance mask and the target come from.
    pub segment: SegmentConfig,
    /// Affordance map producer.
    pub infer: InferConfig,
    /// Grasp point selection on the affordance map.
    pub cluster: ClusterConfig,
    /// Reachability and trajectory on the arm.
    pub reach: ReachConfig,
    /// The arm: kinematics and limits.
    pub robot: RobotConfig,
}

/// Global pipeline settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Robot cell name; part of the default service prefix `dynamo/<cell>/`.
    pub cell: String,
    /// Service-name prefix of every edge. Empty means `dynamo/<cell>/`.
    pub prefix: String,
    /// Prefix of iceoryx2's files in /dev/shm and /tmp/iceoryx2. External processes using
    /// iceoryx2's default configuration expect its default, `iox2_`.
    pub iceoryx2_file_prefix: String,
    /// Camera frame rate in Hz (the synthetic and replay emulators publish at this rate).
    pub camera_rate_hz: f64,
    /// Deadline from exposure (capture time) to decision published, in microseconds.
    pub end_to_end_budget_us: u64,
    /// Lock all current and future pages in RAM (mlockall) at start-up.
    pub mlockall: bool,
    /// Keep freed heap memory in the process (glibc: no trimming, no mmap'd chunks), so the
    /// buffers a library frees and allocates again every frame (tract's tensors) reuse pages
    /// already mapped instead of faulting fresh zeroed ones in on every frame.
    pub retain_freed_memory: bool,
    /// Map every page of each shared-memory segment when the transport first meets it (a
    /// publisher's own at creation, a publisher's on the first sample taken from it), so
    /// that a sample slot first used late does not fault its pages on the hot path. Costs
    /// the segments' full size in resident memory (what `mlockall` costs too).
    pub populate_shared_memory: bool,
    /// Fail at start-up when pinning, SCHED_FIFO or mlockall are not permitted (else warn).
    pub require_rt: bool,
    /// Hold a PM QoS CPU latency request of this many microseconds while the pipeline runs
    /// (Linux `/dev/cpu_dma_latency`, as cyclictest does): the cpuidle governor then keeps
    /// every core out of idle states slower than that to leave, e.g. 0 = shallowest only.
    /// Deep idle states flush a core's caches, so a stage that sleeps between frames starts
    /// its next frame cold (docs/deployment.md, "Idle states"). Unset: the system's policy.
    /// 0..=100000.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu_latency_us: Option<u32>,
}

/// Largest `pipeline.cpu_latency_us` accepted, microseconds.
pub const MAX_CPU_LATENCY_US: u32 = 100_000;

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            cell: "cell0".into(),
            prefix: String::new(),
            iceoryx2_file_prefix: "iox2_".into(),
            camera_rate_hz: 30.0,
            end_to_end_budget_us: 33_000,
            mlockall: false,
            retain_freed_memory: true,
            populate_shared_memory: true,
            require_rt: false,
            cpu_latency_us: None,
        }
    }
}

impl PipelineConfig {
    /// The effective service prefix (always ends in `/`).
    pub fn service_prefix(&self) -> String {
        let mut p = if self.prefix.is_empty() {
            format!("dynamo/{}/", self.cell)
        } else {
            self.prefix.clone()
        };
        if !p.ends_with('/') {
            p.push('/');
        }
        p
    }
}

/// How a stage thread waits for its input.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PollMode {
    /// Sleep in an iceoryx2 WaitSet until the upstream's event wakes the thread.
    Wait,
    /// Spin on the subscriber (lowest latency, burns the core; pin it to an isolated one).
    Busy,
    /// Sleep in the WaitSet until just before the next frame is due (one mean interval after
    /// the last), then spin across a `spin_us` window around it, yielding the core between
    /// checks; outside the window as `wait`. Costs at most `spin_us` plus the wake lead (twice
    /// the timed wait's measured lateness, at most 2 ms) of CPU per frame.
    Hybrid,
}

/// Default spin window of the hybrid wait, us: covers the upstream stages' usual jitter at
/// 30 Hz (docs/deployment.md, "Wake-up") for about 1.5 % of a core per stage.
pub const DEFAULT_SPIN_US: u64 = 500;

/// Placement and budget of one stage thread.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StageConfig {
    /// CPU core to pin the thread to; none = let the scheduler place it.
    pub core: Option<usize>,
    /// SCHED_FIFO priority 1..=99; 0 = normal scheduling (SCHED_OTHER).
    pub priority: u8,
    /// Processing-time budget per frame in microseconds; a frame over it counts as a miss.
    /// Unset: the stage's default from the graph (`dynamo graph`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub budget_us: Option<u64>,
    /// Wake-up mode (default `hybrid`: see [`PollMode::Hybrid`]).
    pub poll: PollMode,
    /// Width of the hybrid wait's spin window around the predicted arrival, microseconds
    /// (`poll = "hybrid"` only; 1..=20000).
    pub spin_us: u64,
    /// Extra busy delay added to every frame, in microseconds: fault injection for HIL tests.
    pub inject_delay_us: u64,
    /// Size of the stage thread's hot-path pool, KiB (0 = none): what the thread allocates
    /// while it processes a frame is served in constant time from this pool, reserved and
    /// faulted in at start-up, instead of by the system allocator (`dynamo` binary only;
    /// docs/performance.md). 16..=524288.
    pub pool_kib: u64,
    /// `poll = "hybrid"` only: shortly before the next frame is due, run the stage's work once
    /// on scratch data (the stage's `warm_up`; the inference stage runs its learned model), so
    /// the frame finds caches and predictors warm after the thread slept. Costs one extra run
    /// per frame in CPU time, and runs only while the thread would otherwise idle for over
    /// twice that; a stage without a warm-up ignores it. Default on (docs/deployment.md).
    pub warm_up: bool,
}

/// Default hot-path pool per stage, KiB: room for tract's per-run tensors of the shipped
/// model (peak ~3 MiB live) with TLSF's size-class headroom.
pub const DEFAULT_POOL_KIB: u64 = 8192;

impl Default for StageConfig {
    fn default() -> Self {
        Self {
            core: None,
            priority: 0,
            budget_us: None,
            poll: PollMode::Hybrid,
            spin_us: DEFAULT_SPIN_US,
            inject_delay_us: 0,
            pool_kib: DEFAULT_POOL_KIB,
            warm_up: true,
        }
    }
}

impl StageConfig {
    /// This stage's budget, us: `budget_us`, or `default_us` (the graph's) when unset.
    pub fn budget_or(&self, default_us: u64) -> u64 {
        self.budget_us.unwrap_or(default_us)
    }
}

/// Per-stage settings: one `[stages.NAME]` table per stage of the pipeline graph. A stage
/// without a table, and every key a table leaves out, keeps its defaults (the budget from
/// the graph's declaration). Names are checked against the graph when the launcher loads the
/// configuration.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(transparent)]
pub struct StagesConfig(pub std::collections::BTreeMap<String, StageConfig>);

impl StagesConfig {
    /// The settings of stage `name` (the defaults when it has no table).
    pub fn get(&self, name: &str) -> StageConfig {
        self.0.get(name).cloned().unwrap_or_default()
    }

    /// The highest SCHED_FIFO priority any stage asks for (0 = none).
    pub fn max_priority(&self) -> u8 {
        self.0.values().map(|s| s.priority).max().unwrap_or(0)
    }

    /// Stage names with a table, and their settings.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &StageConfig)> {
        self.0.iter().map(|(n, c)| (n.as_str(), c))
    }
}

/// Frame source.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum CameraSource {
    /// Built-in procedural bin scenes, ray cast ahead of time.
    Synthetic,
    /// A recorded directory (`camera.replay_dir`).
    Replay,
    /// An external driver process publishes into the camera service; no capture thread here.
    External,
}

/// Where the camera is mounted.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum CameraMount {
    /// Fixed to the robot's base (or the cell): `camera.base_camera_*` is its pose.
    Base,
    /// On the wrist: its pose is FK(q at exposure) * `camera.flange_camera_*` (hand-eye).
    Wrist,
}

/// Camera and scene settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Frame source.
    pub source: CameraSource,
    /// Recording directory for `source = "replay"`.
    pub replay_dir: String,
    /// Loop the recording when it ends (from memory after the first pass when its decoded
    /// frames fit in 256 MiB).
    pub replay_loop: bool,
    /// Seed of the first synthetic scene; scene k uses seed + k.
    pub seed: u64,
    /// Number of distinct synthetic scenes rendered ahead at start-up (played in a loop).
    pub scene_count: usize,
    /// Image width in pixels (synthetic frames).
    pub width: usize,
    /// Image height in pixels (synthetic frames).
    pub height: usize,
    /// Capacity of the camera edge: the widest frame a sample holds, pixels. Sizes the
    /// shared-memory slots and the crop stage's buffers at start-up; a frame needing more
    /// room than `max_width * max_height` pixels is rejected (`frame_too_large`), never
    /// truncated. Portrait frames fit by pixel count (720x1280 in 1280x720).
    pub max_width: usize,
    /// Capacity of the camera edge: the tallest frame, pixels (see `max_width`).
    pub max_height: usize,
    /// Reserve room for an aligned RGB8 colour plane in every camera sample (3 bytes per
    /// pixel more); without it a frame that carries colour is rejected (`bad_colour`).
    pub colour: bool,
    /// Horizontal field of view in degrees; gives fx = fy and a centred principal point when
    /// `intrinsics_px` is not set.
    pub hfov_deg: f64,
    /// Intrinsics fx, fy, cx, cy in pixels (synthetic frames); overrides `hfov_deg`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub intrinsics_px: Option<[f64; 4]>,
    /// Depth unit in metres (L515: 0.25 mm).
    pub depth_unit_m: f64,
    /// Gaussian depth noise sigma in metres (the thesis: 0.9 mm).
    pub noise_sigma_m: f64,
    /// Fraction of pixels that read invalid (0) at random.
    pub dropout: f64,
    /// Where the camera is mounted.
    pub mount: CameraMount,
    /// `mount = "base"`: camera optical frame in the base frame, translation in metres.
    pub base_camera_xyz_m: [f64; 3],
    /// `mount = "base"`: camera optical frame in the base frame, rotation vector in radians.
    pub base_camera_rotvec_rad: [f64; 3],
    /// `mount = "wrist"`: hand-eye transform flange -> camera optical frame, metres.
    pub flange_camera_xyz_m: [f64; 3],
    /// `mount = "wrist"`: hand-eye rotation vector, radians.
    pub flange_camera_rotvec_rad: [f64; 3],
    /// Joint state (radians) of the arm while the synthetic scenes are captured.
    pub observation_pose_rad: [f64; 6],
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            source: CameraSource::Synthetic,
            replay_dir: String::new(),
            replay_loop: true,
            seed: 1,
            scene_count: 8,
            width: 640,
            height: 480,
            // Covers 640x480, 848x480, 1024x768 (L515), 1280x720 (D400) and 1280x800; 3 MB a
            // sample, about 55 MB of /dev/shm for the camera edge (Docker's default is 64 MB).
            max_width: 1280,
            max_height: 800,
            colour: false,
            hfov_deg: 70.0,
            intrinsics_px: Some(cell::DYNAMO_GRASP_INTRINSICS_PX),
            depth_unit_m: 0.00025,
            noise_sigma_m: 0.0009,
            dropout: 0.002,
            mount: CameraMount::Base,
            base_camera_xyz_m: cell::DYNAMO_GRASP_CAMERA_XYZ_M,
            base_camera_rotvec_rad: cell::DYNAMO_GRASP_CAMERA_ROTVEC_RAD,
            // A wrist camera 60 mm ahead of and 40 mm beside the flange, looking along its z.
            flange_camera_xyz_m: [0.0, -0.04, 0.06],
            flange_camera_rotvec_rad: [0.0, 0.0, 0.0],
            observation_pose_rad: cell::DYNAMO_GRASP_HOME_POSE_RAD,
        }
    }
}

impl CameraConfig {
    /// The synthetic camera's fx, fy, cx, cy in pixels.
    pub fn intrinsics(&self) -> [f64; 4] {
        self.intrinsics_px.unwrap_or_else(|| {
            let fx = (self.width as f64 / 2.0) / (self.hfov_deg.to_radians() / 2.0).tan();
            [fx, fx, self.width as f64 / 2.0, self.height as f64 / 2.0]
        })
    }
}

/// Crop mode.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum CropMode {
    /// The DYNAMO-GRASP preprocessing, bit for bit (for models trained on the original data).
    Original,
    /// A fixed physical window resampled to 256x256 (resolution independent).
    Metric,
}

/// Crop settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CropConfig {
    /// Crop mode.
    pub mode: CropMode,
    /// Side of the square window in metres (`metric` mode).
    pub window_m: f64,
    /// Depth (metres) written into cells without a valid surface (`metric` mode).
    pub invalid_fill_depth_m: f64,
    /// Depth readings beyond this are invalid, metres.
    pub max_depth_m: f64,
    /// Depth readings below this are invalid, metres (L515: 0.25 m).
    pub min_depth_m: f64,
}

impl Default for CropConfig {
    fn default() -> Self {
        Self {
            mode: CropMode::Metric,
            window_m: 0.30,
            invalid_fill_depth_m: 0.0,
            max_depth_m: 9.0,
            min_depth_m: 0.25,
        }
    }
}

/// Where the crop stage takes the instance mask from.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SegmentMode {
    /// The frame's own mask and target id (a synthetic camera, a recording, an external
    /// segmenter in front of the camera service: docs/contract.md).
    Frame,
    /// Built-in depth segmentation: the bin's walls removed by the cell geometry, instances
    /// split at depth discontinuities (`dynamo_grasp::segment`); the frame's mask is ignored.
    Depth,
}

/// Which segment the built-in segmentation makes the target.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SegmentTarget {
    /// The segment with the most pixels (the least occluded object).
    Largest,
    /// The segment whose median depth is closest to the camera (the front of the pile).
    Nearest,
    /// The segment under `segment.target_pixel` (an operator's or a UI's choice).
    Pixel,
}

/// Built-in depth segmentation for real frames, which come without an instance mask.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SegmentConfig {
    /// `frame` (default) or `depth`.
    pub mode: SegmentMode,
    /// How the target is chosen among the segments (`depth` mode).
    pub target: SegmentTarget,
    /// `target = "pixel"`: column and row of a pixel on the target.
    pub target_pixel: [u32; 2],
    /// Points closer than this to a bin wall, the floor or the back are the bin, metres.
    pub wall_margin_m: f64,
    /// Neighbouring pixels whose depths differ by more than this belong to different
    /// objects, metres (at 1 m, 6 mm is ~4.7 sigma of the difference of two L515 readings).
    pub depth_step_m: f64,
    /// A pixel where the surface folds away from the camera by more than this (the second
    /// difference of depth over 4 pixels each side) is a crease between two objects that
    /// touch, metres; 0 turns the test off.
    pub crease_m: f64,
    /// Segments whose visible surface is smaller than this are noise or slivers, square
    /// metres (the original's 1000-pixel visibility rule: 1000 pixels of its 640x480 camera
    /// at the bin's 1.1 m are 1.45e-3 m2); physical, so it means the same at any resolution
    /// and field of view.
    pub min_area_m2: f64,
}

impl Default for SegmentConfig {
    fn default() -> Self {
        Self {
            mode: SegmentMode::Frame,
            target: SegmentTarget::Largest,
            target_pixel: [0, 0],
            wall_margin_m: 0.005,
            depth_step_m: 0.006,
            crease_m: 0.006,
            min_area_m2: 1.45e-3,
        }
    }
}

/// What produces the affordance map.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Scorer {
    /// The thesis' Centroid baseline: a single peak at the mask centroid.
    Centroid,
    /// DexNet-3.0-style analytic seal quality S_deform per cell.
    Seal,
    /// A learned ONNX model (`infer.model_path`).
    Model,
}

/// The models compiled into the binary (models/README.md).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum BuiltinModel {
    /// The shipped DYNAMO-GRASP model (L_Ymax loss, labels with the p_move penalty).
    DynamoGrasp,
    /// The thesis' "Dyn w/ MSR" ablation: the same network trained with the plain MSE.
    DynamoGraspMsr,
    /// The thesis' "Dyn w/o PEN" ablation: the MSR ablation further trained on labels without
    /// the p_move penalty (plain MSE, every success 1).
    DynamoGraspNoPenalty,
    /// DYNAMO-GRASP RGB (thesis 3.11): the shipped model's recipe on x, y, z, mask, r, g, b
    /// (needs `camera.colour = true`).
    DynamoGraspRgb,
    /// GRASP-OPT (thesis chapter 5): affordance, roll and pitch maps from x, y, z, mask; the
    /// cluster stage turns the approach by the predicted angles (`cluster.approach`).
    GraspOpt,
}

impl BuiltinModel {
    /// Every built-in model.
    pub const ALL: [BuiltinModel; 5] = [
        BuiltinModel::DynamoGrasp,
        BuiltinModel::DynamoGraspMsr,
        BuiltinModel::DynamoGraspNoPenalty,
        BuiltinModel::DynamoGraspRgb,
        BuiltinModel::GraspOpt,
    ];

    /// Its name in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            BuiltinModel::DynamoGrasp => "dynamo-grasp",
            BuiltinModel::DynamoGraspMsr => "dynamo-grasp-msr",
            BuiltinModel::DynamoGraspNoPenalty => "dynamo-grasp-no-penalty",
            BuiltinModel::DynamoGraspRgb => "dynamo-grasp-rgb",
            BuiltinModel::GraspOpt => "grasp-opt",
        }
    }
}

/// Inference settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct InferConfig {
    /// The affordance producer.
    pub scorer: Scorer,
    /// ONNX file for `scorer = "model"`; empty = the built-in model `builtin_model`.
    pub model_path: String,
    /// The model compiled into the binary that `scorer = "model"` runs when `model_path` is
    /// empty: the shipped model or one of the thesis' ablations (models/README.md).
    pub builtin_model: BuiltinModel,
    /// Threads one inference runs on (1 = the stage's thread alone, the default): with more,
    /// the direct kernels split each convolution between the stage's thread and `threads - 1`
    /// helper threads, and tract's matrix multiplications use a pool of this many (see
    /// `dynamo bench infer` and docs/performance.md).
    pub threads: usize,
    /// How long those helpers spin for the next convolution before they park, microseconds
    /// (longer than the gaps inside one inference, far shorter than a frame period).
    pub helper_spin_us: u64,
    /// Run the models' stride-1 3x3 convolutions and those whose kernel equals their stride by
    /// dynamo's direct AVX2 kernels (on x86-64 CPUs with AVX2 and FMA; elsewhere tract's own)
    /// instead of tract's im2col and matmul: 1.3-1.4x faster inference on the shipped model
    /// (docs/performance.md). false = tract's plan throughout.
    pub direct_convolutions: bool,
    /// With `direct_convolutions`: the stride-1 3x3 convolutions whose output (each dilation
    /// phase's) tiles into 2x2 tiles and 16-tile panels run as Winograd's F(2x2, 3x3), 2.25x fewer multiplications
    /// (docs/performance.md); false = the direct 3x3 kernel for them too.
    pub winograd: bool,
    /// With `direct_convolutions`: the patch and Winograd kernels' matrix products in 16-lane
    /// AVX-512 registers where the CPU has AVX-512F (the same sums, so the same maps;
    /// docs/performance.md); false = 8-lane AVX2 throughout.
    pub avx512: bool,
    /// Softmax and layer norm over a tensor's last axis (the Linformer reference's attention
    /// and token norms) by dynamo's AVX2 row kernels instead of tract's, where the CPU has AVX2
    /// and FMA (docs/performance.md).
    pub direct_rows: bool,
    /// Radius of the local plane fit that gives each rim point's height in S_deform, metres
    /// (averages the depth noise instead of reading one pixel).
    pub rim_fit_radius_m: f64,
    /// Neighbourhood radius of the surface-normal plane fit, metres.
    pub normal_radius_m: f64,
    /// The seal scorer's gravity-wrench term (DexNet 3.0's second criterion): the assumed
    /// mass of the target, kilograms; 0 = seal quality alone.
    pub wrench_mass_kg: f64,
    /// Largest angle between the approach and the camera's optical axis, degrees (DexNet: 30).
    pub max_approach_angle_deg: f64,
}

impl Default for InferConfig {
    fn default() -> Self {
        Self {
            scorer: Scorer::Model,
            model_path: String::new(),
            builtin_model: BuiltinModel::DynamoGrasp,
            threads: 1,
            helper_spin_us: 200,
            direct_convolutions: true,
            winograd: true,
            avx512: true,
            direct_rows: true,
            rim_fit_radius_m: 0.006,
            normal_radius_m: 0.025,
            wrench_mass_kg: 0.3,
            max_approach_angle_deg: 30.0,
        }
    }
}

/// Grasp-point selection settings (the original post-processing).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ClusterConfig {
    /// Below this map maximum the argmax pixel is taken directly.
    pub argmax_below: f32,
    /// Pixels at or above this score enter DBSCAN.
    pub threshold: f32,
    /// DBSCAN neighbourhood radius in pixels.
    pub eps_px: f32,
    /// DBSCAN core-point minimum neighbourhood size (the point itself included).
    pub min_samples: usize,
    /// Most candidates passed on (ranked by cluster mean score).
    pub max_candidates: usize,
    /// Candidates with a seal score below this are dropped (0 keeps all).
    pub min_seal_score: f32,
    /// A learned model's map loses every cell whose analytic seal quality (the `seal`
    /// scorer's value, S_deform times the gravity-wrench resistance, but at any angle to the
    /// optical axis) is below this before selection: the thesis (3.4) filters out "grasp
    /// points that offer inadequate air seals and wrench resistance based on DexNet's
    /// output" at execution. 0 turns it off.
    pub seal_filter_min: f32,
    /// How candidates are taken from the `seal` scorer's map: `best-first` (DexNet 3.0's
    /// policy: grasps ranked by predicted quality, best first) or `clusters` (the DYNAMO-GRASP
    /// post-processing the model's maps always get).
    pub seal_selection: Selection,
    /// `best-first`: a cell closer than this (grid cells) to a better one already taken is
    /// skipped (7 cells = 8 mm in the 0.30 m window, the candidate grid's spacing).
    pub best_first_separation_cells: f32,
    /// Where a candidate's approach v comes from: `predicted` takes it from a GRASP-OPT
    /// model's roll and pitch maps where they are confident (below), `normal` always uses
    /// minus the surface normal. Maps without angles (one-map scorers) always give the normal.
    pub approach: ApproachSource,
    /// `predicted`: the roll and pitch maps are confident at a cell when, over the target
    /// cells of its 3x3 neighbourhood, each varies by at most this much, degrees ...
    pub angle_spread_max_deg: f32,
    /// ... and the predicted approach is at most this far from minus the normal, degrees;
    /// otherwise the candidate falls back to the normal.
    pub max_approach_tilt_deg: f32,
}

/// Where the cluster stage takes a candidate's approach direction from.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum ApproachSource {
    /// Minus the surface normal fitted at the grasp point (DYNAMO-GRASP).
    Normal,
    /// The normal turned by the model's roll and pitch maps (GRASP-OPT), where confident.
    Predicted,
}

/// How the cluster stage turns a map into ranked grasp cells.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// The original DYNAMO-GRASP rule: argmax below `argmax_below`, else DBSCAN clusters of
    /// the cells at or above `threshold`, ranked by mean score.
    Clusters,
    /// Cells ranked by score, best first, at least `best_first_separation_cells` apart.
    BestFirst,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        Self {
            argmax_below: 0.7,
            threshold: 0.9,
            eps_px: 1.5,
            min_samples: 5,
            max_candidates: 8,
            min_seal_score: 0.0,
            seal_filter_min: 0.0,
            seal_selection: Selection::BestFirst,
            best_first_separation_cells: 7.0,
            approach: ApproachSource::Predicted,
            angle_spread_max_deg: 10.0,
            max_approach_tilt_deg: 30.0,
        }
    }
}

/// Reach-stage settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ReachConfig {
    /// Pre-grasp stand-off along the approach, metres: the straight push starts here (the
    /// original's second pre-grasp, 7 cm before the surface).
    pub pregrasp_distance_m: f64,
    /// Entry: the point on the bin axis through the pre-grasp where the cup is this far in
    /// front of the bin's opening, tool along the bin axis (the original's first pre-grasp,
    /// outside the pod on the camera axis). The arm moves there in joint space, then in a
    /// straight Cartesian line to the pre-grasp, turning onto the approach. No entry move when
    /// the pre-grasp is already that far out.
    pub entry_margin_m: f64,
    /// Points checked along the entry line and along the approach, each.
    pub approach_samples: usize,
    /// Smallest clearance between the arm or the tool's body and rod and the pod, metres.
    pub clearance_m: f64,
    /// Smallest clearance between the suction cup and the pod, metres: the soft cup may come
    /// closer to a wall than the rigid parts (a cup centred on a 52 mm box lying on the floor
    /// keeps 6 mm).
    pub cup_clearance_m: f64,
}

impl Default for ReachConfig {
    fn default() -> Self {
        Self {
            pregrasp_distance_m: 0.07,
            entry_margin_m: 0.05,
            approach_samples: 16,
            clearance_m: 0.005,
            cup_clearance_m: 0.001,
        }
    }
}

impl Config {
    /// Parse a TOML text (unknown keys rejected) without validating values.
    ///
    /// The text is merged key by key over the built-in defaults, so a table that names one
    /// key (`[stages.infer] core = 1`) keeps every other key of that stage at its default
    /// (not at the generic `StageConfig` default).
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let parse_err = |e: &dyn std::fmt::Display| ConfigError::Parse {
            path: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        };
        let user: toml::Table = toml::from_str(text).map_err(|e| parse_err(&e))?;
        Self::from_table(user, origin)
    }

    /// Deserialize a TOML table merged over the built-in defaults.
    pub fn from_table(user: toml::Table, origin: &str) -> Result<Self, ConfigError> {
        let mut merged: toml::Table =
            toml::from_str(&Config::default().to_toml()).expect("defaults serialise to a table");
        merge_tables(&mut merged, user);
        let text = toml::to_string(&merged).expect("merged table serialises");
        toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })
    }

    /// The configuration every command loads: the built-in defaults, the TOML file `path`
    /// when given, then each `KEY=VALUE` of `sets` (`--set`; the value in TOML syntax, a
    /// bare word taken as a string), validated.
    pub fn load_with(path: Option<&Path>, sets: &[String]) -> Result<Self, ConfigError> {
        let (text, origin) = match path {
            Some(p) => (read_config_text(p)?, p.display().to_string()),
            None => (String::new(), "built-in defaults".to_string()),
        };
        let mut doc: toml::Table = toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: origin.clone(),
            message: e.to_string().trim_end().to_string(),
        })?;
        for s in sets {
            apply_set(&mut doc, s)?;
        }
        let cfg = Self::from_table(doc, &origin)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The effective configuration as TOML (what `dynamo config print` shows).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// The keys whose values differ from `base`'s, as `key = value` (TOML), in key order:
    /// what a report states about the settings it ran with
    /// (`Config::default()` for the built-in defaults).
    pub fn changed_from(&self, base: &Config) -> Vec<String> {
        // A stage without a table has the default settings: compare tables key by key.
        let (mut now, mut was) = (self.clone(), base.clone());
        let names: Vec<String> = self
            .stages
            .0
            .keys()
            .chain(base.stages.0.keys())
            .cloned()
            .collect();
        for name in names {
            now.stages.0.insert(name.clone(), self.stages.get(&name));
            was.stages.0.insert(name.clone(), base.stages.get(&name));
        }
        changed_settings(&now, &was)
    }

    /// Check every value; the first problem is returned, naming key and value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_with_cpus(available_cpus())
    }

    /// [`Config::validate`] against a given CPU count (testable on any machine).
    pub fn validate_with_cpus(&self, cpus: usize) -> Result<(), ConfigError> {
        let p = &self.pipeline;
        if p.cell.is_empty() && p.prefix.is_empty() {
            return Err(invalid(
                "pipeline.cell",
                "\"\"",
                "the cell name must not be empty when pipeline.prefix is empty",
            ));
        }
        if !p.prefix.is_empty() && p.prefix.trim_matches('/').is_empty() {
            return Err(invalid(
                "pipeline.prefix",
                format!("{:?}", p.prefix),
                "the prefix must contain a name",
            ));
        }
        let prefix = p.service_prefix();
        if let Some(c) = prefix
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || "/_-.".contains(*c)))
        {
            return Err(invalid(
                "pipeline.prefix",
                format!("{prefix:?}"),
                format!("character {c:?} not allowed (use letters, digits, / _ - .)"),
            ));
        }
        let fp = &p.iceoryx2_file_prefix;
        if fp.is_empty()
            || fp.len() > 32
            || !fp
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
        {
            return Err(invalid(
                "pipeline.iceoryx2_file_prefix",
                format!("{fp:?}"),
                "1..=32 characters of letters, digits, _ - .",
            ));
        }
        if let Some(us) = p.cpu_latency_us.filter(|us| *us > MAX_CPU_LATENCY_US) {
            return Err(invalid(
                "pipeline.cpu_latency_us",
                us,
                "must be in 0..=100000 (a request above 100 ms asks nothing of any idle state)",
            ));
        }
        if !(p.camera_rate_hz.is_finite() && (0.1..=1000.0).contains(&p.camera_rate_hz)) {
            return Err(invalid(
                "pipeline.camera_rate_hz",
                p.camera_rate_hz,
                "must be in [0.1, 1000] Hz (a slower camera would not produce a frame in 10 s)",
            ));
        }
        if p.end_to_end_budget_us == 0 {
            return Err(invalid(
                "pipeline.end_to_end_budget_us",
                0,
                "a budget must be > 0",
            ));
        }
        for (name, s) in self.stages.iter() {
            if s.budget_us == Some(0) {
                return Err(invalid(
                    format!("stages.{name}.budget_us"),
                    0,
                    "a budget must be > 0",
                ));
            }
            if let Some(b) = s.budget_us.filter(|b| *b > 10_000_000) {
                return Err(invalid(
                    format!("stages.{name}.budget_us"),
                    b,
                    "must be <= 10 s (the histograms' range)",
                ));
            }
            if let Some(core) = s.core {
                if core >= cpus {
                    return Err(invalid(
                        format!("stages.{name}.core"),
                        core,
                        format!(
                            "this machine has {cpus} CPUs (valid core ids 0..={})",
                            cpus - 1
                        ),
                    ));
                }
            }
            if s.priority > 99 {
                return Err(invalid(
                    format!("stages.{name}.priority"),
                    s.priority,
                    "SCHED_FIFO priorities are 1..=99 (0 = normal scheduling)",
                ));
            }
            if !(1..=20_000).contains(&s.spin_us) {
                return Err(invalid(
                    format!("stages.{name}.spin_us"),
                    s.spin_us,
                    "the hybrid wait's spin window must be 1..=20000 us",
                ));
            }
            if s.pool_kib != 0 && !(16..=524_288).contains(&s.pool_kib) {
                return Err(invalid(
                    format!("stages.{name}.pool_kib"),
                    s.pool_kib,
                    "the hot-path pool must be 16..=524288 KiB (512 MiB), or 0 for none",
                ));
            }
        }
        let g = &self.segment;
        if !(g.wall_margin_m >= 0.0 && g.wall_margin_m <= 0.05) {
            return Err(invalid(
                "segment.wall_margin_m",
                g.wall_margin_m,
                "must be in 0..=0.05 m",
            ));
        }
        if !(g.depth_step_m > 0.0 && g.depth_step_m <= 0.1) {
            return Err(invalid(
                "segment.depth_step_m",
                g.depth_step_m,
                "must be in (0, 0.1] m",
            ));
        }
        if !(g.crease_m >= 0.0 && g.crease_m <= 0.1) {
            return Err(invalid(
                "segment.crease_m",
                g.crease_m,
                "must be in 0..=0.1 m",
            ));
        }
        if !(g.min_area_m2 > 0.0 && g.min_area_m2 < 1.0) {
            return Err(invalid(
                "segment.min_area_m2",
                g.min_area_m2,
                "must be in (0, 1) m2",
            ));
        }
        if g.mode == SegmentMode::Depth
            && g.target == SegmentTarget::Pixel
            && (g.target_pixel[0] as usize >= self.camera.max_width.max(self.camera.max_height)
                || g.target_pixel[1] as usize >= self.camera.max_width.max(self.camera.max_height))
        {
            return Err(invalid(
                "segment.target_pixel",
                format!("{:?}", g.target_pixel),
                "lies outside every frame the camera edge can carry",
            ));
        }
        let c = &self.camera;
        if c.source == CameraSource::Replay && c.replay_dir.is_empty() {
            return Err(invalid(
                "camera.replay_dir",
                "\"\"",
                "camera.source = \"replay\" needs a recording directory",
            ));
        }
        // 16 384: the contract's largest side (dynamo_contract::camera::MAX_SIDE).
        if c.max_width == 0 || c.max_width > 16_384 {
            return Err(invalid(
                "camera.max_width",
                c.max_width,
                "must be in 1..=16384",
            ));
        }
        if c.max_height == 0 || c.max_height > 16_384 {
            return Err(invalid(
                "camera.max_height",
                c.max_height,
                "must be in 1..=16384",
            ));
        }
        if c.max_width * c.max_height > 64 << 20 {
            return Err(invalid(
                "camera.max_width",
                c.max_width,
                format!(
                    "with camera.max_height = {} that is over 64 Mpixels a sample",
                    c.max_height
                ),
            ));
        }
        if c.width == 0 || c.height == 0 || c.width * c.height > c.max_width * c.max_height {
            return Err(invalid(
                "camera.width",
                c.width,
                format!(
                    "synthetic {}x{} frames must be non-empty and fit the camera edge's capacity \
                     camera.max_width x camera.max_height = {}x{}",
                    c.width, c.height, c.max_width, c.max_height
                ),
            ));
        }
        if !(c.hfov_deg > 1.0 && c.hfov_deg < 170.0) {
            return Err(invalid(
                "camera.hfov_deg",
                c.hfov_deg,
                "must be in (1, 170)",
            ));
        }
        if !(c.depth_unit_m > 0.0 && c.depth_unit_m <= 0.01) {
            return Err(invalid(
                "camera.depth_unit_m",
                c.depth_unit_m,
                "must be in (0, 0.01] metres",
            ));
        }
        if !(c.noise_sigma_m >= 0.0 && c.noise_sigma_m < 0.1) {
            return Err(invalid(
                "camera.noise_sigma_m",
                c.noise_sigma_m,
                "must be in [0, 0.1) metres",
            ));
        }
        if !(c.dropout >= 0.0 && c.dropout < 1.0) {
            return Err(invalid("camera.dropout", c.dropout, "must be in [0, 1)"));
        }
        if c.scene_count == 0 || c.scene_count > 256 {
            return Err(invalid(
                "camera.scene_count",
                c.scene_count,
                "must be in 1..=256",
            ));
        }
        if let Some([fx, fy, cx, cy]) = c.intrinsics_px {
            if !(fx.is_finite() && fy.is_finite() && fx > 1.0 && fy > 1.0) {
                return Err(invalid(
                    "camera.intrinsics_px",
                    format!("{:?}", [fx, fy, cx, cy]),
                    "fx and fy must be finite and > 1 pixel",
                ));
            }
            if !(cx >= 0.0 && cy >= 0.0 && cx <= c.width as f64 && cy <= c.height as f64) {
                return Err(invalid(
                    "camera.intrinsics_px",
                    format!("{:?}", [fx, fy, cx, cy]),
                    format!(
                        "the principal point must lie in the {}x{} image",
                        c.width, c.height
                    ),
                ));
            }
        }
        finite3("camera.base_camera_xyz_m", &c.base_camera_xyz_m)?;
        finite3("camera.base_camera_rotvec_rad", &c.base_camera_rotvec_rad)?;
        finite3("camera.flange_camera_xyz_m", &c.flange_camera_xyz_m)?;
        finite3(
            "camera.flange_camera_rotvec_rad",
            &c.flange_camera_rotvec_rad,
        )?;
        let cr = &self.crop;
        if !(cr.window_m > 0.01 && cr.window_m <= 2.0) {
            return Err(invalid(
                "crop.window_m",
                cr.window_m,
                "must be in (0.01, 2] metres",
            ));
        }
        if !(cr.min_depth_m >= 0.0 && cr.min_depth_m < cr.max_depth_m) {
            return Err(invalid(
                "crop.min_depth_m",
                cr.min_depth_m,
                format!(
                    "must be >= 0 and below crop.max_depth_m = {}",
                    cr.max_depth_m
                ),
            ));
        }
        if !cr.invalid_fill_depth_m.is_finite() {
            return Err(invalid(
                "crop.invalid_fill_depth_m",
                cr.invalid_fill_depth_m,
                "must be finite",
            ));
        }
        let i = &self.infer;
        if !(i.rim_fit_radius_m > 0.0 && i.rim_fit_radius_m < 0.05) {
            return Err(invalid(
                "infer.rim_fit_radius_m",
                i.rim_fit_radius_m,
                "must be in (0, 0.05) metres",
            ));
        }
        if !(i.normal_radius_m > 0.001 && i.normal_radius_m < 0.2) {
            return Err(invalid(
                "infer.normal_radius_m",
                i.normal_radius_m,
                "must be in (0.001, 0.2) metres",
            ));
        }
        if !(i.max_approach_angle_deg > 0.0 && i.max_approach_angle_deg <= 90.0) {
            return Err(invalid(
                "infer.max_approach_angle_deg",
                i.max_approach_angle_deg,
                "must be in (0, 90]",
            ));
        }
        if !(i.wrench_mass_kg >= 0.0 && i.wrench_mass_kg <= 50.0) {
            return Err(invalid(
                "infer.wrench_mass_kg",
                i.wrench_mass_kg,
                "must be in [0, 50] kilograms (0 = no wrench term)",
            ));
        }
        if i.threads == 0 || i.threads > 64 {
            return Err(invalid("infer.threads", i.threads, "must be in 1..=64"));
        }
        if i.helper_spin_us > 100_000 {
            return Err(invalid(
                "infer.helper_spin_us",
                i.helper_spin_us,
                "must be at most 100000 (0.1 s)",
            ));
        }
        let k = &self.cluster;
        if !(k.threshold > 0.0 && k.threshold <= 1.0) {
            return Err(invalid(
                "cluster.threshold",
                k.threshold,
                "must be in (0, 1]",
            ));
        }
        if !(k.argmax_below >= 0.0 && k.argmax_below <= 1.0) {
            return Err(invalid(
                "cluster.argmax_below",
                k.argmax_below,
                "must be in [0, 1]",
            ));
        }
        if !(k.eps_px >= 1.0 && k.eps_px <= 8.0) {
            return Err(invalid(
                "cluster.eps_px",
                k.eps_px,
                "must be in [1, 8] pixels",
            ));
        }
        if k.min_samples == 0 {
            return Err(invalid("cluster.min_samples", 0, "must be >= 1"));
        }
        if k.max_candidates == 0 || k.max_candidates > 16 {
            return Err(invalid(
                "cluster.max_candidates",
                k.max_candidates,
                "must be in 1..=16 (the candidates edge capacity)",
            ));
        }
        if !(k.min_seal_score >= 0.0 && k.min_seal_score <= 1.0) {
            return Err(invalid(
                "cluster.min_seal_score",
                k.min_seal_score,
                "must be in [0, 1]",
            ));
        }
        if !(k.seal_filter_min >= 0.0 && k.seal_filter_min <= 1.0) {
            return Err(invalid(
                "cluster.seal_filter_min",
                k.seal_filter_min,
                "must be in [0, 1]",
            ));
        }
        if !(k.best_first_separation_cells >= 0.0 && k.best_first_separation_cells <= 64.0) {
            return Err(invalid(
                "cluster.best_first_separation_cells",
                k.best_first_separation_cells,
                "must be in [0, 64] grid cells",
            ));
        }
        if !(k.angle_spread_max_deg >= 0.0 && k.angle_spread_max_deg <= 90.0) {
            return Err(invalid(
                "cluster.angle_spread_max_deg",
                k.angle_spread_max_deg,
                "must be in [0, 90] degrees",
            ));
        }
        if !(k.max_approach_tilt_deg >= 0.0 && k.max_approach_tilt_deg <= 60.0) {
            return Err(invalid(
                "cluster.max_approach_tilt_deg",
                k.max_approach_tilt_deg,
                "must be in [0, 60] degrees",
            ));
        }
        let r = &self.reach;
        if !(r.pregrasp_distance_m >= 0.0 && r.pregrasp_distance_m <= 0.5) {
            return Err(invalid(
                "reach.pregrasp_distance_m",
                r.pregrasp_distance_m,
                "must be in [0, 0.5] metres",
            ));
        }
        if !(r.entry_margin_m >= 0.0 && r.entry_margin_m <= 1.0) {
            return Err(invalid(
                "reach.entry_margin_m",
                r.entry_margin_m,
                "must be in [0, 1] metres",
            ));
        }
        if !(r.clearance_m >= 0.0 && r.clearance_m <= 0.1) {
            return Err(invalid(
                "reach.clearance_m",
                r.clearance_m,
                "must be in [0, 0.1] metres",
            ));
        }
        if !(r.cup_clearance_m >= 0.0 && r.cup_clearance_m <= 0.1) {
            return Err(invalid(
                "reach.cup_clearance_m",
                r.cup_clearance_m,
                "must be in [0, 0.1] metres",
            ));
        }
        if r.approach_samples < 2 || r.approach_samples > 64 {
            return Err(invalid(
                "reach.approach_samples",
                r.approach_samples,
                "must be in 2..=64",
            ));
        }
        self.cell.validate()?;
        self.tool.validate()?;
        self.robot.validate()?;
        Ok(())
    }
}

/// Largest configuration file read, bytes.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// A configuration file's text: a regular file of at most [`MAX_CONFIG_BYTES`] (never a FIFO
/// or device read without end).
pub fn read_config_text(path: &Path) -> Result<String, ConfigError> {
    files::read_text_bounded(path, MAX_CONFIG_BYTES).map_err(|e| ConfigError::Read {
        path: path.display().to_string(),
        source: std::io::Error::other(e.to_string()),
    })
}

/// Overlay `top` onto `base`: tables merge recursively, other values replace.
pub fn merge_tables(base: &mut toml::Table, top: toml::Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => merge_tables(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn finite3(key: &str, v: &[f64; 3]) -> Result<(), ConfigError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(invalid(key, format!("{v:?}"), "must be finite"))
    }
}

/// Number of CPUs this process may run on (the affinity mask), at least 1.
pub fn available_cpus() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// Apply one `--set KEY=VALUE` override to a TOML document.
fn apply_set(doc: &mut toml::Table, set: &str) -> Result<(), ConfigError> {
    let (key, value) = set.split_once('=').ok_or_else(|| ConfigError::Invalid {
        key: set.to_string(),
        value: String::new(),
        why: "--set needs KEY=VALUE".into(),
    })?;
    let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|t| t.get("v").cloned())
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let parts: Vec<&str> = key.trim().split('.').collect();
    let mut table = doc;
    for p in &parts[..parts.len() - 1] {
        table = table
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| ConfigError::Invalid {
                key: key.to_string(),
                value: value.to_string(),
                why: format!("{p} is not a table"),
            })?;
    }
    table.insert(parts[parts.len() - 1].to_string(), parsed);
    Ok(())
}

/// The keys of two serialisable settings structs whose values differ, as `key = value`
/// (values in TOML syntax, tables flattened to dotted keys), in key order; a key present in
/// only one of them counts as changed.
pub fn changed_settings<T: Serialize>(value: &T, base: &T) -> Vec<String> {
    fn flatten(
        prefix: &str,
        v: &toml::Value,
        out: &mut std::collections::BTreeMap<String, String>,
    ) {
        match v {
            toml::Value::Table(t) => {
                for (k, v) in t {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    flatten(&key, v, out);
                }
            }
            // f32 settings read as they were written (0.1, not 0.10000000149011612).
            toml::Value::Float(f) if (*f as f32) as f64 == *f => {
                out.insert(prefix.to_string(), format!("{:?}", *f as f32));
            }
            other => {
                out.insert(prefix.to_string(), other.to_string());
            }
        }
    }
    let table = |x: &T| {
        let mut out = std::collections::BTreeMap::new();
        if let Ok(v) = toml::Value::try_from(x) {
            flatten("", &v, &mut out);
        }
        out
    };
    let (now, was) = (table(value), table(base));
    let mut keys: Vec<&String> = now.keys().chain(was.keys()).collect();
    keys.sort();
    keys.dedup();
    keys.into_iter()
        .filter(|k| now.get(*k) != was.get(*k))
        .map(|k| match now.get(k) {
            Some(v) => format!("{k} = {v}"),
            None => format!("{k} (unset)"),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err_text(toml_text: &str) -> String {
        match Config::from_toml_str(toml_text, "test.toml").and_then(|c| c.validate_with_cpus(2)) {
            Ok(()) => panic!("expected an error for {toml_text}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn defaults_validate_and_round_trip() {
        let cfg = Config::default();
        cfg.validate_with_cpus(1).unwrap();
        let back = Config::from_toml_str(&cfg.to_toml(), "printed").unwrap();
        assert_eq!(back, cfg);
        assert_eq!(cfg.pipeline.service_prefix(), "dynamo/cell0/");
    }

    #[test]
    fn unknown_key_is_named() {
        let e = err_text("[stages.crop]\nbudgte_us = 5\n");
        assert!(e.contains("budgte_us"), "{e}");
    }

    #[test]
    fn cpu_latency_request_is_checked_and_round_trips() {
        let e = err_text("[pipeline]\ncpu_latency_us = 200000\n");
        assert!(e.contains("pipeline.cpu_latency_us = 200000"), "{e}");
        let cfg = Config::from_toml_str("[pipeline]\ncpu_latency_us = 0\n", "t").unwrap();
        cfg.validate_with_cpus(2).unwrap();
        assert_eq!(cfg.pipeline.cpu_latency_us, Some(0));
        let back = Config::from_toml_str(&cfg.to_toml(), "printed").unwrap();
        assert_eq!(back.pipeline.cpu_latency_us, Some(0));
        assert_eq!(Config::default().pipeline.cpu_latency_us, None);
    }

    #[test]
    fn zero_budget_is_named() {
        let e = err_text("[stages.infer]\nbudget_us = 0\n");
        assert!(e.contains("stages.infer.budget_us = 0"), "{e}");
    }

    #[test]
    fn spin_window_out_of_range_is_named() {
        let e = err_text("[stages.cluster]\nspin_us = 0\n");
        assert!(e.contains("stages.cluster.spin_us = 0"), "{e}");
        let e = err_text("[stages.cluster]\npoll = \"hybrid\"\nspin_us = 50000\n");
        assert!(e.contains("stages.cluster.spin_us = 50000"), "{e}");
        let e = err_text("[stages.cluster]\npoll = \"spin\"\n");
        assert!(e.contains("spin") && e.contains("hybrid"), "{e}");
    }

    #[test]
    fn pool_size_out_of_range_is_named() {
        let e = err_text("[stages.infer]\npool_kib = 8\n");
        assert!(e.contains("stages.infer.pool_kib = 8"), "{e}");
        let e = err_text("[stages.infer]\npool_kib = 1048576\n");
        assert!(e.contains("stages.infer.pool_kib = 1048576"), "{e}");
        let off = Config::from_toml_str("[stages.infer]\npool_kib = 0\n", "test.toml").unwrap();
        assert!(off.validate_with_cpus(2).is_ok());
    }

    #[test]
    fn core_beyond_cpus_is_named() {
        let e = err_text("[stages.reach]\ncore = 2\n");
        assert!(e.contains("stages.reach.core = 2"), "{e}");
        assert!(e.contains("2 CPUs"), "{e}");
    }

    #[test]
    fn empty_prefix_is_named() {
        let e = err_text("[pipeline]\nprefix = \"/\"\n");
        assert!(e.contains("pipeline.prefix"), "{e}");
        let e = err_text("[pipeline]\ncell = \"\"\n");
        assert!(e.contains("pipeline.cell"), "{e}");
    }

    #[test]
    fn one_key_of_a_stage_keeps_that_stages_other_defaults() {
        let cfg = Config::from_toml_str("[stages.infer]\ncore = 1\n", "t").unwrap();
        assert_eq!(cfg.stages.get("infer").core, Some(1));
        // The budget stays unset: the graph's default for the stage applies.
        assert_eq!(cfg.stages.get("infer").budget_us, None);
        assert_eq!(cfg.stages.get("infer").budget_or(15_000), 15_000);
        let cfg = Config::from_toml_str("[stages.infer]\nbudget_us = 900\n", "t").unwrap();
        assert_eq!(cfg.stages.get("infer").budget_or(15_000), 900);
    }

    #[test]
    fn bad_enum_value_is_named() {
        let e = err_text("[infer]\nscorer = \"magic\"\n");
        assert!(e.contains("magic"), "{e}");
    }

    #[test]
    fn changed_from_lists_exactly_the_overridden_keys() {
        let base = Config::default();
        assert!(base.changed_from(&base).is_empty());
        let cfg = Config::from_toml_str(
            "[cluster]\nseal_filter_min = 0.1\n[infer]\nscorer = \"seal\"\n[stages.cluster]\nbudget_us = 8000\n",
            "t",
        )
        .unwrap();
        assert_eq!(
            cfg.changed_from(&base),
            [
                "cluster.seal_filter_min = 0.1",
                "infer.scorer = \"seal\"",
                "stages.cluster.budget_us = 8000",
            ]
        );
    }
}
