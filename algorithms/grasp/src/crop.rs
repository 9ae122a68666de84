//! Crop: deproject the depth image and cut the window around the target into the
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

use dynamo_contract::{
    CameraFrame, CropTensor, GridToPixel, RejectReason, COLOUR_CHANNELS, GRID, GRID_CELLS,
    TENSOR_CHANNELS,
};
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
    /// The raw integer counts and unit, when the depth is stored that way (fast paths).
    fn as_counts(&self) -> Option<(&[u16], f32)> {
        None
    }
}

impl<D: DepthMetres> DepthMetres for &D {
    #[inline]
    fn depth_m(&self, i: usize) -> f32 {
        (**self).depth_m(i)
    }
    fn as_counts(&self) -> Option<(&[u16], f32)> {
        (**self).as_counts()
    }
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
    fn as_counts(&self) -> Option<(&[u16], f32)> {
        Some((self.counts, self.unit_m))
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
        let m = f.meta();
        Self {
            width: m.width as usize,
            height: m.height as usize,
            intrinsics: [m.fx, m.fy, m.cx, m.cy],
            depth: CountsDepth {
                counts: f.depth_pixels(),
                unit_m: m.depth_unit_m,
            },
            mask: f.mask_pixels(),
            target_id: m.target_id,
        }
    }
}

/// Scratch buffers, allocated once at start-up.
pub struct CropScratch {
    target_depths: Vec<f32>,
    depth_histogram: Vec<u32>,
}

impl Default for CropScratch {
    fn default() -> Self {
        Self::new()
    }
}

/// Pixels [`CropScratch::new`] reserves for: the default camera capacity, 1280x800.
pub const DEFAULT_SCRATCH_PIXELS: usize = 1280 * 800;

impl CropScratch {
    /// Buffers for frames up to 1280x800 (larger ones grow them: tools only).
    pub fn new() -> Self {
        Self::with_capacity(DEFAULT_SCRATCH_PIXELS)
    }

    /// Buffers for frames of up to `max_pixels` pixels.
    pub fn with_capacity(max_pixels: usize) -> Self {
        Self {
            target_depths: Vec::with_capacity(max_pixels),
            depth_histogram: vec![0; u16::MAX as usize + 1],
        }
    }
}

#[inline]
fn valid_depth(z: f32, cfg: &CropConfig) -> bool {
    z.is_finite() && z > 0.0 && (z as f64) >= cfg.min_depth_m && (z as f64) <= cfg.max_depth_m
}

/// Target pixel statistics: count, mean column, mean row (f64, as numpy computes them).
fn target_centroid<D: DepthMetres>(img: &ImageView<D>) -> Option<(usize, f64, f64)> {
    // 0 is the background: never a target.
    if img.target_id == 0 || img.target_id > 255 {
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

/// Target centroid and median valid depth, for any depth source (select, no sort).
fn target_stats_generic<D: DepthMetres>(
    img: &ImageView<D>,
    cfg: &CropConfig,
    scratch: &mut CropScratch,
) -> Result<(f64, f64, f32), RejectReason> {
    let (_, mean_u, mean_v) = target_centroid(img).ok_or(RejectReason::TargetAbsent)?;
    let t = img.target_id as u8;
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
    Ok((mean_u, mean_v, *median))
}

/// True if any byte of `word` equals the byte broadcast in `pattern` (SWAR zero-byte test).
#[inline]
fn word_has_byte(word: u64, pattern: u64) -> bool {
    let x = word ^ pattern;
    (x.wrapping_sub(0x0101_0101_0101_0101) & !x & 0x8080_8080_8080_8080) != 0
}

/// The same statistics in one pass for integer depth: mask words without the target are
/// skipped 8 pixels at a time, and the median comes from a histogram of depth counts (exact,
/// since counts are integers), so no per-pixel sort or select is needed.
fn target_stats_counts<D: DepthMetres>(
    img: &ImageView<D>,
    counts: &[u16],
    unit_m: f32,
    cfg: &CropConfig,
    scratch: &mut CropScratch,
) -> Result<(f64, f64, f32), RejectReason> {
    if img.target_id == 0 || img.target_id > 255 {
        return Err(RejectReason::TargetAbsent);
    }
    let t = img.target_id as u8;
    let pattern = u64::from_ne_bytes([t; 8]);
    let lo = ((cfg.min_depth_m / unit_m as f64).ceil().max(1.0)) as u32;
    let hi = ((cfg.max_depth_m / unit_m as f64)
        .floor()
        .min(u16::MAX as f64)) as u32;
    let hist = &mut scratch.depth_histogram;
    let (mut n, mut su, mut sv, mut valid) = (0u64, 0u64, 0u64, 0u32);
    let (mut cmin, mut cmax) = (u32::MAX, 0u32);
    let w = img.width;
    for v in 0..img.height {
        let row = &img.mask[v * w..(v + 1) * w];
        let drow = &counts[v * w..(v + 1) * w];
        let mut u = 0;
        while u < w {
            if u + 8 <= w {
                let word = u64::from_ne_bytes(row[u..u + 8].try_into().expect("8 bytes"));
                if !word_has_byte(word, pattern) {
                    u += 8;
                    continue;
                }
            }
            let end = (u + 8).min(w);
            for k in u..end {
                if row[k] == t {
                    n += 1;
                    su += k as u64;
                    sv += v as u64;
                    let c = drow[k] as u32;
                    if c >= lo && c <= hi {
                        hist[c as usize] += 1;
                        valid += 1;
                        cmin = cmin.min(c);
                        cmax = cmax.max(c);
                    }
                }
            }
            u = end;
        }
    }
    if n == 0 {
        return Err(RejectReason::TargetAbsent);
    }
    if valid == 0 {
        return Err(RejectReason::NoValidDepth);
    }
    // The element at index valid/2 of the sorted depths, as the select above picks it.
    let mid = valid / 2;
    let mut cum = 0u32;
    let mut median = cmax;
    for c in cmin..=cmax {
        cum += hist[c as usize];
        if cum > mid {
            median = c;
            break;
        }
    }
    hist[cmin as usize..=cmax as usize].fill(0);
    Ok((
        su as f64 / n as f64,
        sv as f64 / n as f64,
        median as f32 * unit_m,
    ))
}

/// The grid columns' image columns (-1 = outside) and ray directions, and the range of grid
/// columns inside the image.
struct ColumnMap<'a> {
    u: &'a [i64; GRID],
    nx: &'a [f32; GRID],
    inside: std::ops::Range<usize>,
}

/// One grid row of the tensor's planes.
struct GridRow<'a> {
    xs: &'a mut [f32],
    ys: &'a mut [f32],
    zs: &'a mut [f32],
    ms: &'a mut [f32],
    vs: &'a mut [u8],
}

impl GridRow<'_> {
    /// Cells without a surface: x = y = 0, z = `fill`, mask 0, not valid.
    fn fill_invalid(&mut self, cells: std::ops::Range<usize>, fill: f32) {
        self.xs[cells.clone()].fill(0.0);
        self.ys[cells.clone()].fill(0.0);
        self.zs[cells.clone()].fill(fill);
        self.ms[cells.clone()].fill(0.0);
        self.vs[cells].fill(0);
    }

    /// The row's cells inside the image; `surface(k)` is the depth at image column `k` of
    /// this row when valid. Returns the row's target cells.
    fn gather(
        &mut self,
        cols: &ColumnMap,
        ny: f32,
        mask_row: &[u8],
        target: u8,
        fill: f32,
        surface: impl Fn(usize) -> Option<f32>,
    ) -> u32 {
        // Zipped slices, not indices: no bounds check per cell, and the selects below compile
        // to blends rather than branches.
        let r = cols.inside.clone();
        let cells = cols.u[r.clone()]
            .iter()
            .zip(&cols.nx[r.clone()])
            .zip(self.xs[r.clone()].iter_mut())
            .zip(self.ys[r.clone()].iter_mut())
            .zip(self.zs[r.clone()].iter_mut())
            .zip(self.ms[r.clone()].iter_mut())
            .zip(self.vs[r].iter_mut());
        let mut n = 0;
        for ((((((&u, &nx), x), y), z), m), v) in cells {
            let k = u as usize;
            let depth = surface(k);
            let ok = depth.is_some();
            let d = depth.unwrap_or(0.0);
            let is_target = ok & (mask_row[k] == target);
            *x = if ok { nx * d } else { 0.0 };
            *y = if ok { ny * d } else { 0.0 };
            *z = if ok { d } else { fill };
            *m = if is_target { 1.0 } else { 0.0 };
            *v = ok as u8;
            n += is_target as u32;
        }
        n
    }
}

/// The depth counts [`valid_depth`] accepts at `unit_m` (> 0): a range, since count x unit
/// only grows with the count, found by bisection on the very test so both agree exactly.
fn valid_count_range(unit_m: f32, cfg: &CropConfig) -> std::ops::Range<u32> {
    let depth = |c: u32| c as f32 * unit_m;
    let near_enough = |c: u32| {
        let z = depth(c);
        z > 0.0 && (z as f64) >= cfg.min_depth_m
    };
    let not_too_far = |c: u32| {
        let z = depth(c);
        z.is_finite() && (z as f64) <= cfg.max_depth_m
    };
    let start = first_true(near_enough);
    let end = first_true(|c| !not_too_far(c));
    start..end.max(start)
}

/// The least count in 0..=65535 at which `pred` (false then true) holds; 65536 if none.
fn first_true(pred: impl Fn(u32) -> bool) -> u32 {
    let (mut lo, mut hi) = (0u32, u16::MAX as u32 + 1);
    while lo < hi {
        let mid = (lo + hi) / 2;
        if pred(mid) {
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    lo
}

/// The metric crop (see the module docs).
pub fn crop_metric<D: DepthMetres>(
    img: &ImageView<D>,
    cfg: &CropConfig,
    scratch: &mut CropScratch,
    out: &mut CropTensor,
) -> Result<(), RejectReason> {
    let (mean_u, mean_v, z_med) = match img.depth.as_counts() {
        Some((counts, unit)) => target_stats_counts(img, counts, unit, cfg, scratch)?,
        None => target_stats_generic(img, cfg, scratch)?,
    };
    let t = img.target_id as u8;
    let [fx, fy, cx, cy] = img.intrinsics;
    let side_px = cfg.window_m as f32 * fx / z_med;
    let step = side_px / GRID as f32;
    let origin_u = mean_u as f32 - (GRID as f32 / 2.0 - 0.5) * step;
    let origin_v = mean_v as f32 - (GRID as f32 / 2.0 - 0.5) * step;
    let fill = cfg.invalid_fill_depth_m as f32;
    let (w, h) = (img.width as i64, img.height as i64);
    // The grid is axis-aligned: each column maps to one image column and each row to one image
    // row, so the nearest-pixel rounding and the ray directions are computed 2 x 256 times,
    // not per cell. Index -1 = outside the image.
    let mut col_u = [-1i64; GRID];
    let mut col_nx = [0f32; GRID];
    for c in 0..GRID {
        let ui = (origin_u + c as f32 * step).round() as i64;
        if ui >= 0 && ui < w {
            col_u[c] = ui;
            col_nx[c] = (ui as f32 - cx) / fx;
        }
    }
    // The columns inside the image are contiguous (u grows with the column).
    let first_in = col_u.iter().position(|&u| u >= 0).unwrap_or(GRID);
    let end_in = col_u
        .iter()
        .rposition(|&u| u >= 0)
        .map_or(first_in, |c| c + 1);
    let cols = ColumnMap {
        u: &col_u,
        nx: &col_nx,
        inside: first_in..end_in,
    };
    // Integer depth: validity is a range of counts, tested without floating point.
    let counts = img
        .depth
        .as_counts()
        .filter(|&(_, unit)| unit.is_finite() && unit > 0.0)
        .map(|(counts, unit)| (counts, unit, valid_count_range(unit, cfg)));
    let (x_plane, rest) = out.data.split_at_mut(GRID_CELLS);
    let (y_plane, rest) = rest.split_at_mut(GRID_CELLS);
    let (z_plane, rest) = rest.split_at_mut(GRID_CELLS);
    let mask_plane = &mut rest[..GRID_CELLS];
    let rows = x_plane
        .chunks_exact_mut(GRID)
        .zip(y_plane.chunks_exact_mut(GRID))
        .zip(z_plane.chunks_exact_mut(GRID))
        .zip(mask_plane.chunks_exact_mut(GRID))
        .zip(out.valid.chunks_exact_mut(GRID));
    let mut target_cells = 0u32;
    for (r, ((((xs, ys), zs), ms), vs)) in rows.enumerate() {
        let mut row = GridRow { xs, ys, zs, ms, vs };
        let vi = (origin_v + r as f32 * step).round() as i64;
        if vi < 0 || vi >= h {
            row.fill_invalid(0..GRID, fill);
            continue;
        }
        let ny = (vi as f32 - cy) / fy;
        let base = vi as usize * img.width;
        let mask_row = &img.mask[base..base + img.width];
        row.fill_invalid(0..cols.inside.start, fill);
        row.fill_invalid(cols.inside.end..GRID, fill);
        target_cells += match counts {
            Some((counts, unit, ref valid)) => {
                let depth_row = &counts[base..base + img.width];
                row.gather(&cols, ny, mask_row, t, fill, |k| {
                    let count = depth_row[k] as u32;
                    valid.contains(&count).then_some(count as f32 * unit)
                })
            }
            None => row.gather(&cols, ny, mask_row, t, fill, |k| {
                Some(img.depth.depth_m(base + k)).filter(|&d| valid_depth(d, cfg))
            }),
        };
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
    out.colour = 0;
    match cfg.mode {
        CropMode::Original => crop_original(img, out),
        CropMode::Metric => crop_metric(img, cfg, scratch, out),
    }
}

/// The colour channels (DYNAMO-GRASP RGB): each cell's r, g, b in 0..1 from the RGB8 pixel
/// nearest its grid-to-pixel centre, in channels 4..7 of `out` (after a crop: the mapping is
/// the crop's), `out.colour = 1`; without `rgb` (a frame without colour) only `out.colour = 0`
/// (the channels are left as they are: a depth-only pipeline does not clear 0.75 MiB a frame
/// that nothing reads). `rgb` is aligned to depth, `width` x `height` pixels, 3 bytes each.
pub fn fill_colour(rgb: Option<&[u8]>, width: usize, height: usize, out: &mut CropTensor) {
    let Some(rgb) = rgb.filter(|c| c.len() >= width * height * 3 && width > 0 && height > 0) else {
        out.colour = 0;
        return;
    };
    let map = out.grid_to_pixel;
    for row in 0..GRID {
        for col in 0..GRID {
            let (u, v) = map.pixel(row as f32, col as f32);
            let u = (u.round().max(0.0) as usize).min(width - 1);
            let v = (v.round().max(0.0) as usize).min(height - 1);
            let p = 3 * (v * width + u);
            let cell = row * GRID + col;
            for c in 0..COLOUR_CHANNELS {
                out.data[(TENSOR_CHANNELS + c) * GRID_CELLS + cell] = rgb[p + c] as f32 / 255.0;
            }
        }
    }
    out.colour = 1;
}

/// How far beyond its limits a joint position at exposure may read, radians (encoder and
/// rounding slack; anything further is not this arm).
pub const JOINT_LIMIT_MARGIN_RAD: f64 = 0.05;

/// The crop step of a decision: the joint state at exposure checked against the arm's
/// limits, then [`crop`] with scratch buffers allocated once.
pub struct CropStep {
    cfg: CropConfig,
    scratch: CropScratch,
    joint_min_rad: [f64; 6],
    joint_max_rad: [f64; 6],
    max_pixels: usize,
    segmenter: Option<crate::segment::Segmenter>,
}

impl CropStep {
    /// The crop of a configuration: buffers for the camera edge's capacity
    /// (`camera.max_width * camera.max_height` pixels; larger frames are rejected, so the hot
    /// path never grows a buffer), joint positions at exposure checked against the arm's
    /// limits plus [`JOINT_LIMIT_MARGIN_RAD`], and with `segment.mode = "depth"` the built-in
    /// segmentation in place of the frame's mask.
    pub fn new(cfg: &dynamo_rt_config::Config) -> Self {
        let max_pixels = cfg.camera.max_width * cfg.camera.max_height;
        let limits = cfg.robot.position_limits_rad();
        Self {
            cfg: cfg.crop.clone(),
            scratch: CropScratch::with_capacity(max_pixels),
            joint_min_rad: limits.0,
            joint_max_rad: limits.1,
            max_pixels,
            segmenter: (cfg.segment.mode == dynamo_rt_config::SegmentMode::Depth)
                .then(|| crate::segment::Segmenter::new(cfg, max_pixels)),
        }
    }

    /// With the built-in segmentation: the last frame's mask (`pixels` long), its target id
    /// and number of segments.
    pub fn segmentation(&self, pixels: usize) -> Option<(&[u8], u32, usize)> {
        let seg = self.segmenter.as_ref()?;
        let (target, segments) = seg.last_target()?;
        Some((seg.mask(pixels), target, segments))
    }

    /// Crop camera frame `f` (validated) with its colour, if it has one ([`fill_colour`]):
    /// what the crop stage runs on every frame.
    pub fn run_frame(&mut self, f: &CameraFrame, out: &mut CropTensor) -> Result<(), RejectReason> {
        self.run(&ImageView::of_frame(f), &f.meta().joint_positions_rad, out)?;
        let m = f.meta();
        fill_colour(f.colour_pixels(), m.width as usize, m.height as usize, out);
        Ok(())
    }

    /// Crop `img`, taken at joint state `joints_rad`, into `out` (which carries the joints on).
    pub fn run<D: DepthMetres>(
        &mut self,
        img: &ImageView<D>,
        joints_rad: &[f64; 6],
        out: &mut CropTensor,
    ) -> Result<(), RejectReason> {
        if img.width * img.height > self.max_pixels {
            return Err(RejectReason::FrameTooLarge);
        }
        let within_limits = joints_rad
            .iter()
            .zip(self.joint_min_rad.iter().zip(&self.joint_max_rad))
            .all(|(q, (lo, hi))| {
                *q >= lo - JOINT_LIMIT_MARGIN_RAD && *q <= hi + JOINT_LIMIT_MARGIN_RAD
            });
        if !within_limits {
            return Err(RejectReason::BadJointState);
        }
        out.joint_positions_rad = *joints_rad;
        match &mut self.segmenter {
            None => crop(img, &self.cfg, &mut self.scratch, out),
            Some(seg) => {
                let target_id = seg.run(img, joints_rad)?;
                let segmented = ImageView {
                    width: img.width,
                    height: img.height,
                    intrinsics: img.intrinsics,
                    depth: &img.depth,
                    mask: seg.mask(img.width * img.height),
                    target_id,
                };
                crop(&segmented, &self.cfg, &mut self.scratch, out)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dynamo_contract::boxed_zeroed;

    #[test]
    fn colour_channels_sample_each_cells_pixel() {
        let mut t: Box<CropTensor> = dynamo_contract::boxed_zeroed();
        t.grid_to_pixel = GridToPixel {
            origin_u: 10.0,
            origin_v: 20.0,
            step_px: 2.0,
            reserved: 0.0,
        };
        let (w, h) = (600usize, 600usize);
        // r = u % 256, g = v % 256, b = 7.
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| [(i % w) as u8, (i / w) as u8, 7])
            .collect();
        fill_colour(Some(&rgb), w, h, &mut t);
        assert_eq!(t.colour, 1);
        let at = |c: usize, row: usize, col: usize| {
            t.data[(TENSOR_CHANNELS + c) * GRID_CELLS + row * GRID + col]
        };
        for (row, col) in [(0usize, 0usize), (3, 5), (255, 255), (100, 17)] {
            let (u, v) = (10 + 2 * col, 20 + 2 * row);
            assert_eq!(at(0, row, col), (u % 256) as f32 / 255.0);
            assert_eq!(at(1, row, col), (v % 256) as f32 / 255.0);
            assert_eq!(at(2, row, col), 7.0 / 255.0);
        }
        // No colour (or too short a plane): flagged off.
        fill_colour(None, w, h, &mut t);
        assert_eq!(t.colour, 0);
        fill_colour(Some(&rgb[..10]), w, h, &mut t);
        assert_eq!(t.colour, 0);
    }

    /// A 640x480 frame: background wall at 0.9 m, a target box (id 7) at 0.5-0.56 m with a
    /// depth ramp, a hole of invalid pixels and some dropout.
    fn frame() -> (Vec<u16>, Vec<u8>) {
        let (w, h) = (640, 480);
        let mut d = vec![(0.9 / 0.00025) as u16; w * h];
        let mut m = vec![0u8; w * h];
        for v in 150..330 {
            for u in 200..420 {
                let z = 0.5 + 0.06 * (u - 200) as f32 / 220.0;
                d[v * w + u] = (z / 0.00025) as u16;
                m[v * w + u] = 7;
            }
        }
        for v in 200..210 {
            for u in 250..260 {
                d[v * w + u] = 0;
            }
        }
        for i in (0..w * h).step_by(97) {
            d[i] = 0;
        }
        (d, m)
    }

    #[test]
    fn counts_fast_path_equals_generic_path() {
        let (d, m) = frame();
        let metres: Vec<f32> = d.iter().map(|&c| c as f32 * 0.00025).collect();
        let cfg = CropConfig::default();
        let mut scratch = CropScratch::new();
        let view_c = ImageView {
            width: 640,
            height: 480,
            intrinsics: [500.0, 500.0, 320.0, 240.0],
            depth: CountsDepth {
                counts: &d,
                unit_m: 0.00025,
            },
            mask: &m,
            target_id: 7,
        };
        let view_m = ImageView {
            width: 640,
            height: 480,
            intrinsics: [500.0, 500.0, 320.0, 240.0],
            depth: MetresDepth(&metres),
            mask: &m,
            target_id: 7,
        };
        let mut a = boxed_zeroed::<CropTensor>();
        let mut b = boxed_zeroed::<CropTensor>();
        crop_metric(&view_c, &cfg, &mut scratch, &mut a).unwrap();
        crop_metric(&view_m, &cfg, &mut scratch, &mut b).unwrap();
        assert_eq!(a.grid_to_pixel, b.grid_to_pixel);
        assert_eq!(a.data[..], b.data[..]);
        assert_eq!(a.valid[..], b.valid[..]);
        // Twice in a row (the histogram is cleared between frames).
        crop_metric(&view_c, &cfg, &mut scratch, &mut b).unwrap();
        assert_eq!(a.data[..], b.data[..]);
        // Window: 0.30 m at the median depth (~0.53 m) with fx = 500 -> ~283 px, 1.1 px/cell.
        let step = a.grid_to_pixel.step_px;
        assert!(
            (step - 0.30 * 500.0 / 0.53 / 256.0).abs() < 0.02,
            "step {step}"
        );
        // Invalid cells are never surfaces: mask 0, filled depth.
        for cell in 0..GRID_CELLS {
            if a.valid[cell] == 0 {
                assert_eq!(a.data[3 * GRID_CELLS + cell], 0.0);
                assert_eq!(
                    a.data[2 * GRID_CELLS + cell],
                    cfg.invalid_fill_depth_m as f32
                );
            }
        }
        assert!(a.target_cells > 20_000);
    }

    #[test]
    fn the_valid_count_range_is_exactly_the_counts_valid_depth_accepts() {
        // Units of real cameras (L515 0.25 mm, D4xx 1 mm, 0.1 mm) and odd ones; the bounds
        // where count x unit lands on min_depth_m or max_depth_m must agree to the count.
        for unit in [0.00025f32, 0.001, 0.0001, 0.000_123_4, 0.05, 1.0e-6] {
            for (min, max) in [(0.1, 2.0), (0.25, 1.5), (0.0, 100.0), (1.0, 0.5)] {
                let cfg = CropConfig {
                    min_depth_m: min,
                    max_depth_m: max,
                    ..CropConfig::default()
                };
                let range = valid_count_range(unit, &cfg);
                for c in 0..=u16::MAX as u32 {
                    assert_eq!(
                        range.contains(&c),
                        valid_depth(c as f32 * unit, &cfg),
                        "unit {unit} min {min} max {max} count {c} range {range:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_window_over_the_image_edge_is_the_same_from_counts_and_metres() {
        // The target against the top-left corner: rows and columns of the window fall outside.
        let (w, h) = (640usize, 480usize);
        let mut d = vec![(0.9 / 0.00025) as u16; w * h];
        let mut m = vec![0u8; w * h];
        for v in 0..60 {
            for u in 0..80 {
                d[v * w + u] = ((0.45 + 0.001 * u as f32) / 0.00025) as u16;
                m[v * w + u] = 3;
            }
        }
        let metres: Vec<f32> = d.iter().map(|&c| c as f32 * 0.00025).collect();
        let cfg = CropConfig::default();
        let mut scratch = CropScratch::new();
        let view_c = ImageView {
            width: w,
            height: h,
            intrinsics: [500.0, 500.0, 320.0, 240.0],
            depth: CountsDepth {
                counts: &d,
                unit_m: 0.00025,
            },
            mask: &m,
            target_id: 3,
        };
        let view_m = ImageView {
            width: w,
            height: h,
            intrinsics: view_c.intrinsics,
            depth: MetresDepth(&metres),
            mask: &m,
            target_id: 3,
        };
        let mut a = boxed_zeroed::<CropTensor>();
        let mut b = boxed_zeroed::<CropTensor>();
        // Stale contents must not survive in the cells outside the image.
        a.data.fill(7.0);
        a.valid.fill(1);
        crop_metric(&view_c, &cfg, &mut scratch, &mut a).unwrap();
        crop_metric(&view_m, &cfg, &mut scratch, &mut b).unwrap();
        assert_eq!(a.data[..4 * GRID_CELLS], b.data[..4 * GRID_CELLS]);
        assert_eq!(a.valid[..], b.valid[..]);
        assert_eq!(a.target_cells, b.target_cells);
        // Cell (0, 0) lies left of and above the image: no surface, the fill depth.
        assert!(a.grid_to_pixel.origin_u < -0.5 && a.grid_to_pixel.origin_v < -0.5);
        assert_eq!(a.valid[0], 0);
        assert_eq!(a.data[0], 0.0);
        assert_eq!(a.data[2 * GRID_CELLS], cfg.invalid_fill_depth_m as f32);
        assert_eq!(a.data[3 * GRID_CELLS], 0.0);
    }

    #[test]
    fn absent_target_and_empty_depth_are_rejected() {
        let (d, m) = frame();
        let cfg = CropConfig::default();
        let mut scratch = CropScratch::new();
        let mut t = boxed_zeroed::<CropTensor>();
        let view = ImageView {
            width: 640,
            height: 480,
            intrinsics: [500.0, 500.0, 320.0, 240.0],
            depth: CountsDepth {
                counts: &d,
                unit_m: 0.00025,
            },
            mask: &m,
            target_id: 9,
        };
        assert_eq!(
            crop_metric(&view, &cfg, &mut scratch, &mut t),
            Err(RejectReason::TargetAbsent)
        );
        let zeros = vec![0u16; d.len()];
        let view = ImageView {
            depth: CountsDepth {
                counts: &zeros,
                unit_m: 0.00025,
            },
            target_id: 7,
            ..view
        };
        assert_eq!(
            crop_metric(&view, &cfg, &mut scratch, &mut t),
            Err(RejectReason::NoValidDepth)
        );
        assert_eq!(
            crop_original(&view, &mut t),
            Err(RejectReason::NoValidDepth)
        );
    }
}
