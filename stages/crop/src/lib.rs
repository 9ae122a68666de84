//! Crop stage: deproject the depth image and cut the window around the target into the
//! model's 4x256x256 tensor (x, y, z in metres in the camera frame, target mask).
//!
//! Two modes:
//! - [`crop_original`] reproduces the DYNAMO-GRASP preprocessing exactly (FACTS.md section 1,
//!   `dynamo_grasp_policy.py`): 256 px window at the truncated mean (u, v) of the target mask,
//!   non-object pixels set to the bin back (1.225 m), pixels outside the bin rectangle (rows
//!   156..346, cols 236..431 of the 640x480 image) set to 1.071 m, and the window centre
//!   (128, 128) used as principal point. Computed in f64, stored as f32, as numpy/torch do.
//! - [`crop_metric`] (default): a square window of fixed physical side at the target's median
//!   depth, nearest-neighbour resampled to 256x256, so the tensor does not depend on the
//!   camera's resolution. Uses the frame's true intrinsics.
//!
//! Invalid depth (0, NaN, outside `[min_depth_m, max_depth_m]`) and cells outside the image
//! are never surfaces: `valid = 0`, mask 0, and x = y = 0, z = `invalid_fill_depth_m`
//! (metric); in original mode the original's values are kept for the model, but `valid = 0`.

pub mod normals;

use dynamo_pipeline::frames::{
    CameraFrame, CropTensor, FrameHeader, GridToPixel, RejectReason, GRID, GRID_CELLS,
};
use dynamo_pipeline::runtime::Stage;
use dynamo_rt_config::{CropConfig, CropMode};

/// Bin back depth the original preprocessing writes into non-object pixels, metres.
pub const ORIGINAL_BIN_BACK_M: f32 = 1.225;
/// Depth the original writes outside the bin rectangle, metres.
pub const ORIGINAL_BACKGROUND_M: f32 = 1.071;
/// The original's bin rectangle in the 640x480 image: rows [156, 346), cols [236, 431).
pub const ORIGINAL_BIN_RECT: [usize; 4] = [156, 346, 236, 431];

/// Read access to a depth image in metres (0 or non-finite = invalid).
pub trait DepthMetres {
    /// Depth of pixel `i` (row-major), metres.
    fn depth_m(&self, i: usize) -> f32;
}

/// Integer depth counts with a unit (the camera edge's format).
#[derive(Clone, Copy)]
pub struct CountsDepth<'a> {
    /// Counts.
    pub counts: &'a [u16],
    /// Metres per count.
    pub unit_m: f32,
}

impl DepthMetres for CountsDepth<'_> {
    #[inline]
    fn depth_m(&self, i: usize) -> f32 {
        self.counts[i] as f32 * self.unit_m
    }
}

/// Float depth in metres (recordings from other systems).
#[derive(Clone, Copy)]
pub struct MetresDepth<'a>(pub &'a [f32]);

impl DepthMetres for MetresDepth<'_> {
    #[inline]
    fn depth_m(&self, i: usize) -> f32 {
        self.0[i]
    }
}

/// A depth frame to crop, borrowed.
#[derive(Clone, Copy)]
pub struct ImageView<'a, D: DepthMetres> {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// fx, fy, cx, cy in pixels.
    pub intrinsics: [f32; 4],
    /// Depth.
    pub depth: D,
    /// Instance ids, row-major.
    pub mask: &'a [u8],
    /// Target id.
    pub target_id: u32,
}

impl<'a> ImageView<'a, CountsDepth<'a>> {
    /// View of a camera frame (call after `CameraFrame::validate`).
    pub fn of_frame(f: &'a CameraFrame) -> Self {
        Self {
            width: f.width as usize,
            height: f.height as usize,
            intrinsics: [f.fx, f.fy, f.cx, f.cy],
            depth: CountsDepth {
                counts: f.depth_pixels(),
                unit_m: f.depth_unit_m,
            },
            mask: f.mask_pixels(),
            target_id: f.target_id,
        }
    }
}

/// Scratch buffers, allocated once at start-up.
pub struct CropScratch {
    target_depths: Vec<f32>,
}

impl Default for CropScratch {
    fn default() -> Self {
        Self::new()
    }
}

impl CropScratch {
    /// Buffers for the largest frame.
    pub fn new() -> Self {
        Self {
            target_depths: Vec::with_capacity(dynamo_pipeline::frames::MAX_PIXELS),
        }
    }
}

fn valid_depth(z: f32, cfg: &CropConfig) -> bool {
    z.is_finite() && z > 0.0 && (z as f64) >= cfg.min_depth_m && (z as f64) <= cfg.max_depth_m
}

/// Target pixel statistics: count, mean column, mean row (f64, as numpy computes them).
fn target_centroid<D: DepthMetres>(img: &ImageView<D>) -> Option<(usize, f64, f64)> {
    if img.target_id > 255 {
        return None;
    }
    let t = img.target_id as u8;
    let (mut n, mut su, mut sv) = (0usize, 0u64, 0u64);
    for v in 0..img.height {
        let row = &img.mask[v * img.width..(v + 1) * img.width];
        for (u, &m) in row.iter().enumerate() {
            if m == t {
                n += 1;
                su += u as u64;
                sv += v as u64;
            }
        }
    }
    (n > 0).then(|| (n, su as f64 / n as f64, sv as f64 / n as f64))
}

/// The DYNAMO-GRASP preprocessing (see the module docs). Errors: target absent, window
/// outside the image (the original dropped such samples).
pub fn crop_original<D: DepthMetres>(
    img: &ImageView<D>,
    out: &mut CropTensor,
) -> Result<(), RejectReason> {
    let (_, mean_u, mean_v) = target_centroid(img).ok_or(RejectReason::TargetAbsent)?;
    let half = (GRID / 2) as i64;
    // int(center) - 128: truncation, as Python's int() on a positive float.
    let left = mean_u as i64 - half;
    let top = mean_v as i64 - half;
    if left < 0
        || top < 0
        || left + GRID as i64 > img.width as i64
        || top + GRID as i64 > img.height as i64
    {
        return Err(RejectReason::WindowOutsideImage);
    }
    let (left, top) = (left as usize, top as usize);
    let [fx, fy, _, _] = img.intrinsics;
    let (fx, fy) = (fx as f64, fy as f64);
    let target = img.target_id as u8;
    let [r0, r1, c0, c1] = ORIGINAL_BIN_RECT;
    let mut target_cells = 0u32;
    let mut any_valid_target = false;
    for r in 0..GRID {
        let v = top + r;
        let ny = (r as f64 - half as f64) / fy;
        for c in 0..GRID {
            let u = left + c;
            let i = v * img.width + u;
            let m = img.mask[i];
            let raw = img.depth.depth_m(i);
            let mut z = if m == 0 { ORIGINAL_BIN_BACK_M } else { raw };
            if v < r0 || v >= r1 || u < c0 || u >= c1 {
                z = ORIGINAL_BACKGROUND_M;
            }
            let measured = m != 0 && raw.is_finite() && raw > 0.0;
            if !z.is_finite() {
                z = 0.0;
            }
            let nx = (c as f64 - half as f64) / fx;
            let cell = r * GRID + c;
            let zd = z as f64;
            out.data[cell] = (nx * zd) as f32;
            out.data[GRID_CELLS + cell] = (ny * zd) as f32;
            out.data[2 * GRID_CELLS + cell] = z;
            let is_target = m == target;
            out.data[3 * GRID_CELLS + cell] = if is_target { 1.0 } else { 0.0 };
            out.valid[cell] = measured as u8;
            if is_target {
                target_cells += 1;
                any_valid_target |= measured;
            }
        }
    }
    if !any_valid_target {
        return Err(RejectReason::NoValidDepth);
    }
    out.grid_to_pixel = GridToPixel {
        origin_u: left as f32,
        origin_v: top as f32,
        step_px: 1.0,
        reserved: 0.0,
    };
    out.target_id = img.target_id;
    out.target_cells = target_cells;
    out.mode = 0;
    Ok(())
}

/// The metric crop (see the module docs).
pub fn crop_metric<D: DepthMetres>(
    img: &ImageView<D>,
    cfg: &CropConfig,
    scratch: &mut CropScratch,
    out: &mut CropTensor,
) -> Result<(), RejectReason> {
    let (_, mean_u, mean_v) = target_centroid(img).ok_or(RejectReason::TargetAbsent)?;
    let t = img.target_id as u8;
    // Median depth of the target's valid pixels (select, no sort, no allocation).
    let depths = &mut scratch.target_depths;
    depths.clear();
    for (i, &m) in img.mask.iter().enumerate() {
        if m == t {
            let z = img.depth.depth_m(i);
            if valid_depth(z, cfg) {
                depths.push(z);
            }
        }
    }
    if depths.is_empty() {
        return Err(RejectReason::NoValidDepth);
    }
    let mid = depths.len() / 2;
    let (_, median, _) = depths.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let z_med = *median;
    let [fx, fy, cx, cy] = img.intrinsics;
    let side_px = cfg.window_m as f32 * fx / z_med;
    let step = side_px / GRID as f32;
    let origin_u = mean_u as f32 - (GRID as f32 / 2.0 - 0.5) * step;
    let origin_v = mean_v as f32 - (GRID as f32 / 2.0 - 0.5) * step;
    let fill = cfg.invalid_fill_depth_m as f32;
    let (w, h) = (img.width as i64, img.height as i64);
    let mut target_cells = 0u32;
    for r in 0..GRID {
        let vf = origin_v + r as f32 * step;
        let vi = vf.round() as i64;
        for c in 0..GRID {
            let cell = r * GRID + c;
            let uf = origin_u + c as f32 * step;
            let ui = uf.round() as i64;
            let mut valid = false;
            let mut is_target = false;
            let (mut x, mut y, mut z) = (0.0, 0.0, fill);
            if ui >= 0 && vi >= 0 && ui < w && vi < h {
                let i = vi as usize * img.width + ui as usize;
                let d = img.depth.depth_m(i);
                if valid_depth(d, cfg) {
                    valid = true;
                    is_target = img.mask[i] == t;
                    x = (ui as f32 - cx) / fx * d;
                    y = (vi as f32 - cy) / fy * d;
                    z = d;
                }
            }
            out.data[cell] = x;
            out.data[GRID_CELLS + cell] = y;
            out.data[2 * GRID_CELLS + cell] = z;
            out.data[3 * GRID_CELLS + cell] = if is_target { 1.0 } else { 0.0 };
            out.valid[cell] = valid as u8;
            target_cells += is_target as u32;
        }
    }
    if target_cells == 0 {
        return Err(RejectReason::NoValidDepth);
    }
    out.grid_to_pixel = GridToPixel {
        origin_u,
        origin_v,
        step_px: step,
        reserved: 0.0,
    };
    out.target_id = img.target_id;
    out.target_cells = target_cells;
    out.mode = 1;
    Ok(())
}

/// Crop in the configured mode; also copies the frame's intrinsics into the tensor.
pub fn crop<D: DepthMetres>(
    img: &ImageView<D>,
    cfg: &CropConfig,
    scratch: &mut CropScratch,
    out: &mut CropTensor,
) -> Result<(), RejectReason> {
    out.intrinsics = img.intrinsics;
    out.reserved = 0;
    match cfg.mode {
        CropMode::Original => crop_original(img, out),
        CropMode::Metric => crop_metric(img, cfg, scratch, out),
    }
}

/// The crop stage: camera frame in, tensor out.
pub struct CropStage {
    cfg: CropConfig,
    scratch: CropScratch,
}

impl CropStage {
    /// Preallocate for the largest frame.
    pub fn new(cfg: CropConfig) -> Self {
        Self {
            cfg,
            scratch: CropScratch::new(),
        }
    }
}

impl Stage for CropStage {
    type Input = CameraFrame;
    type Output = CropTensor;

    fn process(
        &mut self,
        _h: &FrameHeader,
        input: &CameraFrame,
        out: &mut CropTensor,
    ) -> Result<(), RejectReason> {
        out.joint_positions_rad = input.joint_positions_rad;
        crop(
            &ImageView::of_frame(input),
            &self.cfg,
            &mut self.scratch,
            out,
        )
    }

    fn reject(&mut self, _h: &FrameHeader, _r: RejectReason, out: &mut CropTensor) {
        out.target_cells = 0;
    }
}
