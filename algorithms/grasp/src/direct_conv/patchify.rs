//! The convolution whose kernel equals its stride (`f x f`, stride `f`, no padding): the
//! models' stem (f = 4), their SpaceToDepth downsamplings (f = 2) and 1x1 heads (f = 1).
//!
//! Each output pixel reads its own `f x f` patch of every input channel and no other, so the
//! convolution is one matrix product: `K = c_in f^2` patch values by `N = h_out w_out` pixels.
//! For every panel of 16 consecutive output pixels:
//! 1. Their patches are gathered into one `[K][16]` panel (at most `K x 64` bytes, in L1; a
//!    whole `[K][N]` matrix would be 1 MiB for the stem and go out to L3 and back).
//! 2. For every block of `R` output channels, `R x 2` eight-lane accumulators start at the bias
//!    and take, for every patch value `k`, two loads of panel row `k` and `R` weight broadcasts
//!    (weights packed `[block][k][channel in block]`).
//! 3. ReLU, where the model follows the convolution with one, is applied before the store.
//!
//! Panels are independent: they are split over this thread's [`super::team`] in tasks of
//! [`PANELS_PER_TASK`], each thread gathering into its own scratch.

use super::team::{parallel_for, SharedOut};
use super::{block_rows, with_panel_scratch, Lanes, SEGMENT_PX};

/// Panels per task of the team (64 pixels: a few microseconds of work on the models' shapes).
pub const PANELS_PER_TASK: usize = 4;

/// The shape of one patch convolution: NCHW, batch 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PatchGeometry {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Input height.
    pub h_in: usize,
    /// Input width.
    pub w_in: usize,
    /// Kernel side and stride.
    pub factor: usize,
}

impl PatchGeometry {
    /// Output height.
    pub fn h_out(&self) -> usize {
        self.h_in / self.factor.max(1)
    }

    /// Output width.
    pub fn w_out(&self) -> usize {
        self.w_in / self.factor.max(1)
    }

    /// Patch values per pixel, `c_in f^2`.
    pub fn k(&self) -> usize {
        self.c_in * self.factor * self.factor
    }

    /// Output pixels.
    pub fn n(&self) -> usize {
        self.h_out() * self.w_out()
    }

    /// Floats of one panel.
    pub fn scratch_len(&self) -> usize {
        self.k() * SEGMENT_PX
    }

    /// Whether the kernel runs this shape: the input tiles into whole patches (as ONNX would
    /// otherwise drop the remainder) and the pixels into whole 16-pixel panels.
    pub fn supported(&self) -> bool {
        self.c_in > 0
            && self.c_out > 0
            && self.factor > 0
            && self.h_in.is_multiple_of(self.factor)
            && self.w_in.is_multiple_of(self.factor)
            && self.n() > 0
            && self.n().is_multiple_of(SEGMENT_PX)
    }
}

/// A patch convolution with its weights in the kernel's order.
#[derive(Debug, Clone, PartialEq)]
pub struct Patchify {
    /// The shape.
    pub geometry: PatchGeometry,
    /// Output channels per block (`block_rows`: 16 down to 1).
    pub rows: usize,
    /// The products' width.
    pub lanes: Lanes,
    /// `[block][k][row in block]`.
    packed: Vec<f32>,
    /// One per output channel.
    bias: Vec<f32>,
    /// ReLU before the store.
    pub relu: bool,
}

impl Patchify {
    /// The convolution of `geometry` with weights `[c_out][c_in][f][f]` and one bias per output
    /// channel, its products at width `lanes`; `None` when the shape is not
    /// [`PatchGeometry::supported`] or the lengths do not match it.
    pub fn new(
        geometry: PatchGeometry,
        oihw: &[f32],
        bias: &[f32],
        relu: bool,
        lanes: Lanes,
    ) -> Option<Self> {
        let g = geometry;
        let k = g.k();
        if !g.supported() || oihw.len() != g.c_out * k || bias.len() != g.c_out {
            return None;
        }
        let lanes = lanes.on_this_cpu();
        let rows = block_rows(g.c_out, lanes);
        let mut packed = vec![0.0; oihw.len()];
        for block in 0..g.c_out / rows {
            for kk in 0..k {
                for r in 0..rows {
                    packed[(block * k + kk) * rows + r] = oihw[(block * rows + r) * k + kk];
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

    /// Convolve `input` (`[c_in][h_in][w_in]`) into `out` (`[c_out][h_out][w_out]`), each
    /// thread gathering panels into its own scratch ([`PatchGeometry::scratch_len`] floats).
    /// Only call where [`super::cpu_supported`].
    pub fn run(&self, input: &[f32], out: &mut [f32]) {
        let g = &self.geometry;
        assert_eq!(input.len(), g.c_in * g.h_in * g.w_in, "input length");
        assert_eq!(out.len(), g.c_out * g.n(), "output length");
        assert!(super::cpu_supported(), "the CPU lacks AVX2 or FMA");
        let panels = g.n() / SEGMENT_PX;
        let output = SharedOut::new(out);
        let (w, b, relu, lanes) = (&self.packed[..], &self.bias[..], self.relu, self.lanes);
        parallel_for(panels.div_ceil(PANELS_PER_TASK), &|task| {
            let first = task * PANELS_PER_TASK;
            with_panel_scratch(g.scratch_len(), |scratch| {
                for panel in first..(first + PANELS_PER_TASK).min(panels) {
                    gather_panel(input, g, panel, scratch);
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: the CPU has AVX2 and FMA (asserted), and AVX-512F where `lanes`
                    // says so (`new` took `on_this_cpu`); the lengths are checked above and
                    // `new` admitted only whole 16-pixel panels, which is all the kernel
                    // assumes; each task writes only its own panels' pixels.
                    unsafe {
                        let args = (&*scratch, g, panel, w, b, relu, lanes, output);
                        match self.rows {
                            16 => kernel::<16>(args),
                            12 => kernel::<12>(args),
                            8 => kernel::<8>(args),
                            6 => kernel::<6>(args),
                            4 => kernel::<4>(args),
                            2 => kernel::<2>(args),
                            _ => kernel::<1>(args),
                        }
                    }
                }
            })
        });
    }
}

/// Step 1: `buffer[k][lane] = input[c][f y + i][f x + j]` for pixel `n = 16 panel + lane =
/// y w_out + x` and patch value `k = (c f + i) f + j` (the weights' own order). The panel's
/// pixels are one or more runs along output rows; each run reads `f len` adjacent inputs per
/// channel and patch row and deals them out to the `f` panel rows ([`deal`]).
fn gather_panel(input: &[f32], g: &PatchGeometry, panel: usize, buffer: &mut [f32]) {
    let (f, wo) = (g.factor, g.w_out());
    let mut lane = 0;
    while lane < SEGMENT_PX {
        let n = panel * SEGMENT_PX + lane;
        let (y, x) = (n / wo, n % wo);
        let len = (SEGMENT_PX - lane).min(wo - x);
        for c in 0..g.c_in {
            for i in 0..f {
                let rows = &mut buffer[(c * f + i) * f * SEGMENT_PX..][..f * SEGMENT_PX];
                let src = &input[(c * g.h_in + f * y + i) * g.w_in + f * x..][..f * len];
                deal(src, f, rows, lane);
            }
        }
        lane += len;
    }
}

/// `rows[j * 16 + lane + t] = src[t f + j]` for `j < f` and `t < src.len() / f`: the
/// de-interleave of `f` patch columns: a copy for f = 1, AVX2 shuffles for f = 2 and 4 in
/// steps of 8 pixels.
fn deal(src: &[f32], f: usize, rows: &mut [f32], lane: usize) {
    let len = src.len() / f;
    if f == 1 {
        rows[lane..lane + len].copy_from_slice(src);
        return;
    }
    let mut t = 0;
    #[cfg(target_arch = "x86_64")]
    if f == 2 || f == 4 {
        while t + 8 <= len {
            // SAFETY: the CPU has AVX2 (Patchify::run asserts it); `src` holds f (t + 8)
            // values and each row j of `rows` holds lane + t + 8 <= 16 of its 16.
            unsafe {
                if f == 2 {
                    deal2x8(src[2 * t..][..16].as_ptr(), rows, lane + t);
                } else {
                    deal4x8(src[4 * t..][..32].as_ptr(), rows, lane + t);
                }
            }
            t += 8;
        }
    }
    for (t, patch) in src.chunks_exact(f).enumerate().skip(t) {
        for (j, &v) in patch.iter().enumerate() {
            rows[j * SEGMENT_PX + lane + t] = v;
        }
    }
}

/// Eight pixels of f = 2: 16 inputs `a0 b0 a1 b1 ..` to `a0..a7` and `b0..b7`.
///
/// # Safety
/// AVX2; 16 floats at `src`; `at + 8 <= 16` and `rows` holds 2 x 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn deal2x8(src: *const f32, rows: &mut [f32], at: usize) {
    use std::arch::x86_64::*;
    let (v0, v1) = (_mm256_loadu_ps(src), _mm256_loadu_ps(src.add(8)));
    // [a0 a1 a4 a5 | a2 a3 a6 a7] per 128-bit lane, then the quarters back in order.
    let evens = _mm256_shuffle_ps::<0b10_00_10_00>(v0, v1);
    let odds = _mm256_shuffle_ps::<0b11_01_11_01>(v0, v1);
    let order =
        |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(v)));
    _mm256_storeu_ps(rows[at..][..8].as_mut_ptr(), order(evens));
    _mm256_storeu_ps(rows[SEGMENT_PX + at..][..8].as_mut_ptr(), order(odds));
}

/// Eight pixels of f = 4: 32 inputs, four per pixel, to four rows of eight.
///
/// # Safety
/// AVX2; 32 floats at `src`; `at + 8 <= 16` and `rows` holds 4 x 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn deal4x8(src: *const f32, rows: &mut [f32], at: usize) {
    use std::arch::x86_64::*;
    // v_q holds pixels 2q (low lane) and 2q + 1 (high lane), four values each.
    let v0 = _mm256_loadu_ps(src);
    let v1 = _mm256_loadu_ps(src.add(8));
    let v2 = _mm256_loadu_ps(src.add(16));
    let v3 = _mm256_loadu_ps(src.add(24));
    // A 4x4 transpose in each 128-bit lane: column j of pixels 0, 2, 4, 6 | 1, 3, 5, 7.
    let t0 = _mm256_unpacklo_ps(v0, v1);
    let t1 = _mm256_unpackhi_ps(v0, v1);
    let t2 = _mm256_unpacklo_ps(v2, v3);
    let t3 = _mm256_unpackhi_ps(v2, v3);
    let c0 = _mm256_shuffle_ps::<0b01_00_01_00>(t0, t2);
    let c1 = _mm256_shuffle_ps::<0b11_10_11_10>(t0, t2);
    let c2 = _mm256_shuffle_ps::<0b01_00_01_00>(t1, t3);
    let c3 = _mm256_shuffle_ps::<0b11_10_11_10>(t1, t3);
    // Pixels 0, 2, 4, 6, 1, 3, 5, 7 back to 0..7.
    let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    for (j, col) in [c0, c1, c2, c3].into_iter().enumerate() {
        let v = _mm256_permutevar8x32_ps(col, order);
        _mm256_storeu_ps(rows[j * SEGMENT_PX + at..][..8].as_mut_ptr(), v);
    }
}

/// Step 2 for one panel, in blocks of `R` output channels.
///
/// # Safety
/// The CPU has AVX2 and FMA; the slices and `out` have the lengths [`Patchify::run`] checks
/// and the pixels are whole panels; no other thread writes this panel's pixels meanwhile.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::type_complexity)] // the arguments as one tuple: one line per block size
unsafe fn kernel<const R: usize>(
    (buffer, g, panel, packed, bias, relu, lanes, out): (
        &[f32],
        &PatchGeometry,
        usize,
        &[f32],
        &[f32],
        bool,
        Lanes,
        SharedOut,
    ),
) {
    use std::arch::x86_64::*;
    let (k, n) = (g.k(), g.n());
    let output = out.ptr();
    let zero = _mm256_setzero_ps();
    let p = buffer.as_ptr();
    {
        for block in 0..g.c_out / R {
            let w_block = packed.as_ptr().add(block * k * R);
            let mut acc = [[zero; 2]; R];
            for (r, lanes) in acc.iter_mut().enumerate() {
                let b = _mm256_set1_ps(bias[block * R + r]);
                *lanes = [b, b];
            }
            super::panel_product(&mut acc, p, w_block, k, lanes);
            for (r, lanes) in acc.iter().enumerate() {
                let (lo, hi) = if relu {
                    (_mm256_max_ps(lanes[0], zero), _mm256_max_ps(lanes[1], zero))
                } else {
                    (lanes[0], lanes[1])
                };
                let o = output.add((block * R + r) * n + panel * SEGMENT_PX);
                _mm256_storeu_ps(o, lo);
                _mm256_storeu_ps(o.add(8), hi);
            }
        }
    }
}

/// The convolution by its definition, for tests: `out[o][y][x] = bias[o] + sum over c, i, j
/// of w[o][c][i][j] * input[c][f y + i][f x + j]`, then ReLU if asked.
pub fn reference(
    input: &[f32],
    g: &PatchGeometry,
    oihw: &[f32],
    bias: &[f32],
    relu: bool,
    out: &mut [f32],
) {
    let f = g.factor;
    for o in 0..g.c_out {
        for y in 0..g.h_out() {
            for x in 0..g.w_out() {
                let mut sum = bias[o];
                for c in 0..g.c_in {
                    for i in 0..f {
                        for j in 0..f {
                            sum += oihw[((o * g.c_in + c) * f + i) * f + j]
                                * input[(c * g.h_in + f * y + i) * g.w_in + f * x + j];
                        }
                    }
                }
                out[(o * g.h_out() + y) * g.w_out() + x] = if relu { sum.max(0.0) } else { sum };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{
        assert_close, assert_same_on_a_team, assert_same_widths, lanes_here, pseudo_random,
    };
    use super::*;

    fn check(g: PatchGeometry, relu: bool) {
        let input = pseudo_random(g.c_in * g.h_in * g.w_in, 4);
        let weights = pseudo_random(g.c_out * g.k(), 5);
        let bias = pseudo_random(g.c_out, 6);
        let mut expected = vec![0.0; g.c_out * g.n()];
        reference(&input, &g, &weights, &bias, relu, &mut expected);
        if !super::super::cpu_supported() {
            return;
        }
        let mut outputs = vec![];
        for lanes in lanes_here() {
            let conv = Patchify::new(g, &weights, &bias, relu, lanes).expect("a supported shape");
            let mut out = vec![f32::NAN; expected.len()];
            conv.run(&input, &mut out);
            let what = format!("{g:?} {lanes:?} rows {}", conv.rows);
            assert_close(&out, &expected, g.k(), &what);
            // Split over a team of three: the same values, bit for bit.
            assert_same_on_a_team(&out, &what, |split| conv.run(&input, split));
            outputs.push(out);
        }
        assert_same_widths(&outputs, &format!("{g:?}"));
    }

    #[test]
    fn the_kernel_is_the_convolution_for_every_factor_and_block_size() {
        for (c_in, c_out, side, factor, relu) in [
            (4, 16, 64, 4, true),
            (16, 48, 32, 2, true),
            (48, 64, 16, 2, false),
            (48, 64, 16, 1, false),
            (3, 5, 24, 3, true),
            (2, 2, 8, 2, false),
            (3, 24, 16, 2, true),
            (5, 8, 16, 1, false),
        ] {
            check(
                PatchGeometry {
                    c_in,
                    c_out,
                    h_in: side,
                    w_in: side,
                    factor,
                },
                relu,
            );
        }
    }

    #[test]
    fn shapes_with_a_remainder_are_not_taken() {
        let partial_patch = PatchGeometry {
            c_in: 1,
            c_out: 4,
            h_in: 33,
            w_in: 32,
            factor: 2,
        };
        let partial_panel = PatchGeometry {
            c_in: 1,
            c_out: 4,
            h_in: 6,
            w_in: 6,
            factor: 2,
        };
        assert!(!partial_patch.supported() && !partial_panel.supported());
        assert!(Patchify::new(partial_panel, &[0.0; 16], &[0.0; 4], false, Lanes::Avx2).is_none());
    }
}
