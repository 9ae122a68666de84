//! Surface normals of the cropped point cloud, oriented toward the camera.
//!
//! A normal is the smallest-eigenvalue eigenvector of the covariance of the target's measured
//! points around a cell (a plane fit). Two estimators share that core:
//! - [`NormalMap`] for every target cell at once (the seal scorer): summed-area tables of the
//!   ten point moments give each cell's covariance over a square window in O(1), with the
//!   window's half-size chosen per cell so it spans the fit radius at that cell's depth.
//!   Building it is O(cells), independent of the radius; no KD-tree.
//! - [`normal_at`] for single points (grasp candidates): the exact neighbourhood, the target
//!   points within the fit radius in 3D, like the original's radius search.
//!
//! Only target cells with valid depth take part, so a normal never mixes the target with the
//! bin or a neighbouring object at its silhouette.

use dynamo_contract::{CropTensor, GRID, GRID_CELLS};
use std::sync::atomic::{AtomicU64, Ordering};

/// Smallest window half-size in cells.
const MIN_HALF: usize = 1;
/// Largest window half-size in cells.
const MAX_HALF: usize = 64;
/// Fewest points for a plane fit.
const MIN_POINTS: f64 = 6.0;

/// Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix, or `None` if the
/// matrix does not define one plane (fewer than two spread directions).
pub fn smallest_eigenvector(a: [[f64; 3]; 3]) -> Option<[f64; 3]> {
    let p1 = a[0][1] * a[0][1] + a[0][2] * a[0][2] + a[1][2] * a[1][2];
    let q = (a[0][0] + a[1][1] + a[2][2]) / 3.0;
    let eig_min = if p1 <= 1e-300 {
        a[0][0].min(a[1][1]).min(a[2][2])
    } else {
        let p2 = (a[0][0] - q).powi(2) + (a[1][1] - q).powi(2) + (a[2][2] - q).powi(2) + 2.0 * p1;
        let p = (p2 / 6.0).sqrt();
        let b = |i: usize, j: usize| (a[i][j] - if i == j { q } else { 0.0 }) / p;
        let det = b(0, 0) * (b(1, 1) * b(2, 2) - b(1, 2) * b(2, 1))
            - b(0, 1) * (b(1, 0) * b(2, 2) - b(1, 2) * b(2, 0))
            + b(0, 2) * (b(1, 0) * b(2, 1) - b(1, 1) * b(2, 0));
        let r = (det / 2.0).clamp(-1.0, 1.0);
        let phi = r.acos() / 3.0;
        q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos()
    };
    let m = [
        [a[0][0] - eig_min, a[0][1], a[0][2]],
        [a[1][0], a[1][1] - eig_min, a[1][2]],
        [a[2][0], a[2][1], a[2][2] - eig_min],
    ];
    let cross = |u: [f64; 3], v: [f64; 3]| {
        [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ]
    };
    let candidates = [cross(m[0], m[1]), cross(m[0], m[2]), cross(m[1], m[2])];
    let norm2 = |v: &[f64; 3]| v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    let best = candidates
        .iter()
        .max_by(|x, y| norm2(x).total_cmp(&norm2(y)))
        .copied()?;
    let n2 = norm2(&best);
    let scale = a[0][0].abs() + a[1][1].abs() + a[2][2].abs();
    if !n2.is_finite() || n2 <= 1e-24 * scale * scale * scale * scale {
        return None;
    }
    let n = n2.sqrt();
    Some([best[0] / n, best[1] / n, best[2] / n])
}

/// Orient a normal toward the camera (origin of the camera frame): n . p < 0.
fn toward_camera(n: [f64; 3], p: [f32; 3]) -> [f32; 3] {
    let dot = n[0] * p[0] as f64 + n[1] * p[1] as f64 + n[2] * p[2] as f64;
    let s = if dot > 0.0 { -1.0 } else { 1.0 };
    [(s * n[0]) as f32, (s * n[1]) as f32, (s * n[2]) as f32]
}

/// Metres spanned by one grid cell at depth `z`.
fn cell_size_m(t: &CropTensor, z: f32) -> f32 {
    z * t.grid_to_pixel.step_px / t.intrinsics[0].max(1e-6)
}

fn is_surface(t: &CropTensor, cell: usize) -> bool {
    t.valid[cell] != 0 && t.data[3 * GRID_CELLS + cell] > 0.5
}

/// Covariance from moment sums (n, sx, sy, sz, sxx, sxy, sxz, syy, syz, szz).
fn covariance(s: &[f64; 10]) -> [[f64; 3]; 3] {
    let n = s[0];
    let (mx, my, mz) = (s[1] / n, s[2] / n, s[3] / n);
    let cxx = s[4] / n - mx * mx;
    let cxy = s[5] / n - mx * my;
    let cxz = s[6] / n - mx * mz;
    let cyy = s[7] / n - my * my;
    let cyz = s[8] / n - my * mz;
    let czz = s[9] / n - mz * mz;
    [[cxx, cxy, cxz], [cxy, cyy, cyz], [cxz, cyz, czz]]
}

/// The next [`NormalMap::tables_id`]: process-wide, so two maps never share one.
static NEXT_TABLES_ID: AtomicU64 = AtomicU64::new(1);

/// Normals of all target cells of one tensor, preallocated once.
pub struct NormalMap {
    /// Summed-area tables, (GRID+1)^2 entries of 10 moments each.
    sat: Vec<[f64; 10]>,
    /// The point the moments are taken about (conditioning).
    reference: [f32; 3],
    /// Which tables these are: unique per [`Self::compute_tables`] call in the process (0:
    /// none yet), so memos of fits from them ([`crate::seal::RimPlanes`]) know a new frame.
    tables_id: u64,
    /// Unit normal per cell (camera frame), valid where `has_normal`.
    pub normals: Vec<[f32; 3]>,
    /// 1 where a normal was computed.
    pub has_normal: Vec<u8>,
}

impl Default for NormalMap {
    fn default() -> Self {
        Self::new()
    }
}

impl NormalMap {
    /// Allocate for a 256x256 grid.
    pub fn new() -> Self {
        Self {
            sat: vec![[0.0; 10]; (GRID + 1) * (GRID + 1)],
            reference: [0.0; 3],
            tables_id: 0,
            normals: vec![[0.0; 3]; GRID_CELLS],
            has_normal: vec![0; GRID_CELLS],
        }
    }

    /// Compute normals for every target cell with a fit radius of `radius_m`.
    pub fn compute(&mut self, t: &CropTensor, radius_m: f32) {
        self.compute_tables(t);
        for cell in 0..GRID_CELLS {
            if let Some(n) = self.fit_normal(t, cell, radius_m) {
                self.normals[cell] = n;
                self.has_normal[cell] = 1;
            }
        }
    }

    /// Build only the summed-area tables of `t` (no normal is stored: [`Self::get`] answers
    /// `None` until [`Self::compute`]); [`Self::fit_normal`] then fits single cells in O(1),
    /// for callers that need a few cells' normals and not the whole map.
    pub fn compute_tables(&mut self, t: &CropTensor) {
        let w = GRID + 1;
        // Moments relative to a reference point keep the f64 sums well conditioned.
        let reference = reference_point(t);
        self.reference = reference;
        for r in 0..GRID {
            let mut row = [0.0f64; 10];
            for c in 0..GRID {
                let cell = r * GRID + c;
                if is_surface(t, cell) {
                    add_point_moments(&mut row, t.point(cell), reference);
                }
                let above = self.sat[r * w + c + 1];
                let dst = &mut self.sat[(r + 1) * w + c + 1];
                for k in 0..10 {
                    dst[k] = above[k] + row[k];
                }
            }
        }
        self.has_normal.fill(0);
        self.tables_id = NEXT_TABLES_ID.fetch_add(1, Ordering::Relaxed);
    }

    /// Which tables these are (see the field); changes with every [`Self::compute_tables`].
    pub fn tables_id(&self) -> u64 {
        self.tables_id
    }

    /// The normal of one cell of the tensor the tables were built on (camera-facing unit
    /// vector), from the target points of a window of about `radius_m`; `None` off the
    /// target surface or where the points fit no plane.
    pub fn fit_normal(&self, t: &CropTensor, cell: usize, radius_m: f32) -> Option<[f32; 3]> {
        if !is_surface(t, cell) {
            return None;
        }
        let (r, c) = (cell / GRID, cell % GRID);
        let p = t.point(cell);
        let half = ((radius_m / cell_size_m(t, p[2])).round() as usize).clamp(MIN_HALF, MAX_HALF);
        let (r0, r1) = (r.saturating_sub(half), (r + half + 1).min(GRID));
        let (c0, c1) = (c.saturating_sub(half), (c + half + 1).min(GRID));
        let s = self.window_moments(r0, c0, r1, c1);
        if s[0] < MIN_POINTS {
            return None;
        }
        smallest_eigenvector(covariance(&s)).map(|n| toward_camera(n, p))
    }

    /// Moment sums of the target surface points in rows `r0..r1`, columns `c0..c1`, about
    /// [`Self::reference`] (n, sx, sy, sz, sxx, sxy, sxz, syy, syz, szz), in O(1).
    pub fn window_moments(&self, r0: usize, c0: usize, r1: usize, c1: usize) -> [f64; 10] {
        let w = GRID + 1;
        let mut s = [0.0f64; 10];
        for (k, v) in s.iter_mut().enumerate() {
            *v = self.sat[r1 * w + c1][k] - self.sat[r0 * w + c1][k] - self.sat[r1 * w + c0][k]
                + self.sat[r0 * w + c0][k];
        }
        s
    }

    /// The point the moments of the last [`Self::compute`] (or [`Self::compute_tables`]) are
    /// taken about.
    pub fn reference(&self) -> [f32; 3] {
        self.reference
    }

    /// The normal of a cell, if computed.
    pub fn get(&self, cell: usize) -> Option<[f32; 3]> {
        (self.has_normal[cell] != 0).then(|| self.normals[cell])
    }
}

/// Moment sums of the target surface points in rows `r0..r1`, columns `c0..c1` about
/// `reference`, summed directly (what [`NormalMap::window_moments`] gives from its tables).
pub fn window_moments_direct(
    t: &CropTensor,
    (r0, c0, r1, c1): (usize, usize, usize, usize),
    reference: [f32; 3],
) -> [f64; 10] {
    let mut s = [0.0f64; 10];
    for r in r0..r1 {
        for c in c0..c1 {
            let k = r * GRID + c;
            if is_surface(t, k) {
                add_point_moments(&mut s, t.point(k), reference);
            }
        }
    }
    s
}

/// Add one point's moments about `reference` to `sums`: count, x, y, z and the six
/// second-order products (xx, xy, xz, yy, yz, zz), in f64.
fn add_point_moments(sums: &mut [f64; 10], p: [f32; 3], reference: [f32; 3]) {
    let (x, y, z) = (
        (p[0] - reference[0]) as f64,
        (p[1] - reference[1]) as f64,
        (p[2] - reference[2]) as f64,
    );
    let m = [1.0, x, y, z, x * x, x * y, x * z, y * y, y * z, z * z];
    for (acc, v) in sums.iter_mut().zip(m) {
        *acc += v;
    }
}

/// A plane through the points whose moments (about `reference`) are `s`: the centroid
/// (absolute, metres) and the unit normal, or `None` with fewer than three points.
pub fn plane_from_moments(
    s: &[f64; 10],
    reference: [f32; 3],
) -> Option<([f64; 3], Option<[f64; 3]>)> {
    let centroid = centroid_from_moments(s, reference)?;
    Some((centroid, smallest_eigenvector(covariance(s))))
}

/// The centroid of [`plane_from_moments`] alone (absolute, metres; `None` with fewer than
/// three points), without the eigen-solve: the seal's rim search needs only where the patch
/// under a rim point lies.
pub fn centroid_from_moments(s: &[f64; 10], reference: [f32; 3]) -> Option<[f64; 3]> {
    if s[0] < 3.0 {
        return None;
    }
    Some([
        reference[0] as f64 + s[1] / s[0],
        reference[1] as f64 + s[2] / s[0],
        reference[2] as f64 + s[3] / s[0],
    ])
}

/// Metres spanned by one grid cell at depth `z` (public for window sizing).
pub fn cell_size_at(t: &CropTensor, z: f32) -> f32 {
    cell_size_m(t, z)
}

fn reference_point(t: &CropTensor) -> [f32; 3] {
    let c = (GRID / 2) * GRID + GRID / 2;
    if t.valid[c] != 0 {
        t.point(c)
    } else {
        [0.0, 0.0, t.data[2 * GRID_CELLS + c]]
    }
}

/// The normal at one cell from the target points within `radius_m` in 3D (exact
/// neighbourhood). `None` if the cell is not a target surface or the points fit no plane.
pub fn normal_at(t: &CropTensor, row: usize, col: usize, radius_m: f32) -> Option<[f32; 3]> {
    let cell = row * GRID + col;
    if !is_surface(t, cell) {
        return None;
    }
    let p = t.point(cell);
    let half =
        (((radius_m / cell_size_m(t, p[2])) * 1.5).ceil() as usize).clamp(MIN_HALF, MAX_HALF);
    let (r0, r1) = (row.saturating_sub(half), (row + half + 1).min(GRID));
    let (c0, c1) = (col.saturating_sub(half), (col + half + 1).min(GRID));
    let r2 = radius_m * radius_m;
    let mut s = [0.0f64; 10];
    for r in r0..r1 {
        for c in c0..c1 {
            let k = r * GRID + c;
            if !is_surface(t, k) {
                continue;
            }
            let q = t.point(k);
            let d = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
            if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > r2 {
                continue;
            }
            let (x, y, z) = (d[0] as f64, d[1] as f64, d[2] as f64);
            let m = [1.0, x, y, z, x * x, x * y, x * z, y * y, y * z, z * z];
            for i in 0..10 {
                s[i] += m[i];
            }
        }
    }
    if s[0] < MIN_POINTS {
        return None;
    }
    smallest_eigenvector(covariance(&s)).map(|n| toward_camera(n, p))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tensor holding the surface z = z0 + a x + b y seen by a camera with fx = 500,
    /// 1 px per cell: each cell's ray intersected with the plane.
    fn plane_tensor(z0: f32, a: f32, b: f32) -> Box<CropTensor> {
        crate::synthetic::surface_tensor(500.0, |dx, dy| Some(z0 / (1.0 - a * dx - b * dy)))
    }

    fn expected(a: f32, b: f32) -> [f32; 3] {
        // Plane normal (a, b, -1), oriented toward the camera (negative z).
        let n = (a * a + b * b + 1.0).sqrt();
        [a / n, b / n, -1.0 / n]
    }

    #[test]
    fn tilted_plane_normals_match_both_estimators() {
        let (a, b) = (0.3, -0.2);
        let t = plane_tensor(0.6, a, b);
        let e = expected(a, b);
        let mut map = NormalMap::new();
        map.compute(&t, 0.02);
        for &(r, c) in &[(128usize, 128usize), (40, 200), (250, 3)] {
            let n = map.get(r * GRID + c).unwrap();
            let m = normal_at(&t, r, c, 0.02).unwrap();
            for k in 0..3 {
                assert!((n[k] - e[k]).abs() < 1e-3, "map {n:?} vs {e:?}");
                assert!((m[k] - e[k]).abs() < 1e-3, "exact {m:?} vs {e:?}");
            }
        }
    }

    #[test]
    fn eigenvector_of_diagonal_and_degenerate() {
        let n = smallest_eigenvector([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.5]]).unwrap();
        assert!((n[2].abs() - 1.0).abs() < 1e-12);
        assert!(smallest_eigenvector([[0.0; 3]; 3]).is_none());
    }
}
