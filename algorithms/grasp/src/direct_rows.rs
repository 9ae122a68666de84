//! Softmax and layer normalisation over the last axis of an f32 tensor by AVX2 row kernels,
//! put into tract's plan in place of tract's `Softmax` and `LayerNorm`.
//!
//! Why: the Linformer reference model's attention runs softmax over rows of 64 scores (12
//! nodes of `[1, 8, 257, 64]`) and layer norm over rows of its token width (27 nodes). tract
//! 0.23 has a row kernel for short softmax rows on wasm only; on x86 each row goes through two
//! or three of its generic slice kernels (max, exp-sum, scale; sum, RMS norm), whose per-call
//! set-up dominates rows this short: 445 us a softmax node (3.4 ns a value), 90 us a layer
//! norm node. Here each row is one pass per step, eight lanes at a time:
//! - softmax: its maximum `m`; `e_i = exp(x_i - m)` in place and their sum `s`; `e_i (1 / s)`,
//!   as tract scales;
//! - layer norm: the mean `mu`; the variance `v` of `x - mu` (two passes, as tract's
//!   mean-then-RMS); `(x_i - mu) / sqrt(v + eps)`. The learned scale and bias stay the nodes
//!   after it, as in tract's plan.
//!
//! `exp` is the Cephes single-precision algorithm: `x = n ln 2 + r` with `|r| <= ln 2 / 2`, a
//! degree-5 polynomial for `e^r`, and `2^n` built in the exponent bits; within 2 ulp of
//! `f32::exp` over the inputs a softmax feeds it (`x - m <= 0`; below -87.3 the result is
//! clamped to the smallest normal float, which no sum of at least one 1.0 can notice). Values
//! differ from tract's by float rounding (the tests bound it).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::nn::{LayerNorm, Softmax, SoftmaxKind};

/// Which row kernel a [`DirectRows`] node runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RowKernel {
    /// Softmax.
    Softmax,
    /// Layer normalisation without the affine part; the epsilon under the square root as its
    /// f32 bits (so that the op is `Eq` and `Hash`).
    LayerNorm {
        /// `eps.to_bits()`.
        eps_bits: u32,
    },
}

/// One softmax or layer norm node over the last axis, rows of `row_len` values (module docs).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct DirectRows {
    /// Values per row (the last axis).
    pub row_len: usize,
    /// What each row gets.
    pub kernel: RowKernel,
}

impl Op for DirectRows {
    fn name(&self) -> StaticName {
        match self.kernel {
            RowKernel::Softmax => "DirectSoftmax".into(),
            RowKernel::LayerNorm { .. } => "DirectLayerNorm".into(),
        }
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![match self.kernel {
            RowKernel::Softmax => format!("rows of {}", self.row_len),
            RowKernel::LayerNorm { eps_bits } => {
                format!(
                    "rows of {}, eps {:e}",
                    self.row_len,
                    f32::from_bits(eps_bits)
                )
            }
        }])
    }

    op_as_typed_op!();
}

impl EvalOp for DirectRows {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let mut tensor = args_1!(inputs).into_tensor();
        {
            let mut view = tensor.try_as_plain_ram_mut()?;
            let values = view.as_slice_mut::<f32>()?;
            ensure!(
                self.row_len > 0 && values.len().is_multiple_of(self.row_len),
                "{}: {} values are not rows of {}",
                self.name(),
                values.len(),
                self.row_len
            );
            let rows = values.chunks_exact_mut(self.row_len);
            match self.kernel {
                RowKernel::Softmax => rows.for_each(softmax_row),
                RowKernel::LayerNorm { eps_bits } => {
                    let eps = f32::from_bits(eps_bits);
                    rows.for_each(|row| layer_norm_row(row, eps));
                }
            }
        }
        Ok(tvec!(tensor.into_tvalue()))
    }
}

impl TypedOp for DirectRows {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(
            inputs.len() == 1 && inputs[0].datum_type == f32::datum_type(),
            "{} takes one f32 input",
            self.name()
        );
        Ok(tvec!(f32::fact(inputs[0].shape.clone())))
    }

    as_op!();
}

/// `(x - mean) / sqrt(var + eps)` of one row in place (module docs).
pub fn layer_norm_row(row: &mut [f32], eps: f32) {
    #[cfg(target_arch = "x86_64")]
    if crate::direct_conv::cpu_supported() {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        unsafe { layer_norm_row_avx2(row, eps) };
        return;
    }
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / n;
    let scale = (var + eps).sqrt().recip();
    row.iter_mut().for_each(|x| *x = (*x - mean) * scale);
}

/// The layer norm row, eight lanes at a time and the tail one by one.
///
/// # Safety
/// AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn layer_norm_row_avx2(row: &mut [f32], eps: f32) {
    use std::arch::x86_64::*;
    let len = row.len();
    let body = len - len % 8;
    let p = row.as_mut_ptr();
    let horizontal = |v: __m256| {
        let mut lanes = [0.0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), v);
        lanes.iter().sum::<f32>()
    };
    let mut sum8 = _mm256_setzero_ps();
    for i in (0..body).step_by(8) {
        sum8 = _mm256_add_ps(sum8, _mm256_loadu_ps(p.add(i)));
    }
    let mean = (horizontal(sum8) + row[body..].iter().sum::<f32>()) / len as f32;
    let mean8 = _mm256_set1_ps(mean);
    let mut sq8 = _mm256_setzero_ps();
    for i in (0..body).step_by(8) {
        let d = _mm256_sub_ps(_mm256_loadu_ps(p.add(i)), mean8);
        sq8 = _mm256_fmadd_ps(d, d, sq8);
    }
    let tail_sq: f32 = row[body..].iter().map(|x| (x - mean) * (x - mean)).sum();
    let var = (horizontal(sq8) + tail_sq) / len as f32;
    let scale = (var + eps).sqrt().recip();
    let scale8 = _mm256_set1_ps(scale);
    for i in (0..body).step_by(8) {
        let d = _mm256_sub_ps(_mm256_loadu_ps(p.add(i)), mean8);
        _mm256_storeu_ps(p.add(i), _mm256_mul_ps(d, scale8));
    }
    for x in &mut row[body..] {
        *x = (*x - mean) * scale;
    }
}

/// Softmax of one row in place (module docs, steps 1-3).
pub fn softmax_row(row: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::direct_conv::cpu_supported() {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        unsafe { softmax_row_avx2(row) };
        return;
    }
    softmax_row_scalar(row);
}

/// The same without SIMD, with the standard library's `exp` (CPUs without AVX2 and FMA).
fn softmax_row_scalar(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f32;
    for x in row.iter_mut() {
        *x = (*x - max).exp();
        sum += *x;
    }
    let scale = sum.recip();
    row.iter_mut().for_each(|x| *x *= scale);
}

/// Cephes' `expf` constants: `ln 2` split in two, and the polynomial for `e^r`.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
const EXP_POLY: [f32; 6] = [
    1.987_569_1e-4,
    1.398_199_9e-3,
    8.333_452e-3,
    4.166_579_6e-2,
    1.666_666_5e-1,
    0.5, // Cephes: 5.0000001201e-1, which rounds to 0.5 in f32
];
/// Below this, `exp` is clamped to the smallest normal float.
const EXP_MIN_INPUT: f32 = -87.336_55;

/// `exp` of eight lanes.
///
/// # Safety
/// AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn exp8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let x = _mm256_max_ps(x, _mm256_set1_ps(EXP_MIN_INPUT));
    // n = round(x / ln 2), r = x - n ln 2 in two steps for precision.
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
    let mut p = _mm256_set1_ps(EXP_POLY[0]);
    for c in &EXP_POLY[1..] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(*c));
    }
    // e^r = 1 + r + r^2 p(r).
    let r2 = _mm256_mul_ps(r, r);
    let e_r = _mm256_add_ps(_mm256_fmadd_ps(p, r2, r), _mm256_set1_ps(1.0));
    // 2^n in the exponent bits (n >= -126 after the clamp).
    let n_i = _mm256_cvtps_epi32(n);
    let two_n = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
        n_i,
        _mm256_set1_epi32(127),
    )));
    _mm256_mul_ps(e_r, two_n)
}

/// `exp` of one value, the same algorithm as [`exp8`] (the row's tail).
fn exp1(x: f32) -> f32 {
    let x = x.max(EXP_MIN_INPUT);
    let n = (x * std::f32::consts::LOG2_E).round_ties_even();
    let r = (-n).mul_add(LN2_LO, (-n).mul_add(LN2_HI, x));
    let p = EXP_POLY[1..]
        .iter()
        .fold(EXP_POLY[0], |p, c| p.mul_add(r, *c));
    let e_r = p.mul_add(r * r, r) + 1.0;
    e_r * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// Steps 1-3 of the module docs, eight lanes at a time and the tail one by one.
///
/// # Safety
/// AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_row_avx2(row: &mut [f32]) {
    use std::arch::x86_64::*;
    let len = row.len();
    let body = len - len % 8;
    let p = row.as_mut_ptr();
    let mut max8 = _mm256_set1_ps(f32::NEG_INFINITY);
    for i in (0..body).step_by(8) {
        max8 = _mm256_max_ps(max8, _mm256_loadu_ps(p.add(i)));
    }
    let mut lanes = [0.0f32; 8];
    _mm256_storeu_ps(lanes.as_mut_ptr(), max8);
    let max = lanes
        .iter()
        .chain(&row[body..])
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    let max8 = _mm256_set1_ps(max);
    let mut sum8 = _mm256_setzero_ps();
    for i in (0..body).step_by(8) {
        let e = exp8(_mm256_sub_ps(_mm256_loadu_ps(p.add(i)), max8));
        _mm256_storeu_ps(p.add(i), e);
        sum8 = _mm256_add_ps(sum8, e);
    }
    _mm256_storeu_ps(lanes.as_mut_ptr(), sum8);
    let mut sum: f32 = lanes.iter().sum();
    for x in &mut row[body..] {
        *x = exp1(*x - max);
        sum += *x;
    }
    let scale = sum.recip();
    let scale8 = _mm256_set1_ps(scale);
    for i in (0..body).step_by(8) {
        _mm256_storeu_ps(p.add(i), _mm256_mul_ps(_mm256_loadu_ps(p.add(i)), scale8));
    }
    for x in &mut row[body..] {
        *x *= scale;
    }
}

/// What [`substitute_direct_row_ops`] replaced.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RowOps {
    /// `Softmax` nodes now [`RowKernel::Softmax`].
    pub softmax: usize,
    /// `LayerNorm` nodes now [`RowKernel::LayerNorm`].
    pub layer_norm: usize,
}

/// Replace every f32 `Softmax` and affine-free `LayerNorm` over the last axis of a decluttered
/// model by [`DirectRows`] nodes (where the CPU has AVX2 and FMA).
pub fn substitute_direct_row_ops(model: &mut TypedModel) -> TractResult<RowOps> {
    let mut done = RowOps::default();
    if !crate::direct_conv::cpu_supported() {
        return Ok(done);
    }
    for id in model.eval_order()? {
        let node = model.node(id);
        let is_row_op = node.op_is::<Softmax>() || node.op_is::<LayerNorm>();
        let Some(&input) = node.inputs.first().filter(|_| is_row_op) else {
            continue;
        };
        let fact = model.outlet_fact(input)?;
        let rank = fact.rank();
        let row_len = fact
            .shape
            .as_concrete()
            .and_then(|s| s.last().copied())
            .unwrap_or(0);
        if fact.datum_type != f32::datum_type() || rank == 0 || row_len == 0 {
            continue;
        }
        let kernel = if let Some(softmax) = node.op_as::<Softmax>() {
            if softmax.kind != SoftmaxKind::Softmax
                || softmax.quant_output_dt.is_some()
                || *softmax.axes != [rank - 1]
            {
                continue;
            }
            done.softmax += 1;
            RowKernel::Softmax
        } else if let Some(norm) = node.op_as::<LayerNorm>() {
            if norm.axis != rank - 1 || node.inputs.len() != 1 || norm.eps.len() != 1 {
                continue;
            }
            let eps = norm.eps.cast_to_scalar::<f32>()?;
            done.layer_norm += 1;
            RowKernel::LayerNorm {
                eps_bits: eps.to_bits(),
            }
        } else {
            continue;
        };
        let name = node.name.clone();
        let mut patch = TypedModelPatch::new(format!("direct row op {name}"));
        let x = patch.tap_model(model, node.inputs[0])?;
        let op = DirectRows { row_len, kernel };
        let wire = patch.wire_node(format!("{name}.direct"), op, &[x])?[0];
        patch.shunt_outside(model, OutletId::new(id, 0), wire)?;
        patch.obliterate(id)?;
        patch.apply(model)?;
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_two_ulp_of_the_standard_library() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x <= 0.0 {
            let expected = f64::from(x).exp();
            let relative = ((f64::from(exp1(x)) - expected) / expected).abs();
            worst = worst.max(relative);
            x += 0.0137;
        }
        // One ulp of an f32 is 2^-23 ~ 1.19e-7 relative.
        assert!(worst < 2.4e-7, "exp1: {worst:e}");
        #[cfg(target_arch = "x86_64")]
        if crate::direct_conv::cpu_supported() {
            let xs: Vec<f32> = (0..4096).map(|i| -87.0 + i as f32 * 0.02124).collect();
            for chunk in xs.chunks_exact(8) {
                let mut got = [0.0f32; 8];
                // SAFETY: AVX2 and FMA checked above.
                unsafe {
                    use std::arch::x86_64::*;
                    _mm256_storeu_ps(got.as_mut_ptr(), exp8(_mm256_loadu_ps(chunk.as_ptr())));
                }
                for (g, x) in got.iter().zip(chunk) {
                    assert_eq!(
                        g.to_bits(),
                        exp1(*x).to_bits(),
                        "exp8 and exp1 differ at {x}"
                    );
                }
            }
        }
    }

    #[test]
    fn rows_are_the_softmax_of_their_values_for_every_length() {
        for len in [1, 7, 8, 9, 64, 257] {
            let row: Vec<f32> = (0..len)
                .map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.9)
                .collect();
            let mut got = row.clone();
            softmax_row(&mut got);
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let sum: f64 = row.iter().map(|x| f64::from(x - max).exp()).sum();
            for (g, x) in got.iter().zip(&row) {
                let expected = f64::from(x - max).exp() / sum;
                assert!(
                    (f64::from(*g) - expected).abs() <= 2e-6 * expected + 1e-12,
                    "len {len}: {g} against {expected}"
                );
            }
            let total: f32 = got.iter().sum();
            assert!((total - 1.0).abs() < 1e-5, "len {len}: sums to {total}");
        }
    }

    #[test]
    fn very_negative_scores_give_zero_weight_not_nan() {
        let mut row = vec![
            0.0f32,
            -1e30,
            -200.0,
            f32::MIN,
            -90.0,
            -10.0,
            3.0,
            2.0,
            -1e9,
        ];
        softmax_row(&mut row);
        assert!(row.iter().all(|x| x.is_finite() && *x >= 0.0), "{row:?}");
        assert!(row[1] < 1e-37 && row[3] < 1e-37, "{row:?}");
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn layer_norm_rows_have_zero_mean_and_unit_variance_for_every_length() {
        for len in [1, 7, 8, 9, 64, 130] {
            let row: Vec<f32> = (0..len)
                .map(|i| ((i * 53 % 29) as f32 - 9.0) * 0.37 + 4.0)
                .collect();
            let mut got = row.clone();
            layer_norm_row(&mut got, 1e-5);
            let n = len as f64;
            let mean = row.iter().map(|x| f64::from(*x)).sum::<f64>() / n;
            let var = row
                .iter()
                .map(|x| (f64::from(*x) - mean).powi(2))
                .sum::<f64>()
                / n;
            for (g, x) in got.iter().zip(&row) {
                let expected = (f64::from(*x) - mean) / (var + 1e-5).sqrt();
                assert!(
                    (f64::from(*g) - expected).abs() <= 2e-5 * (1.0 + expected.abs()),
                    "len {len}: {g} against {expected}"
                );
            }
        }
    }
}
