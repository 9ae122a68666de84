//! DexNet-3.0-style analytic seal quality: the suction deformation score S_deform.
//!
//! For a contact point p with surface normal n (approach a = -n), as the original simulator
//! computes it (FACTS.md sections 1 and 3):
//! 1. eight rim points on a circle of the cup radius (20 mm) around p, every 45 deg, in the
//!    plane perpendicular to the approach;
//! 2. each rim point is projected onto the surface along the approach: its camera pixel is
//!    looked up in the tensor and the lateral (tangential) miss is corrected twice, a
//!    fixed-point search for where the approach line through the rim point meets the surface;
//! 3. the score is 0 if a rim point falls off the target, or if the summed lateral miss after
//!    projection exceeds 8 mm (no surface under the rim), or if the approach is more than the
//!    configured angle from the optical axis (DexNet: 30 deg);
//! 4. otherwise `S = 1 - max_i min(1, |h_i - h_min| / cup_height)`, with h_i each rim
//!    contact's height along the approach.
//!
//! The full map is computed at every target cell (no 8 mm sub-grid): ~24 table look-ups per
//! cell, a few ms for a whole 256x256 map on one core (see `dynamo bench cluster`).

use dynamo_crop::normals::NormalMap;
use dynamo_pipeline::frames::{CropTensor, GRID, GRID_CELLS};

/// Rim points on the cup circle.
pub const RIM_POINTS: usize = 8;
/// Largest summed lateral miss of the rim contacts, metres.
pub const MAX_LATERAL_SUM_M: f32 = 0.008;
/// Fixed-point refinements of each rim projection.
const REFINE_STEPS: usize = 2;

/// Seal-model parameters.
#[derive(Debug, Clone, Copy)]
pub struct SealParams {
    /// Cup radius, metres.
    pub cup_radius_m: f32,
    /// Cup height, metres (normalises the rim's height spread).
    pub cup_height_m: f32,
    /// Cosine of the largest approach angle to the optical axis.
    pub min_cos_optical: f32,
}

impl SealParams {
    /// From the inference config.
    pub fn from_config(c: &dynamo_rt_config::InferConfig) -> Self {
        Self {
            cup_radius_m: c.cup_radius_m as f32,
            cup_height_m: c.cup_height_m as f32,
            min_cos_optical: (c.max_approach_angle_deg.to_radians() as f32).cos(),
        }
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

/// S_deform at point `p` with outward normal `n` (unit, toward the camera). 0 = no seal.
pub fn seal_score(t: &CropTensor, p: [f32; 3], n: [f32; 3], params: &SealParams) -> f32 {
    let approach = scale(n, -1.0);
    let optical_cos = approach[2] / dot(approach, approach).sqrt();
    // NaN (degenerate normal) fails too.
    if optical_cos.is_nan() || optical_cos < params.min_cos_optical {
        return 0.0;
    }
    let (t1, t2) = tangent_basis(n);
    let mut heights = [0.0f32; RIM_POINTS];
    let mut lateral_sum = 0.0f32;
    for (k, h) in heights.iter_mut().enumerate() {
        let ang = k as f32 * std::f32::consts::TAU / RIM_POINTS as f32;
        let (s, c) = ang.sin_cos();
        let rim = add(
            p,
            add(
                scale(t1, c * params.cup_radius_m),
                scale(t2, s * params.cup_radius_m),
            ),
        );
        let mut aim = rim;
        let mut contact = None;
        for _ in 0..=REFINE_STEPS {
            let Some(cell) = cell_of_point(t, aim) else {
                return 0.0;
            };
            if !is_target_surface(t, cell) {
                return 0.0;
            }
            let q = t.point(cell);
            let d = sub(q, rim);
            let lateral = sub(d, scale(n, dot(d, n)));
            contact = Some((q, lateral));
            aim = sub(aim, lateral);
        }
        let (q, lateral) = contact.expect("at least one projection");
        lateral_sum += dot(lateral, lateral).sqrt();
        *h = dot(sub(q, p), approach);
    }
    if lateral_sum > MAX_LATERAL_SUM_M {
        return 0.0;
    }
    score_from_rim_heights(&heights, params.cup_height_m)
}

/// `S = 1 - max_i min(1, |h_i - h_min| / cup_height)` from the rim contacts' heights along
/// the approach (metres). Shared by the analytic scorer and the simulator, which measures
/// the heights on the object's current surface at every physics step.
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

/// The seal map: S_deform at every target cell with a normal; 0 elsewhere.
pub fn seal_map(t: &CropTensor, normals: &NormalMap, params: &SealParams, out: &mut [f32]) {
    for (cell, o) in out.iter_mut().enumerate().take(GRID_CELLS) {
        *o = match normals.get(cell) {
            Some(n) if is_target_surface(t, cell) => seal_score(t, t.point(cell), n, params),
            _ => 0.0,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dynamo_crop::normals::normal_at;
    use dynamo_pipeline::frames::{boxed_zeroed, GridToPixel};

    const FX: f32 = 700.0;

    #[test]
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

    /// A metric-mode tensor of a camera (fx = 700, 1 px per cell, principal point at the grid
    /// centre) looking at a surface given as depth along each ray (`None` = no target).
    fn tensor(depth: impl Fn(f32, f32) -> Option<f32>) -> Box<CropTensor> {
        let mut t = boxed_zeroed::<CropTensor>();
        t.intrinsics = [FX, FX, 128.0, 128.0];
        t.mode = 1;
        t.grid_to_pixel = GridToPixel {
            origin_u: 0.0,
            origin_v: 0.0,
            step_px: 1.0,
            reserved: 0.0,
        };
        for r in 0..GRID {
            for c in 0..GRID {
                let cell = r * GRID + c;
                let (dx, dy) = ((c as f32 - 128.0) / FX, (r as f32 - 128.0) / FX);
                if let Some(z) = depth(dx, dy) {
                    t.data[cell] = dx * z;
                    t.data[GRID_CELLS + cell] = dy * z;
                    t.data[2 * GRID_CELLS + cell] = z;
                    t.data[3 * GRID_CELLS + cell] = 1.0;
                    t.valid[cell] = 1;
                }
            }
        }
        t
    }

    fn params() -> SealParams {
        SealParams {
            cup_radius_m: 0.02,
            cup_height_m: 0.023,
            min_cos_optical: 30f32.to_radians().cos(),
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
        // 10 mm from the edge at z = 0.5: 10 mm * 700 / 0.5 = 14 px.
        assert_eq!(score_at(&t, 128, 128 - 14), 0.0);
        // 30 mm from the edge: the whole rim is on the target.
        assert!(score_at(&t, 128, 128 - 42) > 0.99);
    }

    #[test]
    fn steep_approach_is_rejected() {
        // Plane tilted 45 deg about the y axis: beyond the 30 deg optical-axis limit.
        let t = tensor(|dx, _| Some(0.5 / (1.0 - dx)));
        assert_eq!(score_at(&t, 128, 128), 0.0);
    }
}
