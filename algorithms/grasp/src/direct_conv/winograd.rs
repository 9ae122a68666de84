//! The stride-1 3x3 convolution (any dilation) by Winograd's minimal filtering F(2x2, 3x3)
//! (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks", 2016): 16
//! multiplications per 2x2 output tile and input channel instead of 36.
//!
//! With `g` a 3x3 kernel, `d` a 4x4 input tile (stride 2 between tiles) and
//! `B^T = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]`, `G = [1 0 0; 1/2 1/2 1/2; 1/2 -1/2 1/2; 0 0
//! 1]`, `A^T = [1 1 1 0; 0 1 -1 -1]`, the 2x2 outputs of one tile are
//! `Y = A^T [sum over c of (G g_oc G^T) . (B^T d_c B)] A` (`.`: element by element). So:
//! 1. At load, every kernel becomes `U = G g G^T`, packed `[xi][block][c_in][channel in block]`
//!    for the 16 positions `xi` of the 4x4.
//! 2. The input is copied into a zero-padded buffer ([`super::conv3x3`]'s copy).
//! 3. For every panel of 16 tiles: each input channel's 16 tiles become `V = B^T d B`. Where
//!    the panel is 16 tiles along one tile row of an undilated convolution, from whole rows
//!    (the row's even and odd columns de-interleaved in registers, so the 16 tiles' values are
//!    whole vectors); otherwise each of the 16 values `d[i][k]` is one gather over the tiles.
//! 4. For every position `xi`, the 16 products over input channels are one matrix product,
//!    `M[xi] = U[xi] V[xi]`, in the same 6 x 2 eight-lane accumulators as the other kernels.
//! 5. `Y = A^T M A` per output channel, plus bias and ReLU, interleaved back to the output's
//!    columns (a row panel) or stored pixel by pixel.
//!
//! A convolution of dilation `D` is `D x D` undilated ones: output pixels
//! `(D y + py, D x + px)` read only input pixels of the same phase `(py, px)`, with the
//! kernel's taps one phase pixel apart. So its tiles are those of the phases, each 2x2 tile
//! covering output pixels `D` apart: tile `(ty, tx)` of phase `(py, px)` has its top left
//! output at `(2 D ty + py, 2 D tx + px)` and reads the 4x4 input pixels `D` apart from there.
//! Tiles are numbered phase by phase, row by row, and panels are 16 consecutive tiles (for the
//! model's 16x16 outputs at dilation 2, one phase each). Undilated, the same numbering makes a
//! panel 16 tiles of one tile row wherever a tile row holds a multiple of 16.
//!
//! Sums run in another order than the direct kernel's and the transforms round too: the
//! outputs differ from the definition by a few float roundings more (the tests bound it).
//! Panels are independent: they are split over this thread's [`super::team`].

use super::conv3x3::{pad_input, Conv3x3Geometry};
use super::team::{parallel_for, SharedOut};
use super::{block_rows, with_panel_scratch, Lanes, SEGMENT_PX};

/// Positions of the 4x4 transformed tile.
const XI: usize = 16;

/// Floats between positions `xi` of a panel buffer with `channels` rows of 16: one row more
/// than they hold, so that the 16 positions of one channel do not fall 4 KiB apart (for 64
/// channels they would, and share one L1 set).
fn xi_stride(channels: usize) -> usize {
    (channels + 1) * SEGMENT_PX
}

/// `G` of the module docs.
const G: [[f32; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];

/// Whether the Winograd kernel runs this shape: output rows and columns of whole 2x2 tiles
/// in every phase (multiples of `2 dilation`) and whole 16-tile panels.
pub fn supported(g: &Conv3x3Geometry) -> bool {
    let (d, ho, wo) = (g.dilation, g.h_out(), g.w_out());
    g.c_in > 0
        && g.c_out > 0
        && d > 0
        && ho > 0
        && wo > 0
        && ho.is_multiple_of(2 * d)
        && wo.is_multiple_of(2 * d)
        && (ho * wo / 4).is_multiple_of(SEGMENT_PX)
        // Gather offsets within one padded plane are i32.
        && g.h_padded() * g.w_padded() <= i32::MAX as usize
}

/// The 16 tiles of one panel.
// One per panel task, on its stack: the size difference costs nothing there.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PanelTiles {
    /// Undilated, 16 consecutive tiles of tile row `tile_row` from tile column `first_tile`.
    Row { tile_row: usize, first_tile: usize },
    /// Any other: each tile's top-left output pixel `(y, x)` (its pixels and its input's are
    /// `dilation` apart from there).
    Scattered([(usize, usize); SEGMENT_PX]),
}

impl PanelTiles {
    /// The tiles of panel `panel` of a [`supported`] shape (module docs: phase by phase, row
    /// by row).
    fn of(g: &Conv3x3Geometry, panel: usize) -> Self {
        let d = g.dilation;
        let (tile_rows, tile_cols) = (g.h_out() / (2 * d), g.w_out() / (2 * d));
        if d == 1 && tile_cols.is_multiple_of(SEGMENT_PX) {
            let first = panel * SEGMENT_PX;
            return PanelTiles::Row {
                tile_row: first / tile_cols,
                first_tile: first % tile_cols,
            };
        }
        let mut tiles = [(0, 0); SEGMENT_PX];
        for (lane, tile) in tiles.iter_mut().enumerate() {
            let t = panel * SEGMENT_PX + lane;
            let (phase, within) = (t / (tile_rows * tile_cols), t % (tile_rows * tile_cols));
            let (py, px) = (phase / d, phase % d);
            let (ty, tx) = (within / tile_cols, within % tile_cols);
            *tile = (2 * d * ty + py, 2 * d * tx + px);
        }
        PanelTiles::Scattered(tiles)
    }
}

/// A 3x3 convolution with its kernels in the Winograd domain.
#[derive(Debug, Clone, PartialEq)]
pub struct Winograd3x3 {
    /// The shape.
    pub geometry: Conv3x3Geometry,
    /// Output channels per block (`block_rows`: 16 down to 1).
    pub rows: usize,
    /// The products' width.
    pub lanes: Lanes,
    /// `U`, `[xi][block][c_in][row in block]`.
    packed: Vec<f32>,
    /// One per output channel.
    bias: Vec<f32>,
    /// ReLU before the store.
    pub relu: bool,
}

impl Winograd3x3 {
    /// The convolution of `geometry` with weights `[c_out][c_in][3][3]` and one bias per
    /// output channel, its products at width `lanes`; `None` where [`supported`] is not or the
    /// lengths do not match.
    pub fn new(
        geometry: Conv3x3Geometry,
        oihw: &[f32],
        bias: &[f32],
        relu: bool,
        lanes: Lanes,
    ) -> Option<Self> {
        let g = geometry;
        if !supported(&g) || oihw.len() != g.c_out * g.c_in * 9 || bias.len() != g.c_out {
            return None;
        }
        let lanes = lanes.on_this_cpu();
        let rows = block_rows(g.c_out, lanes);
        let mut packed = vec![0.0; XI * g.c_out * g.c_in];
        for o in 0..g.c_out {
            for c in 0..g.c_in {
                let k = &oihw[(o * g.c_in + c) * 9..][..9];
                // U = G k G^T, in f64 so that the transform adds no rounding of its own.
                for a in 0..4 {
                    for b in 0..4 {
                        let mut u = 0.0f64;
                        for (i, ga) in G[a].iter().enumerate() {
                            for (j, gb) in G[b].iter().enumerate() {
                                u += f64::from(*ga) * f64::from(k[i * 3 + j]) * f64::from(*gb);
                            }
                        }
                        let (block, r) = (o / rows, o % rows);
                        packed
                            [(((a * 4 + b) * (g.c_out / rows) + block) * g.c_in + c) * rows + r] =
                            u as f32;
                    }
                }
            }
        }
        Some(Self {
            geometry: g,
            rows,
            lanes,
            packed,
            bias: bias.to_vec(),
            relu,
        })
    }

    /// Floats of one thread's panel scratch: `V` (`[xi][c_in][16]`) and `M` (`[xi][c_out][16]`),
    /// each position `xi_stride` apart.
    pub fn panel_scratch_len(&self) -> usize {
        XI * (xi_stride(self.geometry.c_in) + xi_stride(self.geometry.c_out))
    }

    /// Convolve `input` (`[c_in][h_in][w_in]`) into `out` (`[c_out][h_out][w_out]`) through
    /// `scratch` (the padded input, [`Conv3x3Geometry::scratch_len`] floats, overwritten).
    /// Only call where [`super::cpu_supported`].
    pub fn run(&self, input: &[f32], scratch: &mut [f32], out: &mut [f32]) {
        let g = &self.geometry;
        assert_eq!(input.len(), g.c_in * g.h_in * g.w_in, "input length");
        assert_eq!(scratch.len(), g.scratch_len(), "scratch length");
        assert_eq!(out.len(), g.c_out * g.h_out() * g.w_out(), "output length");
        assert!(super::cpu_supported(), "the CPU lacks AVX2 or FMA");
        pad_input(input, g, scratch);
        let padded: &[f32] = scratch;
        let output = SharedOut::new(out);
        let panels = g.h_out() * g.w_out() / 4 / SEGMENT_PX;
        parallel_for(panels, &|panel| {
            let tiles = PanelTiles::of(g, panel);
            with_panel_scratch(self.panel_scratch_len(), |buffer| {
                let (v, m) = buffer.split_at_mut(XI * xi_stride(g.c_in));
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the CPU has AVX2 and FMA (asserted), and AVX-512F where `lanes` says
                // so (`new` took `on_this_cpu`); the lengths are checked above, `new` admitted
                // only shapes `supported` takes, and each task writes only its own tiles'
                // output pixels.
                unsafe {
                    let wide = self.lanes == Lanes::Avx512;
                    match (tiles, wide) {
                        (
                            PanelTiles::Row {
                                tile_row,
                                first_tile,
                            },
                            true,
                        ) => transform_input_row_avx512(padded, g, tile_row, first_tile, v),
                        (
                            PanelTiles::Row {
                                tile_row,
                                first_tile,
                            },
                            false,
                        ) => transform_input_row(padded, g, tile_row, first_tile, v),
                        (PanelTiles::Scattered(origins), true) => {
                            transform_input_gathered_avx512(padded, g, &origins, v)
                        }
                        (PanelTiles::Scattered(origins), false) => {
                            transform_input_gathered(padded, g, &origins, v)
                        }
                    }
                    let args = (&*v, &self.packed[..], g, self.lanes, &mut *m);
                    match self.rows {
                        16 => multiply::<16>(args),
                        12 => multiply::<12>(args),
                        8 => multiply::<8>(args),
                        6 => multiply::<6>(args),
                        4 => multiply::<4>(args),
                        2 => multiply::<2>(args),
                        _ => multiply::<1>(args),
                    }
                    if wide {
                        transform_output_avx512(m, g, &self.bias, self.relu, &tiles, output);
                    } else {
                        transform_output(m, g, &self.bias, self.relu, &tiles, output);
                    }
                }
            })
        });
    }
}

/// The even and odd elements of the 16 floats in `lo`, `hi`: `(x0 x2 .. x14, x1 x3 .. x15)`.
///
/// # Safety
/// AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn deinterleave(
    lo: std::arch::x86_64::__m256,
    hi: std::arch::x86_64::__m256,
) -> (std::arch::x86_64::__m256, std::arch::x86_64::__m256) {
    use std::arch::x86_64::*;
    // [x0 x2 x8 x10 | x4 x6 x12 x14] per 128-bit lane, then the quarters back in order.
    let evens = _mm256_shuffle_ps::<0b10_00_10_00>(lo, hi);
    let odds = _mm256_shuffle_ps::<0b11_01_11_01>(lo, hi);
    let order =
        |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(v)));
    (order(evens), order(odds))
}

/// `v[xi][c][8 half + lane] = (B^T u)[xi]` for `u = d B` of 8 tiles (`u[i][j]`, row `i` of
/// the tile times column `j` of `B`).
///
/// # Safety
/// AVX2; `v` holds [`XI`] positions of [`xi_stride`]`(c_in)` floats and `c < c_in`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn store_transformed(
    u: &[[std::arch::x86_64::__m256; 4]; 4],
    c_in: usize,
    c: usize,
    half: usize,
    v: *mut f32,
) {
    use std::arch::x86_64::*;
    // B^T u, column by column.
    #[allow(clippy::needless_range_loop)] // j indexes the inner arrays of all four rows
    for j in 0..4 {
        let rows = [
            _mm256_sub_ps(u[0][j], u[2][j]),
            _mm256_add_ps(u[1][j], u[2][j]),
            _mm256_sub_ps(u[2][j], u[1][j]),
            _mm256_sub_ps(u[1][j], u[3][j]),
        ];
        for (a, value) in rows.into_iter().enumerate() {
            let xi = a * 4 + j;
            let at = xi * xi_stride(c_in) + c * SEGMENT_PX + 8 * half;
            _mm256_storeu_ps(v.add(at), value);
        }
    }
}

/// `d B` for one row `d0..d3` of 8 tiles.
///
/// # Safety
/// AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn row_times_b(
    [d0, d1, d2, d3]: [std::arch::x86_64::__m256; 4],
) -> [std::arch::x86_64::__m256; 4] {
    use std::arch::x86_64::*;
    [
        _mm256_sub_ps(d0, d2),
        _mm256_add_ps(d1, d2),
        _mm256_sub_ps(d2, d1),
        _mm256_sub_ps(d1, d3),
    ]
}

/// Step 3 for a row panel: `v[xi][c][lane] = (B^T d B)[xi]` for the 16 tiles `first_tile +
/// lane` of tile row `tile_row`, where `d[i][k] = padded[c][2 tile_row + i][2 tile + k]`.
///
/// # Safety
/// AVX2 and FMA; `padded` and `v` have the lengths [`Winograd3x3::run`] gives them, the
/// convolution is undilated and the panel lies inside the output.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn transform_input_row(
    padded: &[f32],
    g: &Conv3x3Geometry,
    tile_row: usize,
    first_tile: usize,
    v: &mut [f32],
) {
    use std::arch::x86_64::*;
    let (hp, wp, c_in) = (g.h_padded(), g.w_padded(), g.c_in);
    let (src, dst) = (padded.as_ptr(), v.as_mut_ptr());
    for c in 0..c_in {
        for half in 0..2 {
            let tile = first_tile + 8 * half;
            let mut u = [[_mm256_setzero_ps(); 4]; 4];
            for (i, ui) in u.iter_mut().enumerate() {
                // Columns 2 tile .. 2 tile + 17 of padded row 2 tile_row + i: the last read
                // ends at 2 (first_tile + 16) + 2 <= w_out + 2 = w_padded.
                let row = src.add((c * hp + 2 * tile_row + i) * wp + 2 * tile);
                let (e0, o0) = deinterleave(_mm256_loadu_ps(row), _mm256_loadu_ps(row.add(8)));
                let (e1, o1) =
                    deinterleave(_mm256_loadu_ps(row.add(2)), _mm256_loadu_ps(row.add(10)));
                *ui = row_times_b([e0, o0, e1, o1]);
            }
            store_transformed(&u, c_in, c, half, dst);
        }
    }
}

/// Step 3 for any panel: as [`transform_input_row`] for the tiles with top-left output pixels
/// `origins`, where `d[i][k] = padded[c][y + D i][x + D k]` (`D` the dilation), each `d[i][k]`
/// of 8 tiles one gather.
///
/// # Safety
/// AVX2 and FMA; `padded` and `v` have the lengths [`Winograd3x3::run`] gives them, the shape
/// is [`supported`] and the tiles lie inside the output.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn transform_input_gathered(
    padded: &[f32],
    g: &Conv3x3Geometry,
    origins: &[(usize, usize); SEGMENT_PX],
    v: &mut [f32],
) {
    use std::arch::x86_64::*;
    let (hp, wp, c_in, d) = (g.h_padded(), g.w_padded(), g.c_in, g.dilation);
    let (src, dst) = (padded.as_ptr(), v.as_mut_ptr());
    // Each lane's offset in a padded plane (below `i32::MAX`: `supported`); the furthest read,
    // (y + 3 D, x + 3 D), lies inside the plane since (y + D, x + D) is an output pixel.
    let lanes = |half: usize| {
        let mut at = [0i32; 8];
        for (lane, offset) in at.iter_mut().enumerate() {
            let (y, x) = origins[8 * half + lane];
            *offset = (y * wp + x) as i32;
        }
        _mm256_loadu_si256(at.as_ptr().cast())
    };
    let offsets = [lanes(0), lanes(1)];
    for c in 0..c_in {
        let plane = src.add(c * hp * wp);
        for (half, &offset) in offsets.iter().enumerate() {
            let mut u = [[_mm256_setzero_ps(); 4]; 4];
            for (i, ui) in u.iter_mut().enumerate() {
                let row = plane.add(i * d * wp);
                let at = |k: usize| _mm256_i32gather_ps::<4>(row.add(k * d), offset);
                *ui = row_times_b([at(0), at(1), at(2), at(3)]);
            }
            store_transformed(&u, c_in, c, half, dst);
        }
    }
}

/// Step 4: `m[xi][o][lane] = sum over c of U[xi][o][c] v[xi][c][lane]`, in blocks of `R`
/// output channels.
///
/// # Safety
/// AVX2 and FMA; `v`, `packed` and `m` have the lengths [`Winograd3x3`] gives them.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn multiply<const R: usize>(
    (v, packed, g, lanes, m): (&[f32], &[f32], &Conv3x3Geometry, Lanes, &mut [f32]),
) {
    use std::arch::x86_64::*;
    let (c_in, c_out) = (g.c_in, g.c_out);
    let blocks = c_out / R;
    let zero = _mm256_setzero_ps();
    for xi in 0..XI {
        let v_xi = v.as_ptr().add(xi * xi_stride(c_in));
        for block in 0..blocks {
            let u_block = packed.as_ptr().add((xi * blocks + block) * c_in * R);
            let mut acc = [[zero; 2]; R];
            super::panel_product(&mut acc, v_xi, u_block, c_in, lanes);
            for (r, lanes) in acc.iter().enumerate() {
                let at = m
                    .as_mut_ptr()
                    .add(xi * xi_stride(c_out) + (block * R + r) * SEGMENT_PX);
                _mm256_storeu_ps(at, lanes[0]);
                _mm256_storeu_ps(at.add(8), lanes[1]);
            }
        }
    }
}

/// Step 5: `Y = A^T M A + bias` (ReLU if asked) for every output channel of the panel's 16
/// tiles: a row panel's to output rows `2 tile_row`, `2 tile_row + 1`, columns `2 first_tile`
/// onwards, interleaved in registers; any other tile's pixel by pixel (`dilation` apart).
///
/// # Safety
/// AVX2; `m` has the length [`Winograd3x3`] gives it, `out` the output's, the panel lies
/// inside the output and no other thread writes its pixels meanwhile.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn transform_output(
    m: &[f32],
    g: &Conv3x3Geometry,
    bias: &[f32],
    relu: bool,
    tiles: &PanelTiles,
    out: SharedOut,
) {
    use std::arch::x86_64::*;
    let (c_out, ho, wo, d) = (g.c_out, g.h_out(), g.w_out(), g.dilation);
    let zero = _mm256_setzero_ps();
    let output = out.ptr();
    for (o, &bias_o) in bias.iter().enumerate().take(c_out) {
        let b = _mm256_set1_ps(bias_o);
        for half in 0..2 {
            let at = |xi: usize| {
                _mm256_loadu_ps(
                    m.as_ptr()
                        .add(xi * xi_stride(c_out) + o * SEGMENT_PX + 8 * half),
                )
            };
            // t = A^T M: rows 0 and 1, four columns each.
            let mut t = [[zero; 4]; 2];
            let [t0, t1] = &mut t;
            for (col, (t0c, t1c)) in t0.iter_mut().zip(t1.iter_mut()).enumerate() {
                let (m0, m1, m2, m3) = (at(col), at(4 + col), at(8 + col), at(12 + col));
                *t0c = _mm256_add_ps(_mm256_add_ps(m0, m1), m2);
                *t1c = _mm256_sub_ps(_mm256_sub_ps(m1, m2), m3);
            }
            for (p, tp) in t.iter().enumerate() {
                // Y[p] = t[p] A: the tile's left and right output pixel.
                let mut left = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(tp[0], tp[1]), tp[2]), b);
                let mut right = _mm256_add_ps(_mm256_sub_ps(_mm256_sub_ps(tp[1], tp[2]), tp[3]), b);
                if relu {
                    left = _mm256_max_ps(left, zero);
                    right = _mm256_max_ps(right, zero);
                }
                let plane = output.add(o * ho * wo);
                match *tiles {
                    PanelTiles::Row {
                        tile_row,
                        first_tile,
                    } => {
                        // Interleave: pixel 2 lane is `left`, 2 lane + 1 is `right`.
                        let lo = _mm256_unpacklo_ps(left, right);
                        let hi = _mm256_unpackhi_ps(left, right);
                        let first = _mm256_permute2f128_ps::<0x20>(lo, hi);
                        let second = _mm256_permute2f128_ps::<0x31>(lo, hi);
                        let y = 2 * tile_row + p;
                        let x = 2 * (first_tile + 8 * half);
                        let row = plane.add(y * wo + x);
                        _mm256_storeu_ps(row, first);
                        _mm256_storeu_ps(row.add(8), second);
                    }
                    PanelTiles::Scattered(origins) => {
                        let (mut lefts, mut rights) = ([0.0f32; 8], [0.0f32; 8]);
                        _mm256_storeu_ps(lefts.as_mut_ptr(), left);
                        _mm256_storeu_ps(rights.as_mut_ptr(), right);
                        for (lane, &(y, x)) in origins[8 * half..8 * half + 8].iter().enumerate() {
                            let at = plane.add((y + p * d) * wo + x);
                            *at = lefts[lane];
                            *at.add(d) = rights[lane];
                        }
                    }
                }
            }
        }
    }
}

// The transforms in 16-lane registers (AVX-512F): one register holds a panel's 16 tiles where
// the AVX2 forms above take two halves of 8; each lane does the same additions in the same
// order, so the results are the same bits.

/// [`store_transformed`] for all 16 tiles at once.
///
/// # Safety
/// AVX-512F; as [`store_transformed`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn store_transformed_avx512(
    u: &[[std::arch::x86_64::__m512; 4]; 4],
    c_in: usize,
    c: usize,
    v: *mut f32,
) {
    use std::arch::x86_64::*;
    #[allow(clippy::needless_range_loop)] // j indexes the inner arrays of all four rows
    for j in 0..4 {
        let rows = [
            _mm512_sub_ps(u[0][j], u[2][j]),
            _mm512_add_ps(u[1][j], u[2][j]),
            _mm512_sub_ps(u[2][j], u[1][j]),
            _mm512_sub_ps(u[1][j], u[3][j]),
        ];
        for (a, value) in rows.into_iter().enumerate() {
            let xi = a * 4 + j;
            _mm512_storeu_ps(v.add(xi * xi_stride(c_in) + c * SEGMENT_PX), value);
        }
    }
}

/// [`row_times_b`] on 16 lanes.
///
/// # Safety
/// AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn row_times_b_avx512(
    [d0, d1, d2, d3]: [std::arch::x86_64::__m512; 4],
) -> [std::arch::x86_64::__m512; 4] {
    use std::arch::x86_64::*;
    [
        _mm512_sub_ps(d0, d2),
        _mm512_add_ps(d1, d2),
        _mm512_sub_ps(d2, d1),
        _mm512_sub_ps(d1, d3),
    ]
}

/// [`transform_input_row`] in 16-lane registers: each padded row's 34 columns as two pairs of
/// loads, de-interleaved by one permutation each.
///
/// # Safety
/// AVX-512F; as [`transform_input_row`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transform_input_row_avx512(
    padded: &[f32],
    g: &Conv3x3Geometry,
    tile_row: usize,
    first_tile: usize,
    v: &mut [f32],
) {
    use std::arch::x86_64::*;
    let (hp, wp, c_in) = (g.h_padded(), g.w_padded(), g.c_in);
    let (src, dst) = (padded.as_ptr(), v.as_mut_ptr());
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    for c in 0..c_in {
        let mut u = [[_mm512_setzero_ps(); 4]; 4];
        for (i, ui) in u.iter_mut().enumerate() {
            // Columns 2 first_tile .. + 33 of padded row 2 tile_row + i, as in the AVX2 form.
            let row = src.add((c * hp + 2 * tile_row + i) * wp + 2 * first_tile);
            let (a, b) = (_mm512_loadu_ps(row), _mm512_loadu_ps(row.add(16)));
            let (a2, b2) = (_mm512_loadu_ps(row.add(2)), _mm512_loadu_ps(row.add(18)));
            *ui = row_times_b_avx512([
                _mm512_permutex2var_ps(a, even, b),
                _mm512_permutex2var_ps(a, odd, b),
                _mm512_permutex2var_ps(a2, even, b2),
                _mm512_permutex2var_ps(a2, odd, b2),
            ]);
        }
        store_transformed_avx512(&u, c_in, c, dst);
    }
}

/// [`transform_input_gathered`] in 16-lane gathers.
///
/// # Safety
/// AVX-512F; as [`transform_input_gathered`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transform_input_gathered_avx512(
    padded: &[f32],
    g: &Conv3x3Geometry,
    origins: &[(usize, usize); SEGMENT_PX],
    v: &mut [f32],
) {
    use std::arch::x86_64::*;
    let (hp, wp, c_in, d) = (g.h_padded(), g.w_padded(), g.c_in, g.dilation);
    let (src, dst) = (padded.as_ptr(), v.as_mut_ptr());
    let mut at = [0i32; SEGMENT_PX];
    for (offset, (y, x)) in at.iter_mut().zip(origins) {
        *offset = (y * wp + x) as i32;
    }
    let offsets = _mm512_loadu_si512(at.as_ptr().cast());
    for c in 0..c_in {
        let plane = src.add(c * hp * wp);
        let mut u = [[_mm512_setzero_ps(); 4]; 4];
        for (i, ui) in u.iter_mut().enumerate() {
            let row = plane.add(i * d * wp);
            let at = |k: usize| _mm512_i32gather_ps::<4>(offsets, row.add(k * d));
            *ui = row_times_b_avx512([at(0), at(1), at(2), at(3)]);
        }
        store_transformed_avx512(&u, c_in, c, dst);
    }
}

/// [`transform_output`] in 16-lane registers.
///
/// # Safety
/// AVX-512F; as [`transform_output`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transform_output_avx512(
    m: &[f32],
    g: &Conv3x3Geometry,
    bias: &[f32],
    relu: bool,
    tiles: &PanelTiles,
    out: SharedOut,
) {
    use std::arch::x86_64::*;
    let (c_out, ho, wo, d) = (g.c_out, g.h_out(), g.w_out(), g.dilation);
    let zero = _mm512_setzero_ps();
    let output = out.ptr();
    // Pixel 2 lane is `left`, 2 lane + 1 `right`: lanes 0..8 into the first 16 pixels.
    let first = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let second = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    for (o, &bias_o) in bias.iter().enumerate().take(c_out) {
        let b = _mm512_set1_ps(bias_o);
        let at =
            |xi: usize| _mm512_loadu_ps(m.as_ptr().add(xi * xi_stride(c_out) + o * SEGMENT_PX));
        let mut t = [[zero; 4]; 2];
        let [t0, t1] = &mut t;
        for (col, (t0c, t1c)) in t0.iter_mut().zip(t1.iter_mut()).enumerate() {
            let (m0, m1, m2, m3) = (at(col), at(4 + col), at(8 + col), at(12 + col));
            *t0c = _mm512_add_ps(_mm512_add_ps(m0, m1), m2);
            *t1c = _mm512_sub_ps(_mm512_sub_ps(m1, m2), m3);
        }
        let plane = output.add(o * ho * wo);
        for (p, tp) in t.iter().enumerate() {
            let mut left = _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(tp[0], tp[1]), tp[2]), b);
            let mut right = _mm512_add_ps(_mm512_sub_ps(_mm512_sub_ps(tp[1], tp[2]), tp[3]), b);
            if relu {
                left = _mm512_max_ps(left, zero);
                right = _mm512_max_ps(right, zero);
            }
            match *tiles {
                PanelTiles::Row {
                    tile_row,
                    first_tile,
                } => {
                    let row = plane.add((2 * tile_row + p) * wo + 2 * first_tile);
                    _mm512_storeu_ps(row, _mm512_permutex2var_ps(left, first, right));
                    _mm512_storeu_ps(row.add(16), _mm512_permutex2var_ps(left, second, right));
                }
                PanelTiles::Scattered(origins) => {
                    let (mut lefts, mut rights) = ([0.0f32; 16], [0.0f32; 16]);
                    _mm512_storeu_ps(lefts.as_mut_ptr(), left);
                    _mm512_storeu_ps(rights.as_mut_ptr(), right);
                    for (lane, &(y, x)) in origins.iter().enumerate() {
                        let at = plane.add((y + p * d) * wo + x);
                        *at = lefts[lane];
                        *at.add(d) = rights[lane];
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::conv3x3::tests::check_3x3;
    use super::super::tests::{assert_same_widths, lanes_here};
    use super::*;

    fn check(g: Conv3x3Geometry, relu: bool) {
        // The transforms' sums of up to 4 and 9 terms add their rounding to each product's.
        let mut outputs = vec![];
        for lanes in lanes_here() {
            outputs.push(check_3x3(
                g,
                relu,
                g.c_in * 9 * 4,
                |w, b| Winograd3x3::new(g, w, b, relu, lanes),
                |k, x, scratch, out| k.run(x, scratch, out),
            ));
        }
        assert_same_widths(&outputs, &format!("{g:?}"));
    }

    fn geometry(c_in: usize, c_out: usize, h: usize, w: usize, pad: usize) -> Conv3x3Geometry {
        Conv3x3Geometry {
            c_in,
            c_out,
            h_in: h,
            w_in: w,
            pad_top: pad,
            pad_bottom: pad,
            pad_left: pad,
            pad_right: pad,
            dilation: 1,
        }
    }

    #[test]
    fn winograd_is_the_convolution_for_every_block_size() {
        for (c_in, c_out, relu) in [
            (48, 48, true),
            (64, 48, false),
            (5, 4, true),
            (3, 2, false),
            (7, 5, true),
        ] {
            check(geometry(c_in, c_out, 32, 32, 1), relu);
        }
        // Two panels per tile row, several tile rows.
        check(geometry(6, 12, 10, 64, 1), true);
    }

    #[test]
    fn uneven_and_missing_padding_are_the_definitions() {
        let mut g = geometry(3, 6, 34, 34, 0);
        g.h_in = 8;
        check(g, false);
        let mut g = geometry(4, 6, 32, 31, 0);
        g.pad_top = 1;
        g.pad_bottom = 1;
        g.pad_left = 2;
        g.pad_right = 1;
        check(g, true);
    }

    fn dilated(c_in: usize, c_out: usize, h: usize, w: usize, dilation: usize) -> Conv3x3Geometry {
        Conv3x3Geometry {
            dilation,
            ..geometry(c_in, c_out, h, w, dilation)
        }
    }

    #[test]
    fn dilated_convolutions_run_phase_by_phase() {
        // The model's enc3 pair: 16x16 at dilation 2, one phase a panel.
        check(dilated(64, 64, 16, 16, 2), true);
        check(dilated(5, 6, 16, 16, 2), false);
        // Panels across phases (8 tiles a phase) and across tile rows, dilation 3, and uneven
        // padding.
        check(dilated(3, 4, 8, 16, 2), true);
        check(dilated(4, 2, 24, 24, 3), false);
        let mut g = dilated(3, 4, 16, 16, 2);
        g.pad_top = 1;
        g.pad_bottom = 3;
        check(g, true);
    }

    #[test]
    fn undilated_panels_that_are_not_one_tile_row_are_gathered() {
        // 8 tiles a tile row: each panel spans two.
        check(geometry(4, 6, 16, 16, 1), true);
        check(geometry(3, 4, 8, 32, 1), false);
    }

    #[test]
    fn shapes_the_tiles_do_not_cover_are_not_taken() {
        let odd_rows = geometry(4, 8, 31, 32, 1);
        let part_panel = geometry(4, 8, 8, 4, 1);
        let odd_phase_rows = dilated(4, 8, 14, 16, 2);
        for g in [odd_rows, part_panel, odd_phase_rows] {
            assert!(!supported(&g), "{g:?}");
            assert!(
                Winograd3x3::new(g, &vec![0.0; 8 * 4 * 9], &[0.0; 8], false, Lanes::Avx2).is_none()
            );
        }
    }
}
