//! The transposed convolution that doubles a feature map: kernel 3x3, stride 2, padding 1,
//! output padding 1 (the Linformer reference's decoder steps), with the batch norm and ReLU
//! that follow it.
//!
//! Why: tract runs it as a matrix product into a column buffer and a `DeconvSum` that adds the
//! overlapping columns back into the image: 3.6 ms for the decoder's 64 -> 32 step on the Zen 5
//! VM, with the batch norm and ReLU after it another pass (docs/performance.md, "Transposed
//! convolutions").
//!
//! Output pixel `(2t + a, 2u + b)` is `bias + sum over c, (ky, dy), (kx, dx) of w[o][c][ky][kx]
//! x[c][t + dy][u + dx]` over the taps of its phase: `a = 0` takes the kernel row `ky = 1`
//! from input row `t`, `a = 1` the rows `ky = 2` from row `t` and `ky = 0` from row `t + 1`
//! (zero below the input); columns alike. So each of the four phases is a small stride-1
//! convolution of the input, and one matrix product each:
//! 1. The input is copied into a buffer with one zero row below and one zero column right.
//! 2. For every input row `t`, phase row `a` and 16 input columns: for `b = 0` and `b = 1`, the
//!    phase's `c_in x taps` input rows of 16 values are copied into one panel, and the
//!    `panel_product` of the other kernels sums them into every output channel.
//! 3. Bias, the batch norm's scale and shift and the ReLU are applied, and the two phases'
//!    16 values interleaved into 32 adjacent output pixels of row `2t + a`.
//!
//! A step with fewer output channels than a block of 4 (the Linformer's last, 32 -> 1) skips
//! the panel copy, which would cost as much as its few sums: each output channel reads the
//! padded rows in place (`narrow_row`).
//!
//! Panels are independent: they are split over this thread's [`super::team`].

use super::team::{parallel_for, SharedOut};
use super::{block_rows, with_panel_scratch, Lanes, SEGMENT_PX};

/// The taps of one output phase along one axis: `(kernel index, input offset)`.
fn taps(phase: usize) -> &'static [(usize, usize)] {
    if phase == 0 {
        &[(1, 0)]
    } else {
        &[(2, 0), (0, 1)]
    }
}

/// The shape of one doubling step: NCHW, batch 1, output `[c_out][2 h_in][2 w_in]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct DeconvGeometry {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Input height.
    pub h_in: usize,
    /// Input width.
    pub w_in: usize,
}

impl DeconvGeometry {
    /// Output height.
    pub fn h_out(&self) -> usize {
        2 * self.h_in
    }

    /// Output width.
    pub fn w_out(&self) -> usize {
        2 * self.w_in
    }

    /// Floats of the padded input copy.
    pub fn scratch_len(&self) -> usize {
        self.c_in * (self.h_in + 1) * (self.w_in + 1)
    }

    /// Whether the kernel runs this shape: input rows of whole 16-value panels.
    pub fn supported(&self) -> bool {
        self.c_in > 0
            && self.c_out > 0
            && self.h_in > 0
            && self.w_in > 0
            && self.w_in.is_multiple_of(SEGMENT_PX)
    }
}

/// A doubling step with its weights in the kernel's order.
#[derive(Debug, Clone, PartialEq)]
pub struct Deconv3x3s2 {
    /// The shape.
    pub geometry: DeconvGeometry,
    /// Output channels per block (`block_rows`: 16 down to 1).
    pub rows: usize,
    /// The products' width.
    pub lanes: Lanes,
    /// Per phase `(a, b)` (index `2 a + b`): `[block][c_in x taps][row in block]`.
    packed: [Vec<f32>; 4],
    /// The weights as given, `[c_out][c_in][3][3]`, for steps of fewer than 4 output channels
    /// ([`narrow_row`]).
    oihw: Vec<f32>,
    /// One per output channel.
    bias: Vec<f32>,
    /// The batch norm's scale and shift, one each per output channel (1 and 0 without one).
    scale: Vec<f32>,
    shift: Vec<f32>,
    /// ReLU before the store.
    pub relu: bool,
}

impl Deconv3x3s2 {
    /// The step of `geometry` with weights `[c_out][c_in][3][3]`, one bias per output channel
    /// and the products at width `lanes`; `None` where the shape is not
    /// [`DeconvGeometry::supported`] or the lengths do not match it.
    pub fn new(geometry: DeconvGeometry, oihw: &[f32], bias: &[f32], lanes: Lanes) -> Option<Self> {
        let g = geometry;
        if !g.supported() || oihw.len() != g.c_out * g.c_in * 9 || bias.len() != g.c_out {
            return None;
        }
        let lanes = lanes.on_this_cpu();
        let rows = block_rows(g.c_out, lanes);
        let packed = std::array::from_fn(|phase| {
            let (rows_a, cols_b) = (taps(phase / 2), taps(phase % 2));
            let k = g.c_in * rows_a.len() * cols_b.len();
            let mut packed = vec![0.0; g.c_out * k];
            for o in 0..g.c_out {
                let (block, r) = (o / rows, o % rows);
                let mut kk = 0;
                for c in 0..g.c_in {
                    for &(ky, _) in rows_a {
                        for &(kx, _) in cols_b {
                            packed[(block * k + kk) * rows + r] =
                                oihw[((o * g.c_in + c) * 3 + ky) * 3 + kx];
                            kk += 1;
                        }
                    }
                }
            }
            packed
        });
        Some(Self {
            geometry: g,
            rows,
            lanes,
            packed,
            oihw: oihw.to_vec(),
            bias: bias.to_vec(),
            scale: vec![1.0; g.c_out],
            shift: vec![0.0; g.c_out],
            relu: false,
        })
    }

    /// The batch norm after it, `y scale + shift` per output channel; `false` (and unchanged)
    /// where the lengths are not one per channel.
    pub fn set_affine(&mut self, scale: &[f32], shift: &[f32]) -> bool {
        if scale.len() != self.geometry.c_out || shift.len() != self.geometry.c_out {
            return false;
        }
        self.scale = scale.to_vec();
        self.shift = shift.to_vec();
        true
    }

    /// Floats of one task's scratch: the panel (the widest phase's `c_in x 4` rows of 16) and
    /// both column phases' sums (`2 x c_out` rows of 16).
    fn panel_scratch_len(&self) -> usize {
        (4 * self.geometry.c_in + 2 * self.geometry.c_out) * SEGMENT_PX
    }

    /// Transpose-convolve `input` (`[c_in][h_in][w_in]`) into `out` (`[c_out][2 h_in][2
    /// w_in]`) through `scratch` ([`DeconvGeometry::scratch_len`] floats, overwritten). Only
    /// call where [`super::cpu_supported`].
    pub fn run(&self, input: &[f32], scratch: &mut [f32], out: &mut [f32]) {
        let g = &self.geometry;
        assert_eq!(input.len(), g.c_in * g.h_in * g.w_in, "input length");
        assert_eq!(scratch.len(), g.scratch_len(), "scratch length");
        assert_eq!(out.len(), g.c_out * g.h_out() * g.w_out(), "output length");
        assert!(super::cpu_supported(), "the CPU lacks AVX2 or FMA");
        // Step 1: one zero row below and one zero column right of every channel.
        let (hp, wp) = (g.h_in + 1, g.w_in + 1);
        for (c, plane) in scratch.chunks_exact_mut(hp * wp).enumerate() {
            for (t, row) in plane.chunks_exact_mut(wp).enumerate() {
                if t < g.h_in {
                    row[..g.w_in].copy_from_slice(&input[(c * g.h_in + t) * g.w_in..][..g.w_in]);
                    row[g.w_in] = 0.0;
                } else {
                    row.fill(0.0);
                }
            }
        }
        let padded: &[f32] = scratch;
        let output = SharedOut::new(out);
        if self.rows < 4 {
            parallel_for(g.h_in * 2, &|task| {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the CPU has AVX2 and FMA (asserted); the lengths are asserted above
                // and only this task writes output row 2 t + a.
                unsafe {
                    narrow_row(self, padded, task / 2, task % 2, output)
                }
            });
            return;
        }
        let panels_per_row = g.w_in / SEGMENT_PX;
        parallel_for(g.h_in * 2 * panels_per_row, &|task| {
            let (t, a, panel) = (
                task / (2 * panels_per_row),
                task / panels_per_row % 2,
                task % panels_per_row,
            );
            with_panel_scratch(self.panel_scratch_len(), |buffer| {
                let (gathered, sums) = buffer.split_at_mut(4 * g.c_in * SEGMENT_PX);
                for b in 0..2 {
                    let depth = gather(padded, g, a, b, t, panel * SEGMENT_PX, gathered);
                    let sums_b = &mut sums[b * g.c_out * SEGMENT_PX..][..g.c_out * SEGMENT_PX];
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: the CPU has AVX2 and FMA (asserted), and AVX-512F where `lanes`
                    // says so (`new` took `on_this_cpu`); `gathered` holds `depth` rows of 16
                    // and `packed[2 a + b]` `depth` weights per output channel.
                    unsafe {
                        let args = (&*gathered, &self.packed[2 * a + b][..], depth, self, sums_b);
                        match self.rows {
                            16 => products::<16>(args),
                            12 => products::<12>(args),
                            8 => products::<8>(args),
                            6 => products::<6>(args),
                            // `rows < 4` took the narrow path above.
                            _ => products::<4>(args),
                        }
                    }
                }
                #[cfg(target_arch = "x86_64")]
                // SAFETY: AVX2 (asserted); `sums` holds both phases' rows, the 32 pixels lie
                // in output row 2 t + a (its length asserted) and only this task writes them.
                unsafe {
                    store_interleaved(self, sums, t, a, panel, output)
                }
            })
        });
    }
}

/// Step 2's copy: `panel[k][lane] = padded[c][t + dy][u + dx + lane]` over the taps of phase
/// `(a, b)` in the weights' order `k = (c, row tap, column tap)`; the rows it filled.
fn gather(
    padded: &[f32],
    g: &DeconvGeometry,
    a: usize,
    b: usize,
    t: usize,
    u: usize,
    panel: &mut [f32],
) -> usize {
    let (hp, wp) = (g.h_in + 1, g.w_in + 1);
    let mut k = 0;
    for c in 0..g.c_in {
        for &(_, dy) in taps(a) {
            for &(_, dx) in taps(b) {
                let src: &[f32; SEGMENT_PX] = padded[(c * hp + t + dy) * wp + u + dx..]
                    [..SEGMENT_PX]
                    .try_into()
                    .expect("16 values");
                // A fixed-size copy: two vector moves, not a call to memmove per row.
                let dst: &mut [f32; SEGMENT_PX] = (&mut panel[k * SEGMENT_PX..][..SEGMENT_PX])
                    .try_into()
                    .expect("16 values");
                *dst = *src;
                k += 1;
            }
        }
    }
    k
}

/// Step 3: `y = sum scale + shift` (ReLU if asked) of both column phases, interleaved into
/// the 32 pixels of output row `2 t + a` from column `32 panel`: pixel `2 lane` is phase 0's
/// value, `2 lane + 1` phase 1's.
///
/// # Safety
/// AVX2; `sums` holds `2 c_out` rows of 16, the pixels lie inside `out`, and no other thread
/// writes them meanwhile.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn store_interleaved(
    step: &Deconv3x3s2,
    sums: &[f32],
    t: usize,
    a: usize,
    panel: usize,
    out: SharedOut,
) {
    use std::arch::x86_64::*;
    let g = &step.geometry;
    let (h_out, w_out) = (g.h_out(), g.w_out());
    let zero = _mm256_setzero_ps();
    for o in 0..g.c_out {
        let (scale, shift) = (_mm256_set1_ps(step.scale[o]), _mm256_set1_ps(step.shift[o]));
        let row = out
            .ptr()
            .add((o * h_out + 2 * t + a) * w_out + 2 * panel * SEGMENT_PX);
        for half in 0..2 {
            let phase = |b: usize| {
                let sum =
                    _mm256_loadu_ps(sums.as_ptr().add((b * g.c_out + o) * SEGMENT_PX + 8 * half));
                let y = _mm256_add_ps(_mm256_mul_ps(sum, scale), shift);
                if step.relu {
                    _mm256_max_ps(y, zero)
                } else {
                    y
                }
            };
            let (even, odd) = (phase(0), phase(1));
            let lo = _mm256_unpacklo_ps(even, odd);
            let hi = _mm256_unpackhi_ps(even, odd);
            let at = row.add(16 * half);
            _mm256_storeu_ps(at, _mm256_permute2f128_ps::<0x20>(lo, hi));
            _mm256_storeu_ps(at.add(8), _mm256_permute2f128_ps::<0x31>(lo, hi));
        }
    }
}

/// Steps 2-3 for a step with fewer output channels than a block of 4 (the Linformer's last,
/// 32 -> 1), output row `2 t + a`: with so few sums per panel its copy would cost as much as
/// they do, so each output channel reads the padded input rows in place, 32 columns (four
/// 8-lane vectors) and both column phases at a time, eight independent sums.
///
/// # Safety
/// AVX2 and FMA; `padded` is the padded input, `t < h_in`, `out` the output, and no other
/// thread writes output row `2 t + a` meanwhile.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn narrow_row(step: &Deconv3x3s2, padded: &[f32], t: usize, a: usize, out: SharedOut) {
    use std::arch::x86_64::*;
    let g = &step.geometry;
    let (hp, wp, h_out, w_out) = (g.h_in + 1, g.w_in + 1, g.h_out(), g.w_out());
    let zero = _mm256_setzero_ps();
    for o in 0..g.c_out {
        let weight = |c: usize, ky: usize, kx: usize| {
            _mm256_set1_ps(step.oihw[((o * g.c_in + c) * 3 + ky) * 3 + kx])
        };
        let (scale, shift) = (_mm256_set1_ps(step.scale[o]), _mm256_set1_ps(step.shift[o]));
        let bias = _mm256_set1_ps(step.bias[o]);
        let mut u0 = 0;
        while u0 < g.w_in {
            // Four vectors where 32 columns are left, else the last 16 (w_in is a multiple).
            let n = if u0 + 32 <= g.w_in { 4 } else { 2 };
            let (mut even, mut odd) = ([bias; 4], [bias; 4]);
            for c in 0..g.c_in {
                for &(ky, dy) in taps(a) {
                    // Columns u0 .. u0 + 8 n of padded row t + dy, and one to the right (the
                    // last read ends at u0 + 8 n <= w_in, inside the padded row).
                    let row = padded.as_ptr().add((c * hp + t + dy) * wp + u0);
                    let (w_b0, w_b1_here, w_b1_next) =
                        (weight(c, ky, 1), weight(c, ky, 2), weight(c, ky, 0));
                    for v in 0..n {
                        let here = _mm256_loadu_ps(row.add(8 * v));
                        let next = _mm256_loadu_ps(row.add(8 * v + 1));
                        even[v] = _mm256_fmadd_ps(w_b0, here, even[v]);
                        odd[v] = _mm256_fmadd_ps(w_b1_here, here, odd[v]);
                        odd[v] = _mm256_fmadd_ps(w_b1_next, next, odd[v]);
                    }
                }
            }
            let row = out.ptr().add((o * h_out + 2 * t + a) * w_out + 2 * u0);
            for v in 0..n {
                let finish = |sum: __m256| {
                    let y = _mm256_add_ps(_mm256_mul_ps(sum, scale), shift);
                    if step.relu {
                        _mm256_max_ps(y, zero)
                    } else {
                        y
                    }
                };
                let (e, d) = (finish(even[v]), finish(odd[v]));
                let lo = _mm256_unpacklo_ps(e, d);
                let hi = _mm256_unpackhi_ps(e, d);
                _mm256_storeu_ps(row.add(16 * v), _mm256_permute2f128_ps::<0x20>(lo, hi));
                _mm256_storeu_ps(row.add(16 * v + 8), _mm256_permute2f128_ps::<0x31>(lo, hi));
            }
            u0 += 8 * n;
        }
    }
}

/// The sums of one phase's panel into every output channel, in blocks of `R`, each starting at
/// the bias: `sums[o][lane]`.
///
/// # Safety
/// AVX2 and FMA, and AVX-512F where the step's `lanes` says so; `panel` holds `depth` rows of
/// 16, `packed` `depth` weights per output channel in blocks of `R`, `sums` `c_out` rows of 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::type_complexity)] // the arguments as one tuple: one line per block size
unsafe fn products<const R: usize>(
    (panel, packed, depth, step, sums): (&[f32], &[f32], usize, &Deconv3x3s2, &mut [f32]),
) {
    use std::arch::x86_64::*;
    for block in 0..step.geometry.c_out / R {
        let mut acc: [[__m256; 2]; R] = std::array::from_fn(|r| {
            let b = _mm256_set1_ps(step.bias[block * R + r]);
            [b, b]
        });
        super::panel_product(
            &mut acc,
            panel.as_ptr(),
            packed.as_ptr().add(block * depth * R),
            depth,
            step.lanes,
        );
        for (r, lanes) in acc.iter().enumerate() {
            let at = sums.as_mut_ptr().add((block * R + r) * SEGMENT_PX);
            _mm256_storeu_ps(at, lanes[0]);
            _mm256_storeu_ps(at.add(8), lanes[1]);
        }
    }
}

/// The step by its definition, for tests: every input pixel spreads its 3x3 kernel into the
/// output at `(2 y - 1 + ky, 2 x - 1 + kx)`, then scale, shift and ReLU.
#[allow(clippy::too_many_arguments)]
pub fn reference(
    input: &[f32],
    g: &DeconvGeometry,
    oihw: &[f32],
    bias: &[f32],
    scale: &[f32],
    shift: &[f32],
    relu: bool,
    out: &mut [f32],
) {
    let (h_out, w_out) = (g.h_out(), g.w_out());
    for o in 0..g.c_out {
        out[o * h_out * w_out..][..h_out * w_out].fill(bias[o]);
    }
    for o in 0..g.c_out {
        for c in 0..g.c_in {
            for y in 0..g.h_in {
                for x in 0..g.w_in {
                    let v = input[(c * g.h_in + y) * g.w_in + x];
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (yy, xx) = ((2 * y + ky) as isize - 1, (2 * x + kx) as isize - 1);
                            if yy < 0 || xx < 0 || yy as usize >= h_out || xx as usize >= w_out {
                                continue;
                            }
                            out[(o * h_out + yy as usize) * w_out + xx as usize] +=
                                oihw[((o * g.c_in + c) * 3 + ky) * 3 + kx] * v;
                        }
                    }
                }
            }
        }
    }
    for o in 0..g.c_out {
        for y in &mut out[o * h_out * w_out..][..h_out * w_out] {
            *y = *y * scale[o] + shift[o];
            if relu {
                *y = y.max(0.0);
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

    fn check(g: DeconvGeometry, affine: bool, relu: bool) {
        let input = pseudo_random(g.c_in * g.h_in * g.w_in, 7);
        let weights = pseudo_random(g.c_out * g.c_in * 9, 8);
        let bias = pseudo_random(g.c_out, 9);
        let (scale, shift) = if affine {
            let scale: Vec<f32> = pseudo_random(g.c_out, 10).iter().map(|v| v + 1.5).collect();
            (scale, pseudo_random(g.c_out, 11))
        } else {
            (vec![1.0; g.c_out], vec![0.0; g.c_out])
        };
        let mut expected = vec![0.0; g.c_out * g.h_out() * g.w_out()];
        reference(
            &input,
            &g,
            &weights,
            &bias,
            &scale,
            &shift,
            relu,
            &mut expected,
        );
        if !super::super::cpu_supported() {
            return;
        }
        let mut outputs = vec![];
        for lanes in lanes_here() {
            let mut step = Deconv3x3s2::new(g, &weights, &bias, lanes).expect("a supported shape");
            assert!(step.set_affine(&scale, &shift));
            step.relu = relu;
            let mut scratch = vec![f32::NAN; g.scratch_len()];
            let mut out = vec![f32::NAN; expected.len()];
            step.run(&input, &mut scratch, &mut out);
            let what = format!("{g:?} {lanes:?}");
            // Up to 4 taps of every input channel, scaled by up to 2.
            assert_close(&out, &expected, 8 * g.c_in, &what);
            assert_same_on_a_team(&out, &what, |split| step.run(&input, &mut scratch, split));
            outputs.push(out);
        }
        assert_same_widths(&outputs, &format!("{g:?}"));
    }

    #[test]
    fn the_step_is_the_transposed_convolution() {
        // The Linformer's decoder steps 1 -> 64 at 32x32 and 64 -> 32 at 64x64, smaller.
        check(
            DeconvGeometry {
                c_in: 1,
                c_out: 64,
                h_in: 32,
                w_in: 32,
            },
            true,
            true,
        );
        check(
            DeconvGeometry {
                c_in: 64,
                c_out: 32,
                h_in: 8,
                w_in: 16,
            },
            true,
            true,
        );
        check(
            DeconvGeometry {
                c_in: 3,
                c_out: 12,
                h_in: 5,
                w_in: 32,
            },
            false,
            false,
        );
        check(
            DeconvGeometry {
                c_in: 5,
                c_out: 4,
                h_in: 3,
                w_in: 16,
            },
            true,
            false,
        );
        // The last step, 32 -> 1, smaller (the narrow path), also 48 columns (four vectors,
        // then two); and three channels.
        for (c_out, w_in) in [(1, 32), (1, 48), (3, 16)] {
            let narrow = DeconvGeometry {
                c_in: 5,
                c_out,
                h_in: 3,
                w_in,
            };
            check(narrow, c_out == 3, c_out == 3);
        }
        let twelve = DeconvGeometry {
            c_in: 3,
            c_out: 12,
            h_in: 2,
            w_in: 48,
        };
        check(twelve, true, true);
    }

    #[test]
    fn shapes_it_cannot_take_are_refused() {
        let no_channels = DeconvGeometry {
            c_in: 32,
            c_out: 0,
            h_in: 4,
            w_in: 16,
        };
        let part_panel = DeconvGeometry {
            c_in: 2,
            c_out: 4,
            h_in: 4,
            w_in: 8,
        };
        for g in [no_channels, part_panel] {
            let weights = vec![0.0; g.c_out * g.c_in * 9];
            assert!(Deconv3x3s2::new(g, &weights, &vec![0.0; g.c_out], Lanes::Avx2).is_none());
        }
        let g = DeconvGeometry {
            c_in: 2,
            c_out: 4,
            h_in: 4,
            w_in: 16,
        };
        assert!(Deconv3x3s2::new(g, &[0.0; 71], &[0.0; 4], Lanes::Avx2).is_none());
        let mut step = Deconv3x3s2::new(g, &[0.0; 72], &[0.0; 4], Lanes::Avx2).expect("supported");
        assert!(!step.set_affine(&[1.0; 3], &[0.0; 4]));
    }
}
