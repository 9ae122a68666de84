//! DexNet-3.0-style analytic seal quality: the suction deformation score S_deform.
//!
//! For a contact point p and an approach axis a (unit, into the surface), as the original
//! simulator computes it (FACTS.md sections 1 and 3):
//! 1. eight rim points on a circle of the cup radius (20 mm) around p, every 45 deg, in the
//!    plane perpendicular to a;
//! 2. each rim point's *height*: where the line through it along a meets the target surface
//!    ([`RimSurface`]); no target there (the rim falls off the object) gives S = 0;
//! 3. `S = 1 - max_i min(1, |h_i - h_min| / cup_height)` ([`score_from_rim_heights`]).
//!
//! [`deform_score`] is that function; the pipeline and the simulator differ only in the
//! surface it measures. The pipeline's ([`TensorSurface`], on the crop tensor) finds the cell
//! under each rim point by a fixed-point search along a, matching a rim point that falls just
//! off the target to the nearest target point as the original does, then fits a plane to the
//! target points within `rim_fit_radius_m` (6 mm, ~170 cells at 1.1 m) and intersects the rim
//! line with it: one depth sample per rim point turns the camera's ~0.9 mm noise into a 0.06
//! deficit on a flat face, the local fit into ~0.01. Near an edge, where the window would
//! take in a second face, the window shrinks until the fitted plane passes through the 3x3
//! patch under the rim. The original's flexion check applies to the matches: their summed
//! lateral miss above 8 mm means no surface under the rim (S = 0); the DexNet-style scorer
//! also rejects approaches more than 30 deg from the optical axis. The simulator's surface
//! casts the rim rays onto the object's exact current geometry.
//!
//! The original measured S_deform with a camera in the gripper, along the gripper's axis at
//! that moment (the back camera's optical axis on arrival at its first pre-grasp, the axis
//! turned onto the measured normal at the second); [`seal_score_along`] along the same axes
//! reproduces its recorded scores on the shared sample frames
//! (`tests/seal_original_scenes.rs`). The pipeline scores along the approach it will
//! execute, a = -normal.
//!
//! The full map is computed at every target cell with the plane fits from the normal map's
//! summed-area tables (O(1) per rim point), each cell's fit computed once per frame and
//! shared by the cups whose rims land on it ([`RimPlanes`]); single candidates sum their
//! windows directly.
//!
//! The seal *scorer* ([`seal_map`], the DexNet 3.0 stand-in) multiplies S_deform with DexNet
//! 3.0's second criterion, resistance to the gravity wrench (thesis 3.2.1), in
//! SuctionNet-1Billion's form: the torque `m g d` of the target's weight about the contact,
//! with d the distance from the target's centre of mass (estimated as the centroid of its
//! visible points) to the suction axis, against the cup's limit `k r pi` (k = 15.6, r = 0.01
//! m): `W = clamp(1 - m g d / (k r pi), 0, 1)`. Without it, a curved target (S ~ 0.8
//! everywhere across a cylinder) leaves the scorer a flat plateau whose noisy maximum is an
//! arbitrary point; with it the quality peaks where DexNet's does, over the mass.

use crate::normals::{
    cell_size_at, centroid_from_moments, plane_from_moments, window_moments_direct, NormalMap,
};
use dynamo_contract::{CropTensor, GRID, GRID_CELLS};

/// Rim points on the cup circle.
pub const RIM_POINTS: usize = 8;
/// Largest summed lateral miss of the rim contacts, metres.
pub const MAX_LATERAL_SUM_M: f32 = 0.008;
/// Fixed-point refinements of each rim projection.
const REFINE_STEPS: usize = 2;
/// Largest half-size of a rim fit window, cells.
const MAX_FIT_HALF: usize = 8;
/// Below this |n . a| the fitted plane is too steep to intersect; the sample's own height is
/// used.
const MIN_FIT_COS: f64 = 0.5;
/// A fitted plane further than this from the centroid of the 3x3 patch under the rim took in
/// a second face: the window shrinks, metres (about eight sigma of the patch's mean at the
/// camera's 0.9 mm noise).
const MAX_FIT_OFFSET_M: f64 = 0.0025;

/// SuctionNet-1Billion's suction-cup torque limit `k r pi`, newton metres.
pub const WRENCH_LIMIT_NM: f32 = 15.6 * 0.01 * std::f32::consts::PI;

/// Seal-model parameters.
#[derive(Debug, Clone, Copy)]
pub struct SealParams {
    /// Cup radius, metres.
    pub cup_radius_m: f32,
    /// Cup height, metres (normalises the rim's height spread).
    pub cup_height_m: f32,
    /// Cosine of the largest approach angle to the optical axis.
    pub min_cos_optical: f32,
    /// Radius of the plane fit giving each rim height, metres.
    pub rim_fit_radius_m: f32,
    /// Assumed target mass for the scorer's gravity-wrench term, kg (0 = none).
    pub wrench_mass_kg: f32,
}

impl SealParams {
    /// From the inference and tool configs.
    pub fn new(infer: &dynamo_rt_config::InferConfig, tool: &dynamo_rt_config::ToolConfig) -> Self {
        Self {
            cup_radius_m: tool.cup_radius_m as f32,
            cup_height_m: tool.cup_height_m as f32,
            min_cos_optical: (infer.max_approach_angle_deg.to_radians() as f32).cos(),
            rim_fit_radius_m: infer.rim_fit_radius_m as f32,
            wrench_mass_kg: infer.wrench_mass_kg as f32,
        }
    }

    /// From the whole configuration.
    pub fn from_config(cfg: &dynamo_rt_config::Config) -> Self {
        Self::new(&cfg.infer, &cfg.tool)
    }
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn normalize(a: [f32; 3]) -> [f32; 3] {
    let n = dot(a, a).sqrt();
    scale(a, 1.0 / n)
}

/// An orthonormal tangent basis (t1, t2) for a unit normal.
pub fn tangent_basis(n: [f32; 3]) -> ([f32; 3], [f32; 3]) {
    let helper = if n[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let t1 = normalize(cross(n, helper));
    let t2 = cross(n, t1);
    (t1, t2)
}

/// The eight rim points of a cup at `p` approaching along `a` (unit).
pub fn rim_points(p: [f32; 3], a: [f32; 3], cup_radius_m: f32) -> [[f32; 3]; RIM_POINTS] {
    let (t1, t2) = tangent_basis(a);
    std::array::from_fn(|k| {
        let ang = k as f32 * std::f32::consts::TAU / RIM_POINTS as f32;
        let (s, c) = ang.sin_cos();
        add(
            p,
            add(scale(t1, c * cup_radius_m), scale(t2, s * cup_radius_m)),
        )
    })
}

/// Where the line through a rim point along the approach meets the target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RimContact {
    /// Distance along the approach from the rim point to the surface, metres (the rim
    /// point's height; only differences between rim points matter).
    pub height_m: f32,
    /// How far sideways of the rim line the measured surface point lies, metres.
    pub lateral_miss_m: f32,
}

/// A target surface the cup's rim is measured on.
pub trait RimSurface {
    /// The contact of the line `rim + t a`; `None` when there is no target surface under it.
    fn contact(&mut self, rim: [f32; 3], a: [f32; 3]) -> Option<RimContact>;
}

/// S_deform of a cup at `p` approaching along `a` (unit, into the surface) on `surface`.
/// 0 = no seal.
pub fn deform_score(
    surface: &mut impl RimSurface,
    p: [f32; 3],
    a: [f32; 3],
    params: &SealParams,
) -> f32 {
    let mut heights = [0.0f32; RIM_POINTS];
    let mut lateral_sum = 0.0f32;
    for (h, rim) in heights
        .iter_mut()
        .zip(rim_points(p, a, params.cup_radius_m))
    {
        let Some(c) = surface.contact(rim, a) else {
            return 0.0;
        };
        *h = c.height_m;
        lateral_sum += c.lateral_miss_m;
    }
    if lateral_sum.is_nan() || lateral_sum > MAX_LATERAL_SUM_M {
        return 0.0;
    }
    score_from_rim_heights(&heights, params.cup_height_m)
}

/// `S = 1 - max_i min(1, |h_i - h_min| / cup_height)` from the rim contacts' heights along
/// the approach (metres).
pub fn score_from_rim_heights(heights: &[f32; RIM_POINTS], cup_height_m: f32) -> f32 {
    let h_min = heights.iter().copied().fold(f32::INFINITY, f32::min);
    let worst = heights
        .iter()
        .map(|h| ((h - h_min).abs() / cup_height_m).min(1.0))
        .fold(0.0f32, f32::max);
    if worst.is_nan() {
        return 0.0;
    }
    (1.0 - worst).clamp(0.0, 1.0)
}

/// The gravity-wrench resistance of a suction axis through `p` along `a` for a centre of
/// mass at `com` (see the module docs).
pub fn wrench_resistance(p: [f32; 3], a: [f32; 3], com: [f32; 3], mass_kg: f32) -> f32 {
    if mass_kg <= 0.0 {
        return 1.0;
    }
    let d = sub(com, p);
    let off = sub(d, scale(a, dot(d, a)));
    let dist = dot(off, off).sqrt();
    (1.0 - mass_kg * 9.81 * dist / WRENCH_LIMIT_NM).clamp(0.0, 1.0)
}

/// The grid cell a camera-frame point projects to, if inside the grid.
#[inline]
fn cell_of_point(t: &CropTensor, q: [f32; 3]) -> Option<usize> {
    if q[2] <= 1e-6 {
        return None;
    }
    let [fx, fy, cx, cy] = t.intrinsics;
    let (u, v) = if t.mode == 0 {
        // Original mode: the tensor's x, y use the window centre as principal point.
        let g = &t.grid_to_pixel;
        let half = (GRID / 2) as f32;
        (
            g.origin_u + q[0] / q[2] * fx + half,
            g.origin_v + q[1] / q[2] * fy + half,
        )
    } else {
        (q[0] / q[2] * fx + cx, q[1] / q[2] * fy + cy)
    };
    let (row, col) = t.grid_to_pixel.cell(u, v);
    let (r, c) = (row.round(), col.round());
    if r < 0.0 || c < 0.0 || r >= GRID as f32 || c >= GRID as f32 {
        return None;
    }
    Some(r as usize * GRID + c as usize)
}

#[inline]
fn is_target_surface(t: &CropTensor, cell: usize) -> bool {
    t.valid[cell] != 0 && t.data[3 * GRID_CELLS + cell] > 0.5
}

/// The target surface cell nearest `cell` in the image within `radius` cells (`cell` itself
/// when it is one): the original matches each rim point to the nearest target point and lets
/// its flexion budget decide. Of equally near cells the first in row-major order; the scan
/// walks [`SNAP_OFFSETS`], nearest first, so it stops at the first target cell it meets.
fn nearest_target_cell(t: &CropTensor, cell: usize, radius: i32) -> Option<usize> {
    if is_target_surface(t, cell) {
        return Some(cell);
    }
    let (r0, c0) = ((cell / GRID) as i32, (cell % GRID) as i32);
    let farthest = 2 * radius * radius;
    for &(dr, dc) in SNAP_OFFSETS.iter() {
        let (dr, dc) = (dr as i32, dc as i32);
        if dr * dr + dc * dc > farthest {
            break;
        }
        let (r, c) = (r0 + dr, c0 + dc);
        if dr.abs() > radius
            || dc.abs() > radius
            || r < 0
            || c < 0
            || r >= GRID as i32
            || c >= GRID as i32
        {
            continue;
        }
        let k = r as usize * GRID + c as usize;
        if is_target_surface(t, k) {
            return Some(k);
        }
    }
    None
}

/// Cells in the square of half-size [`MAX_FIT_HALF`].
const SNAP_SQUARE: usize = (2 * MAX_FIT_HALF + 1) * (2 * MAX_FIT_HALF + 1);

/// The offsets (row, column) of the square of half-size [`MAX_FIT_HALF`], sorted by squared
/// distance, then row, then column: the order in which the first target cell met is the
/// nearest, the first in row-major order among the equally near.
const SNAP_OFFSETS: [(i8, i8); SNAP_SQUARE] = snap_offsets();

const fn snap_offsets() -> [(i8, i8); SNAP_SQUARE] {
    const fn key(o: (i8, i8)) -> (i32, i32, i32) {
        let (r, c) = (o.0 as i32, o.1 as i32);
        (r * r + c * c, r, c)
    }
    const fn before(a: (i32, i32, i32), b: (i32, i32, i32)) -> bool {
        a.0 < b.0 || (a.0 == b.0 && (a.1 < b.1 || (a.1 == b.1 && a.2 < b.2)))
    }
    let h = MAX_FIT_HALF as i32;
    let mut out = [(0i8, 0i8); SNAP_SQUARE];
    let mut n = 0;
    let mut r = -h;
    while r <= h {
        let mut c = -h;
        while c <= h {
            out[n] = (r as i8, c as i8);
            n += 1;
            c += 1;
        }
        r += 1;
    }
    // Insertion sort (a const fn has no sort).
    let mut i = 1;
    while i < SNAP_SQUARE {
        let mut j = i;
        while j > 0 && before(key(out[j]), key(out[j - 1])) {
            let tmp = out[j];
            out[j] = out[j - 1];
            out[j - 1] = tmp;
            j -= 1;
        }
        i += 1;
    }
    out
}

/// Where the plane fits' moments come from.
#[derive(Clone, Copy)]
pub enum FitMoments<'a> {
    /// The normal map's summed-area tables (computed on the same tensor).
    Tables(&'a NormalMap),
    /// Summed over each window on the spot (single candidates).
    Direct,
}

/// The crop tensor's target surface, measured with local plane fits (see the module docs).
pub struct TensorSurface<'a> {
    /// The tensor.
    pub tensor: &'a CropTensor,
    /// Where the fits' moments come from.
    pub moments: FitMoments<'a>,
    /// Fit radius, metres.
    pub fit_radius_m: f32,
    /// The frame's rim fits computed so far, reused (with [`FitMoments::Tables`] only).
    pub planes: Option<&'a mut RimPlanes>,
}

/// The plane fitted around one cell with the rim window it starts from, and how far it
/// passes from the 3x3 patch under the cell: everything of a rim contact that depends on the
/// cell alone, not on the rim line.
#[derive(Debug, Clone, Copy, Default)]
struct RimFit {
    /// The window's half-size, cells.
    half: u32,
    /// Whether the window's points fit a plane (`centroid` and `normal` are valid).
    fitted: bool,
    centroid: [f64; 3],
    normal: [f64; 3],
    /// The plane's signed distance from the patch's centroid, metres.
    patch_offset_m: f64,
}

/// The rim fits of one tensor's summed-area tables, each computed once per frame.
///
/// A full seal map measures every target cell's rim at eight points, and each lands on a
/// target cell whose window fit (an eigen-solve) does not depend on the rim line. Adjacent
/// cups share those cells, so the map computed each fit about eight times; with this memo
/// once. It is tied to the tables it was filled from ([`NormalMap::tables_id`]): a new
/// frame's tables start it afresh, with no reset to forget. Allocated at start-up (about 4
/// MiB), by the stages that score whole maps.
pub struct RimPlanes {
    /// The tables the fits belong to (0: none yet).
    tables_id: u64,
    /// Fits stamped with this generation are this frame's.
    generation: u32,
    stamp: Vec<u32>,
    fits: Vec<RimFit>,
}

impl Default for RimPlanes {
    fn default() -> Self {
        Self::new()
    }
}

impl RimPlanes {
    /// Allocate for a 256x256 grid.
    pub fn new() -> Self {
        Self {
            tables_id: 0,
            generation: 0,
            stamp: vec![0; GRID_CELLS],
            fits: vec![RimFit::default(); GRID_CELLS],
        }
    }

    /// The fit at `cell` with window half-size `half` on the tables `tables_id`, from
    /// `compute` the first time this frame.
    fn get_or_fit(
        &mut self,
        tables_id: u64,
        cell: usize,
        half: usize,
        compute: impl FnOnce() -> RimFit,
    ) -> RimFit {
        if tables_id != self.tables_id {
            self.tables_id = tables_id;
            self.generation = self.generation.wrapping_add(1);
            if self.generation == 0 {
                self.stamp.fill(0);
                self.generation = 1;
            }
        }
        if self.stamp[cell] == self.generation && self.fits[cell].half == half as u32 {
            return self.fits[cell];
        }
        let fit = compute();
        self.stamp[cell] = self.generation;
        self.fits[cell] = fit;
        fit
    }
}

/// Moment sums of the target points in the window of half-size `half` around `cell`, and
/// the point they are taken about.
fn window_moments(
    t: &CropTensor,
    moments: FitMoments,
    cell: usize,
    half: usize,
    q: [f32; 3],
) -> ([f64; 10], [f32; 3]) {
    let (r, c) = (cell / GRID, cell % GRID);
    let window = (
        r.saturating_sub(half),
        c.saturating_sub(half),
        (r + half + 1).min(GRID),
        (c + half + 1).min(GRID),
    );
    match moments {
        FitMoments::Tables(map) => (
            map.window_moments(window.0, window.1, window.2, window.3),
            map.reference(),
        ),
        FitMoments::Direct => (window_moments_direct(t, window, q), q),
    }
}

/// The centroid of the 3x3 patch around `cell` (its point `q` when the patch has fewer than
/// three).
fn patch_centroid(t: &CropTensor, moments: FitMoments, cell: usize, q: [f32; 3]) -> [f64; 3] {
    let (patch, reference) = window_moments(t, moments, cell, 1, q);
    centroid_from_moments(&patch, reference).unwrap_or([q[0] as f64, q[1] as f64, q[2] as f64])
}

/// The plane fitted to the window of half-size `half` around `cell`, measured against the
/// patch centroid `centre`.
fn rim_fit(
    t: &CropTensor,
    moments: FitMoments,
    cell: usize,
    half: usize,
    q: [f32; 3],
    centre: [f64; 3],
) -> RimFit {
    let (s, reference) = window_moments(t, moments, cell, half, q);
    match plane_from_moments(&s, reference) {
        Some((m, Some(n))) => RimFit {
            half: half as u32,
            fitted: true,
            centroid: m,
            normal: n,
            patch_offset_m: n[0] * (centre[0] - m[0])
                + n[1] * (centre[1] - m[1])
                + n[2] * (centre[2] - m[2]),
        },
        _ => RimFit {
            half: half as u32,
            ..RimFit::default()
        },
    }
}

impl RimFit {
    /// The height along `a` where the rim line through `rim` meets the plane; `None` without
    /// a plane, when the plane is too steep to intersect, or when it misses the patch under
    /// the rim by more than the tolerance (the window took in a second face).
    fn height(&self, rim: [f32; 3], a: [f32; 3]) -> Option<f32> {
        if !self.fitted {
            return None;
        }
        let (m, n) = (self.centroid, self.normal);
        let f = |v: [f32; 3]| [v[0] as f64, v[1] as f64, v[2] as f64];
        let (a64, rim64) = (f(a), f(rim));
        let na = n[0] * a64[0] + n[1] * a64[1] + n[2] * a64[2];
        if na.abs() < MIN_FIT_COS || self.patch_offset_m.abs() > MAX_FIT_OFFSET_M {
            return None;
        }
        let d = [m[0] - rim64[0], m[1] - rim64[1], m[2] - rim64[2]];
        Some(((n[0] * d[0] + n[1] * d[1] + n[2] * d[2]) / na) as f32)
    }
}

impl TensorSurface<'_> {
    /// The rim window's first fit at `cell` (point `q`), from the memo when there is one.
    fn first_fit(&mut self, cell: usize, half: usize, q: [f32; 3]) -> RimFit {
        let (t, moments) = (self.tensor, self.moments);
        let compute = || {
            rim_fit(
                t,
                moments,
                cell,
                half,
                q,
                patch_centroid(t, moments, cell, q),
            )
        };
        match (moments, self.planes.as_deref_mut()) {
            (FitMoments::Tables(map), Some(planes)) => {
                planes.get_or_fit(map.tables_id(), cell, half, compute)
            }
            _ => compute(),
        }
    }
}

impl RimSurface for TensorSurface<'_> {
    fn contact(&mut self, rim: [f32; 3], a: [f32; 3]) -> Option<RimContact> {
        let t = self.tensor;
        // How far (cells) a rim point may snap to the nearest target point: the whole
        // flexion budget at the rim's depth.
        let snap = ((MAX_LATERAL_SUM_M / cell_size_at(t, rim[2].max(1e-3)).max(1e-6)).ceil()
            as i32)
            .clamp(1, MAX_FIT_HALF as i32);
        // Fixed-point search for the cell where the rim line meets the surface.
        let mut aim = rim;
        let mut found = None;
        for _ in 0..=REFINE_STEPS {
            let cell = nearest_target_cell(t, cell_of_point(t, aim)?, snap)?;
            let q = t.point(cell);
            let d = sub(q, rim);
            let lateral = sub(d, scale(a, dot(d, a)));
            found = Some((cell, q, lateral));
            aim = sub(aim, lateral);
        }
        let (cell, q, lateral) = found?;
        let lateral_miss_m = dot(lateral, lateral).sqrt();
        // The local plane around that cell, intersected with the rim line; a window that
        // took in a second face shrinks; the sample's own height is the last resort.
        let mut half = ((self.fit_radius_m / cell_size_at(t, q[2]).max(1e-6)).ceil() as usize)
            .clamp(1, MAX_FIT_HALF);
        let height_m = match self.first_fit(cell, half, q).height(rim, a) {
            Some(h) => h,
            None => {
                let centre = patch_centroid(t, self.moments, cell, q);
                loop {
                    if half <= 1 {
                        break dot(sub(q, rim), a);
                    }
                    half /= 2;
                    if let Some(h) = rim_fit(t, self.moments, cell, half, q, centre).height(rim, a)
                    {
                        break h;
                    }
                }
            }
        };
        Some(RimContact {
            height_m,
            lateral_miss_m,
        })
    }
}

/// S_deform on the tensor at `p` along approach `a` (unit), with the fit moments summed
/// directly. No optical-axis limit: the measurement itself.
pub fn seal_score_along(t: &CropTensor, p: [f32; 3], a: [f32; 3], params: &SealParams) -> f32 {
    let mut surface = TensorSurface {
        tensor: t,
        moments: FitMoments::Direct,
        fit_radius_m: params.rim_fit_radius_m,
        planes: None,
    };
    deform_score(&mut surface, p, normalize(a), params)
}

/// The DexNet-style scorer's S_deform at `p` with outward normal `n` (unit, toward the
/// camera): approach a = -n, 0 beyond the optical-axis limit.
pub fn seal_score(t: &CropTensor, p: [f32; 3], n: [f32; 3], params: &SealParams) -> f32 {
    seal_score_with(t, p, n, params, FitMoments::Direct, None)
}

fn seal_score_with(
    t: &CropTensor,
    p: [f32; 3],
    n: [f32; 3],
    params: &SealParams,
    moments: FitMoments,
    planes: Option<&mut RimPlanes>,
) -> f32 {
    let approach = scale(n, -1.0);
    let optical_cos = approach[2] / dot(approach, approach).sqrt();
    // NaN (degenerate normal) fails too.
    if optical_cos.is_nan() || optical_cos < params.min_cos_optical {
        return 0.0;
    }
    let mut surface = TensorSurface {
        tensor: t,
        moments,
        fit_radius_m: params.rim_fit_radius_m,
        planes,
    };
    deform_score(&mut surface, p, normalize(approach), params)
}

/// Seal scores at or below this form no seal at any force (the original's `force_threshold`).
pub const MIN_SEALABLE_SCORE: f32 = 0.1;

/// Force (newtons) the cup needs to form a seal at deformation score `s_deform`
/// (system identification of the original, with `s = 100 S`; FACTS.md section 1): a poorer
/// seal needs more force. Returns the mean force and the branch's noise standard deviation,
/// or `None` when no seal is possible (`S <= 0.1`).
pub fn seal_force_n(s_deform: f32) -> Option<(f32, f32)> {
    if s_deform.is_nan() || s_deform <= MIN_SEALABLE_SCORE {
        return None;
    }
    let s = 100.0 * s_deform.min(1.0);
    Some(if s < 80.0 {
        (22.263_61 - 0.178_441_47 * s, 1.6678f32.sqrt())
    } else {
        (7.662_282 - 0.056_220_74 * s, 1.4156f32.sqrt())
    })
}

/// The seal scorer's map: S_deform times the gravity-wrench resistance at every target cell
/// with a normal; 0 elsewhere. `normals` must have been computed on `t`. `planes` memoises
/// the rim fits (the same map, bit for bit, at a fraction of the cost); `None` computes
/// every fit afresh.
pub fn seal_map(
    t: &CropTensor,
    normals: &NormalMap,
    mut planes: Option<&mut RimPlanes>,
    params: &SealParams,
    out: &mut [f32],
) {
    let com = target_centroid(normals);
    for (cell, o) in out.iter_mut().enumerate().take(GRID_CELLS) {
        *o = match normals.get(cell) {
            Some(n) => seal_quality(t, normals, planes.as_deref_mut(), cell, n, com, params),
            None => 0.0,
        };
    }
}

/// The centroid of the target's surface points (the wrench model's centre of mass) from
/// `normals`' tables, or `None` with fewer than three points.
pub fn target_centroid(normals: &NormalMap) -> Option<[f32; 3]> {
    let all = normals.window_moments(0, 0, GRID, GRID);
    plane_from_moments(&all, normals.reference())
        .map(|(c, _)| [c[0] as f32, c[1] as f32, c[2] as f32])
}

/// One cell's value of [`seal_map`]: S_deform along minus the normal `n` (fits from
/// `normals`' tables, memoised in `planes` when given) times the gravity-wrench resistance
/// about `com`; 0 off the target or without a centroid.
pub fn seal_quality(
    t: &CropTensor,
    normals: &NormalMap,
    planes: Option<&mut RimPlanes>,
    cell: usize,
    n: [f32; 3],
    com: Option<[f32; 3]>,
    params: &SealParams,
) -> f32 {
    match com {
        Some(com) if is_target_surface(t, cell) => {
            let p = t.point(cell);
            let s = seal_score_with(t, p, n, params, FitMoments::Tables(normals), planes);
            s * wrench_resistance(p, scale(n, -1.0), com, params.wrench_mass_kg)
        }
        _ => 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::normals::normal_at;

    const FX: f32 = 700.0;

    #[test]
    // The original's coefficients, digit for digit.
    #[allow(clippy::excessive_precision)]
    fn seal_force_follows_the_code_branches() {
        // A poorer seal needs more force; the branches meet the original's numbers.
        let (f100, _) = seal_force_n(1.0).unwrap();
        let (f80, _) = seal_force_n(0.8).unwrap();
        let (f50, sd50) = seal_force_n(0.5).unwrap();
        assert!((f100 - (7.66228198 - 5.622074)).abs() < 1e-4);
        assert!((f80 - (7.66228198 - 0.05622074 * 80.0)).abs() < 1e-4);
        assert!((f50 - (22.26361025 - 0.17844147 * 50.0)).abs() < 1e-4);
        assert!((sd50 - 1.6678f32.sqrt()).abs() < 1e-6);
        assert!(f100 < f80 && f80 < f50);
        assert!(seal_force_n(0.1).is_none() && seal_force_n(f32::NAN).is_none());
        // Flat rim -> 1; one rim point a cup height off -> 0.
        let flat = [0.01f32; RIM_POINTS];
        assert_eq!(score_from_rim_heights(&flat, 0.023), 1.0);
        let mut tilted = flat;
        tilted[3] += 0.023;
        assert_eq!(score_from_rim_heights(&tilted, 0.023), 0.0);
    }

    fn tensor(depth: impl Fn(f32, f32) -> Option<f32>) -> Box<CropTensor> {
        tensor_fx(FX, depth)
    }

    fn tensor_fx(fx: f32, depth: impl Fn(f32, f32) -> Option<f32>) -> Box<CropTensor> {
        crate::synthetic::surface_tensor(fx, depth)
    }

    fn params() -> SealParams {
        SealParams {
            cup_radius_m: 0.02,
            cup_height_m: 0.023,
            min_cos_optical: 30f32.to_radians().cos(),
            rim_fit_radius_m: 0.006,
            wrench_mass_kg: 0.0,
        }
    }

    fn score_at(t: &CropTensor, r: usize, c: usize) -> f32 {
        let n = normal_at(t, r, c, 0.01).expect("surface has a normal");
        seal_score(t, t.point(r * GRID + c), n, &params())
    }

    /// Upright cylinder (axis along camera y) of radius `rad` at distance `zc` to its axis.
    fn cylinder(rad: f32, zc: f32) -> Box<CropTensor> {
        tensor(move |dx, _dy| {
            // Ray (dx, dy, 1) t against x^2 + (z - zc)^2 = rad^2 in the xz-plane.
            let a = dx * dx + 1.0;
            let b = -2.0 * zc;
            let c = zc * zc - rad * rad;
            let disc = b * b - 4.0 * a * c;
            (disc >= 0.0).then(|| (-b - disc.sqrt()) / (2.0 * a))
        })
    }

    #[test]
    fn flat_plane_seals_perfectly() {
        let t = tensor(|_, _| Some(0.5));
        let s = score_at(&t, 128, 128);
        assert!(s > 0.99, "flat plane S = {s}");
    }

    #[test]
    fn noisy_flat_face_still_seals() {
        // A flat face 1.1 m away with 0.9 mm of Gaussian depth noise, seen by the original
        // camera (fx = 914, 1.2 mm per cell): one sample per rim point would cost ~0.1.
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let noise = rand_distr::Normal::new(0.0f32, 0.0009).unwrap();
        let mut depth = vec![0.0f32; GRID_CELLS];
        for d in depth.iter_mut() {
            *d = 1.1 + noise.sample(&mut rng);
        }
        const FX_ORIGINAL: f32 = 914.0148;
        let t = tensor_fx(FX_ORIGINAL, |dx, dy| {
            let (c, r) = (
                (dx * FX_ORIGINAL + 128.0).round() as usize,
                (dy * FX_ORIGINAL + 128.0).round() as usize,
            );
            Some(depth[r.min(GRID - 1) * GRID + c.min(GRID - 1)])
        });
        let mut map = NormalMap::new();
        map.compute(&t, 0.025);
        let mut out = vec![0.0f32; GRID_CELLS];
        seal_map(&t, &map, None, &params(), &mut out);
        let mut worst = 1.0f32;
        for r in (60..200).step_by(10) {
            for c in (60..200).step_by(10) {
                let cell = r * GRID + c;
                let n = map.get(cell).expect("normal");
                let direct = seal_score(&t, t.point(cell), n, &params());
                assert!(
                    (direct - out[cell]).abs() < 1e-3,
                    "{direct} vs map {}",
                    out[cell]
                );
                worst = worst.min(direct);
            }
        }
        assert!(
            worst >= 0.98,
            "a flat face with 0.9 mm noise scores {worst}"
        );
    }

    #[test]
    fn tilted_face_scores_along_the_optical_axis_as_the_original_measured() {
        // A flat face turned 8 deg about the vertical: along its normal it seals, along the
        // optical axis the rim spans 40 mm * tan 8 deg = 5.6 mm of depth, S = 0.76.
        let tan8 = 8f32.to_radians().tan();
        let t = tensor(|dx, _| Some(1.1 / (1.0 - tan8 * dx)));
        assert!(score_at(&t, 128, 128) > 0.99);
        let s = seal_score_along(&t, t.point(128 * GRID + 128), [0.0, 0.0, 1.0], &params());
        assert!((s - (1.0 - 0.04 * tan8 / 0.023)).abs() < 0.01, "S = {s}");
    }

    #[test]
    fn an_edge_does_not_bend_the_rim_fit() {
        // A vertical face whose upper part recedes steeply (the top face of a box seen from
        // above): rim points near the edge must not be pulled by the receding points.
        // At 0.5 m and fx = 700 a cell is 0.71 mm; the edge is at dy = -0.02, row 114; the
        // cup (20 mm = 28 rows) centred at row 145 keeps its top rim point 3 rows (2 mm) below
        // the edge, inside the 6 mm fit radius of the receding surface.
        let t = tensor(|_, dy| {
            Some(if dy < -0.02 {
                0.5 + 4.0 * (-dy - 0.02)
            } else {
                0.5
            })
        });
        let s = score_at(&t, 145, 128);
        assert!(s > 0.97, "a flat face 2 mm below an edge scores {s}");
    }

    #[test]
    fn wrench_term_prefers_the_axis_through_the_centre_of_mass() {
        let com = [0.0, 0.0, 0.55];
        let on = wrench_resistance([0.0, 0.0, 0.5], [0.0, 0.0, 1.0], com, 0.3);
        let off = wrench_resistance([0.05, 0.0, 0.5], [0.0, 0.0, 1.0], com, 0.3);
        assert_eq!(on, 1.0);
        assert!((off - (1.0 - 0.3 * 9.81 * 0.05 / WRENCH_LIMIT_NM)).abs() < 1e-5);
        assert_eq!(
            wrench_resistance([0.05, 0.0, 0.5], [0.0, 0.0, 1.0], com, 0.0),
            1.0
        );
    }

    #[test]
    fn thin_cylinder_scores_clearly_lower() {
        // Radius 15 mm < 20 mm cup radius; a 60 mm cylinder for contrast.
        let thin = score_at(&cylinder(0.015, 0.4), 128, 128);
        let wide = score_at(&cylinder(0.060, 0.4), 128, 128);
        assert!(thin < 0.5 * wide, "thin {thin} vs wide {wide}");
        assert!(wide > 0.7, "a wide cylinder still seals: {wide}");
    }

    #[test]
    fn near_the_edge_scores_zero() {
        // Target = plane only for dx < 0 (x < 0 at z = 0.5): the edge is at column 128.
        let t = tensor(|dx, _| (dx < 0.0).then_some(0.5));
        // 10 mm from the edge at z = 0.5: 10 mm * 700 / 0.5 = 14 px; the rim misses the
        // target by 10 mm, more than the 8 mm flexion budget.
        assert_eq!(score_at(&t, 128, 128 - 14), 0.0);
        // 30 mm from the edge: the whole rim is on the target.
        assert!(score_at(&t, 128, 128 - 42) > 0.99);
    }

    #[test]
    fn memoised_rim_fits_give_the_fresh_map_bit_for_bit() {
        // Frames whose rim windows shrink at edges (a box's top edge, a face cut off) and
        // curve (a cylinder), with noise, all through one normal map and one memo, twice
        // over: each frame's memoised map is the fresh one to the bit, so a frame never
        // reads the fits of the one before.
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let noise = rand_distr::Normal::new(0.0f32, 0.0009).unwrap();
        let jitter: Vec<f32> = (0..GRID_CELLS).map(|_| noise.sample(&mut rng)).collect();
        let noisy = move |f: fn(f32, f32) -> Option<f32>| {
            let jitter = jitter.clone();
            tensor(move |dx, dy| {
                let (c, r) = ((dx * FX + 128.0).round(), (dy * FX + 128.0).round());
                let k = (r.clamp(0.0, 255.0) as usize) * GRID + c.clamp(0.0, 255.0) as usize;
                f(dx, dy).map(|z| z + jitter[k])
            })
        };
        let frames = [
            noisy(|_, dy| {
                Some(if dy < -0.02 {
                    0.5 + 4.0 * (-dy - 0.02)
                } else {
                    0.5
                })
            }),
            cylinder(0.03, 0.45),
            noisy(|dx, _| (dx < 0.05).then_some(0.5 / (1.0 - 0.3 * dx))),
        ];
        let mut params = params();
        params.min_cos_optical = 0.0;
        let mut normals = NormalMap::new();
        let mut planes = RimPlanes::new();
        let (mut fresh, mut memo) = (vec![0.0f32; GRID_CELLS], vec![0.0f32; GRID_CELLS]);
        let (mut partial, mut sealing) = (0, 0);
        for _round in 0..2 {
            for t in &frames {
                normals.compute(t, 0.01);
                seal_map(t, &normals, None, &params, &mut fresh);
                seal_map(t, &normals, Some(&mut planes), &params, &mut memo);
                let differing = (0..GRID_CELLS)
                    .filter(|&c| fresh[c].to_bits() != memo[c].to_bits())
                    .count();
                assert_eq!(differing, 0, "cells whose memoised score differs");
                partial += fresh.iter().filter(|&&v| v > 0.05 && v < 0.95).count();
                sealing += fresh.iter().filter(|&&v| v >= 0.95).count();
            }
        }
        assert!(
            partial > 1000 && sealing > 1000,
            "the frames have partial and full seals: {partial}, {sealing}"
        );
    }

    #[test]
    fn the_nearest_first_scan_finds_the_full_scans_cell() {
        // The full square scan the sorted walk replaced: the nearest target cell, the first
        // in row-major order among the equally near.
        fn full_scan(t: &CropTensor, cell: usize, radius: i32) -> Option<usize> {
            if is_target_surface(t, cell) {
                return Some(cell);
            }
            let (r0, c0) = ((cell / GRID) as i32, (cell % GRID) as i32);
            let mut best: Option<(i32, usize)> = None;
            for dr in -radius..=radius {
                for dc in -radius..=radius {
                    let (r, c) = (r0 + dr, c0 + dc);
                    if r < 0 || c < 0 || r >= GRID as i32 || c >= GRID as i32 {
                        continue;
                    }
                    let k = r as usize * GRID + c as usize;
                    let d = dr * dr + dc * dc;
                    if is_target_surface(t, k) && best.is_none_or(|(bd, _)| d < bd) {
                        best = Some((d, k));
                    }
                }
            }
            best.map(|(_, k)| k)
        }
        // Sparse random target cells (ties at equal distance are common) and the grid's
        // borders.
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut t = tensor(|_, _| Some(0.5));
        for cell in 0..GRID_CELLS {
            if rng.random::<f32>() > 0.01 {
                t.data[3 * GRID_CELLS + cell] = 0.0;
            }
        }
        let (mut found, mut none) = (0, 0);
        for cell in (0..GRID_CELLS).step_by(7) {
            for radius in [1, 3, 8] {
                let ours = nearest_target_cell(&t, cell, radius);
                assert_eq!(
                    ours,
                    full_scan(&t, cell, radius),
                    "cell {cell}, radius {radius}"
                );
                if ours.is_some() {
                    found += 1;
                } else {
                    none += 1;
                }
            }
        }
        assert!(found > 1000 && none > 1000, "found {found}, none {none}");
    }

    #[test]
    fn steep_approach_is_rejected() {
        // Plane tilted 45 deg about the y axis: beyond the 30 deg optical-axis limit.
        let t = tensor(|dx, _| Some(0.5 / (1.0 - dx)));
        assert_eq!(score_at(&t, 128, 128), 0.0);
    }
}
