//! The stride-1 3x3 convolution, direct: no im2col, nothing packed per run.
//!
//! An output row's 16 consecutive pixels read 16 consecutive inputs for every tap, so:
//! 1. The input is copied into a zero-padded buffer (the padding is then only reads past the
//!    row's ends).
//! 2. For every output row, block of `R` output channels and 16-pixel segment, `R x 2`
//!    eight-lane accumulators start at the bias and take, for every input channel and tap, two
//!    loads of the shifted input row and `R` weight broadcasts: `2R` fused multiply-adds.
//!    Rows run outermost, so one band of input rows stays in L1 while the blocks' weights
//!    (packed `[block][input channel][tap][channel in block]`, adjacent for one tap) stream
//!    from L2.
//! 3. ReLU, where the model follows the convolution with one, is applied before the store.
//!
//! Both steps are split over this thread's [`super::team`]: the copy by input channel, the
//! convolution by output row.

use super::team::{parallel_for, SharedOut};
use super::{block_rows, Lanes, SEGMENT_PX};

/// The shape of one 3x3 convolution: NCHW, batch 1, stride 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Conv3x3Geometry {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Input height (before padding).
    pub h_in: usize,
    /// Input width (before padding).
    pub w_in: usize,
    /// Zero rows above the input.
    pub pad_top: usize,
    /// Zero rows below it.
    pub pad_bottom: usize,
    /// Zero columns left of it.
    pub pad_left: usize,
    /// Zero columns right of it.
    pub pad_right: usize,
    /// Dilation (the same on both axes): taps are `dilation` pixels apart.
    pub dilation: usize,
}

impl Conv3x3Geometry {
    /// Padded input height.
    pub fn h_padded(&self) -> usize {
        self.h_in + self.pad_top + self.pad_bottom
    }

    /// Padded input width.
    pub fn w_padded(&self) -> usize {
        self.w_in + self.pad_left + self.pad_right
    }

    /// Output height (0 when the padded input is shorter than the dilated kernel).
    pub fn h_out(&self) -> usize {
        self.h_padded().saturating_sub(2 * self.dilation)
    }

    /// Output width.
    pub fn w_out(&self) -> usize {
        self.w_padded().saturating_sub(2 * self.dilation)
    }

    /// Floats of the padded copy.
    pub fn scratch_len(&self) -> usize {
        self.c_in * self.h_padded() * self.w_padded()
    }

    /// Whether the kernel runs this shape: an output row of whole 16-pixel segments.
    pub fn supported(&self) -> bool {
        self.c_in > 0
            && self.c_out > 0
            && self.dilation > 0
            && self.h_out() > 0
            && self.w_out() > 0
            && self.w_out().is_multiple_of(SEGMENT_PX)
    }
}

/// A 3x3 convolution with its weights in the kernel's order.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv3x3 {
    /// The shape.
    pub geometry: Conv3x3Geometry,
    /// Output channels per block (6, 4, 2 or 1).
    pub rows: usize,
    /// `[block][c_in][tap][row in block]`.
    packed: Vec<f32>,
    /// One per output channel.
    bias: Vec<f32>,
    /// ReLU before the store.
    pub relu: bool,
}

impl Conv3x3 {
    /// The convolution of `geometry` with weights `[c_out][c_in][3][3]` and one bias per
    /// output channel; `None` when the shape is not [`Conv3x3Geometry::supported`] or the
    /// lengths do not match it.
    pub fn new(geometry: Conv3x3Geometry, oihw: &[f32], bias: &[f32], relu: bool) -> Option<Self> {
        let g = geometry;
        if !g.supported() || oihw.len() != g.c_out * g.c_in * 9 || bias.len() != g.c_out {
            return None;
        }
        let rows = block_rows(g.c_out, Lanes::Avx2);
        let mut packed = vec![0.0; oihw.len()];
        for block in 0..g.c_out / rows {
            for c in 0..g.c_in {
                for tap in 0..9 {
                    for r in 0..rows {
                        packed[((block * g.c_in + c) * 9 + tap) * rows + r] =
                            oihw[((block * rows + r) * g.c_in + c) * 9 + tap];
                    }
                }
            }
        }
        Some(Self {
            geometry: g,
            rows,
            packed,
            bias: bias.to_vec(),
            relu,
        })
    }

    /// Convolve `input` (`[c_in][h_in][w_in]`) into `out` (`[c_out][h_out][w_out]`) through
    /// `scratch` ([`Conv3x3Geometry::scratch_len`] floats, overwritten). Only call where
    /// [`super::cpu_supported`].
    pub fn run(&self, input: &[f32], scratch: &mut [f32], out: &mut [f32]) {
        let g = &self.geometry;
        assert_eq!(input.len(), g.c_in * g.h_in * g.w_in, "input length");
        assert_eq!(scratch.len(), g.scratch_len(), "scratch length");
        assert_eq!(out.len(), g.c_out * g.h_out() * g.w_out(), "output length");
        assert!(super::cpu_supported(), "the CPU lacks AVX2 or FMA");
        pad_input(input, g, scratch);
        let padded: &[f32] = scratch;
        let output = SharedOut::new(out);
        let (w, b, relu) = (&self.packed[..], &self.bias[..], self.relu);
        parallel_for(g.h_out(), &|y| {
            let rows = y..y + 1;
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX2 and FMA (asserted); the lengths are checked above and
            // `new` admitted only whole 16-pixel output rows, which is all the kernel
            // assumes; each task writes output row `y` of every channel and nothing else.
            unsafe {
                match self.rows {
                    6 => kernel::<6>(padded, g, w, b, relu, output, rows),
                    4 => kernel::<4>(padded, g, w, b, relu, output, rows),
                    2 => kernel::<2>(padded, g, w, b, relu, output, rows),
                    _ => kernel::<1>(padded, g, w, b, relu, output, rows),
                }
            }
        });
    }
}

/// Copy `input` (`[c_in][h_in][w_in]`) into `padded` (`[c_in][h_padded][w_padded]`) with
/// zeros around it, one task per channel.
pub(super) fn pad_input(input: &[f32], g: &Conv3x3Geometry, padded: &mut [f32]) {
    let (hp, wp) = (g.h_padded(), g.w_padded());
    assert_eq!(padded.len(), g.c_in * hp * wp, "padded length");
    let planes = SharedOut::new(padded);
    parallel_for(g.c_in, &|c| {
        // SAFETY: plane `c` lies inside `padded` (length asserted) and only this task writes it.
        let plane =
            unsafe { std::slice::from_raw_parts_mut(planes.ptr().add(c * hp * wp), hp * wp) };
        plane[..g.pad_top * wp].fill(0.0);
        plane[(g.pad_top + g.h_in) * wp..].fill(0.0);
        for y in 0..g.h_in {
            let row = &mut plane[(g.pad_top + y) * wp..(g.pad_top + y + 1) * wp];
            row[..g.pad_left].fill(0.0);
            row[g.pad_left + g.w_in..].fill(0.0);
            let src = &input[(c * g.h_in + y) * g.w_in..(c * g.h_in + y + 1) * g.w_in];
            row[g.pad_left..g.pad_left + g.w_in].copy_from_slice(src);
        }
    });
}

/// Step 2 of the module docs for output rows `rows`, in blocks of `R` output channels.
///
/// # Safety
/// The CPU has AVX2 and FMA; the slices and `out` have the lengths [`Conv3x3::run`] checks,
/// `w_out` is a multiple of 16 and `rows` lies within `h_out`; no other thread writes these
/// rows of `out` meanwhile.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel<const R: usize>(
    padded: &[f32],
    g: &Conv3x3Geometry,
    packed: &[f32],
    bias: &[f32],
    relu: bool,
    out: SharedOut,
    rows: std::ops::Range<usize>,
) {
    use std::arch::x86_64::*;
    let (hp, wp, ho, wo, d) = (g.h_padded(), g.w_padded(), g.h_out(), g.w_out(), g.dilation);
    let input = padded.as_ptr();
    let output = out.ptr();
    let block_len = g.c_in * 9 * R;
    let zero = _mm256_setzero_ps();
    for y in rows {
        for block in 0..g.c_out / R {
            let w_block = packed.as_ptr().add(block * block_len);
            for x0 in (0..wo).step_by(SEGMENT_PX) {
                let mut acc = [[zero; 2]; R];
                for (r, lanes) in acc.iter_mut().enumerate() {
                    let b = _mm256_set1_ps(bias[block * R + r]);
                    *lanes = [b, b];
                }
                for c in 0..g.c_in {
                    let w_channel = w_block.add(c * 9 * R);
                    for ky in 0..3 {
                        // Row y + ky d of channel c from column x0: the last load ends at
                        // x0 + 16 + 2d <= w_out + 2d = w_padded.
                        let row = input.add((c * hp + y + ky * d) * wp + x0);
                        for kx in 0..3 {
                            let lo = _mm256_loadu_ps(row.add(kx * d));
                            let hi = _mm256_loadu_ps(row.add(kx * d + 8));
                            let w_tap = w_channel.add((ky * 3 + kx) * R);
                            for (r, lanes) in acc.iter_mut().enumerate() {
                                let w = _mm256_broadcast_ss(&*w_tap.add(r));
                                lanes[0] = _mm256_fmadd_ps(w, lo, lanes[0]);
                                lanes[1] = _mm256_fmadd_ps(w, hi, lanes[1]);
                            }
                        }
                    }
                }
                for (r, lanes) in acc.iter().enumerate() {
                    let (lo, hi) = if relu {
                        (_mm256_max_ps(lanes[0], zero), _mm256_max_ps(lanes[1], zero))
                    } else {
                        (lanes[0], lanes[1])
                    };
                    let o = output.add(((block * R + r) * ho + y) * wo + x0);
                    _mm256_storeu_ps(o, lo);
                    _mm256_storeu_ps(o.add(8), hi);
                }
            }
        }
    }
}

/// The convolution by its definition, for tests: `out[o][y][x] = bias[o] + sum over c, ky, kx
/// of w[o][c][ky][kx] * padded_input[c][y + ky d][x + kx d]`, then ReLU if asked.
pub fn reference(
    input: &[f32],
    g: &Conv3x3Geometry,
    oihw: &[f32],
    bias: &[f32],
    relu: bool,
    out: &mut [f32],
) {
    let (hp, wp, ho, wo, d) = (g.h_padded(), g.w_padded(), g.h_out(), g.w_out(), g.dilation);
    let mut padded = vec![0.0; g.scratch_len()];
    pad_input(input, g, &mut padded);
    for o in 0..g.c_out {
        for y in 0..ho {
            for x in 0..wo {
                let mut sum = bias[o];
                for c in 0..g.c_in {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            sum += oihw[((o * g.c_in + c) * 3 + ky) * 3 + kx]
                                * padded[(c * hp + y + ky * d) * wp + x + kx * d];
                        }
                    }
                }
                out[(o * ho + y) * wo + x] = if relu { sum.max(0.0) } else { sum };
            }
        }
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::super::tests::{assert_close, assert_same_on_a_team, pseudo_random};
    use super::*;

    /// A 3x3 kernel (`make` builds it from weights and bias, `run` runs it on an input, a
    /// padded-input scratch and an output) against the definition on random data, within the
    /// rounding of `terms` products per output, and split over a team bit for bit.
    pub(in super::super) fn check_3x3<K>(
        g: Conv3x3Geometry,
        relu: bool,
        terms: usize,
        make: impl Fn(&[f32], &[f32]) -> Option<K>,
        run: impl Fn(&K, &[f32], &mut [f32], &mut [f32]),
    ) -> Vec<f32> {
        let input = pseudo_random(g.c_in * g.h_in * g.w_in, 1);
        let weights = pseudo_random(g.c_out * g.c_in * 9, 2);
        let bias = pseudo_random(g.c_out, 3);
        let mut expected = vec![0.0; g.c_out * g.h_out() * g.w_out()];
        reference(&input, &g, &weights, &bias, relu, &mut expected);
        let conv = make(&weights, &bias).expect("a supported shape");
        if !super::super::cpu_supported() {
            return expected;
        }
        let mut scratch = vec![f32::NAN; g.scratch_len()];
        let mut out = vec![f32::NAN; expected.len()];
        run(&conv, &input, &mut scratch, &mut out);
        assert_close(&out, &expected, terms, &format!("{g:?}"));
        assert_same_on_a_team(&out, &format!("{g:?}"), |split| {
            run(&conv, &input, &mut scratch, split)
        });
        out
    }

    fn check(g: Conv3x3Geometry, relu: bool) {
        check_3x3(
            g,
            relu,
            g.c_in * 9,
            |w, b| Conv3x3::new(g, w, b, relu),
            |k, x, scratch, out| k.run(x, scratch, out),
        );
    }

    fn square(
        c_in: usize,
        c_out: usize,
        side: usize,
        pad: usize,
        dilation: usize,
    ) -> Conv3x3Geometry {
        Conv3x3Geometry {
            c_in,
            c_out,
            h_in: side,
            w_in: side,
            pad_top: pad,
            pad_bottom: pad,
            pad_left: pad,
            pad_right: pad,
            dilation,
        }
    }

    #[test]
    fn the_kernel_is_the_convolution_for_every_block_size_and_dilation() {
        for (c_out, dilation, relu) in [
            (48, 1, true),
            (64, 2, false),
            (6, 1, false),
            (4, 3, true),
            (2, 1, true),
            (5, 1, false),
        ] {
            check(square(7, c_out, 32, dilation, dilation), relu);
        }
    }

    #[test]
    fn uneven_and_missing_padding_are_the_definitions() {
        let mut g = square(3, 12, 18, 0, 1);
        g.h_in = 5;
        g.pad_bottom = 2;
        check(g, false);
        let mut g = square(3, 12, 16, 0, 1);
        g.h_in = 4;
        g.pad_top = 1;
        g.pad_left = 2;
        check(g, true);
    }

    #[test]
    fn rows_that_are_not_whole_segments_are_not_taken() {
        let g = square(4, 8, 12, 1, 1);
        assert!(!g.supported());
        assert!(Conv3x3::new(g, &[0.0; 8 * 4 * 9], &[0.0; 8], false).is_none());
    }
}
