//! The affordance head in one pass: the 1x1 convolution to 64 channels, the sigmoid, the
//! DepthToSpace to 8x8 blocks and the product with the target mask.
//!
//! Why: the models end `sigmoid(DepthToSpace_8(conv1x1(h))) * mask`. tract runs that as the
//! convolution (a patch kernel), a sigmoid pass, two `MoveAxis` copies of the 256 KiB map and a
//! multiplication with a slice of the input it copies first: five passes over the map where
//! one does (docs/performance.md, "The head").
//!
//! DepthToSpace (PyTorch's PixelShuffle, ONNX's CRD mode) puts channel `k = 8 i + j` of
//! feature pixel `(y, x)` at output pixel `(8 y + i, 8 x + j)`. So for one feature pixel the 64
//! channels, as eight 8-lane vectors by `i`, are eight rows of 8 adjacent output pixels. Per
//! feature pixel:
//! 1. eight accumulators start at the bias and take, for every input channel `c`, the feature
//!    value broadcast times that channel's 64 weights (packed `[c][64]`);
//! 2. each vector goes through tract's own f32 sigmoid ([`sigmoid`]: the same operations in
//!    the same order as the tract-linalg kernel tract runs on this CPU, so the same bits;
//!    where tract runs another kernel, no head is fused);
//! 3. times the mask's 8 pixels below it, stored as one 8-pixel row segment.
//!
//! Every output is the patch kernel's sum (the bias, then one fused multiply-add per input
//! channel in channel order), tract's sigmoid of it and one product: the maps are those of the
//! unfused plan bit for bit (test). Feature rows are independent: they are split over this
//! thread's [`super::team`].

use super::team::{parallel_for, SharedOut};
use super::{with_panel_scratch, Lanes};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::Slice;
use tract_onnx::tract_core::ops::change_axes::AxisOp;

/// The block side of the DepthToSpace: one 8-lane vector per output row of a block.
pub const BLOCK: usize = 8;

/// The shape of one head: NCHW, batch 1, the mask one channel of a `[1, channels, 8 h, 8 w]`
/// tensor (the model's input).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct HeadGeometry {
    /// Feature channels in.
    pub c_in: usize,
    /// Feature rows.
    pub h: usize,
    /// Feature columns.
    pub w: usize,
    /// Channels of the tensor the mask is taken from.
    pub mask_tensor_channels: usize,
    /// The mask's channel in it.
    pub mask_channel: usize,
}

impl HeadGeometry {
    /// Output (and mask) rows, `8 h`.
    pub fn h_out(&self) -> usize {
        BLOCK * self.h
    }

    /// Output (and mask) columns, `8 w`.
    pub fn w_out(&self) -> usize {
        BLOCK * self.w
    }

    /// Whether the kernel runs this shape.
    pub fn supported(&self) -> bool {
        self.c_in > 0 && self.h > 0 && self.w > 0 && self.mask_channel < self.mask_tensor_channels
    }
}

/// A head with its weights in the kernel's order.
#[derive(Debug, Clone, PartialEq)]
pub struct Head {
    /// The shape.
    pub geometry: HeadGeometry,
    /// `[c_in][64]`.
    packed: Vec<f32>,
    /// One per channel, 64.
    bias: Vec<f32>,
    /// The sigmoid it computes.
    pub sigmoid: SigmoidFit,
    /// Its registers' width.
    pub lanes: Lanes,
}

impl Head {
    /// The head of `geometry` with 1x1 weights `[64][c_in]`, 64 biases and tract's sigmoid
    /// `sigmoid`, in registers of `lanes`; `None` where the shape is not
    /// [`HeadGeometry::supported`] or the lengths do not match it.
    pub fn new(
        geometry: HeadGeometry,
        oi: &[f32],
        bias: &[f32],
        sigmoid: SigmoidFit,
        lanes: Lanes,
    ) -> Option<Self> {
        let g = geometry;
        let channels = BLOCK * BLOCK;
        if !g.supported() || oi.len() != channels * g.c_in || bias.len() != channels {
            return None;
        }
        let mut packed = vec![0.0; oi.len()];
        for o in 0..channels {
            for c in 0..g.c_in {
                packed[c * channels + o] = oi[o * g.c_in + c];
            }
        }
        Some(Self {
            geometry: g,
            packed,
            bias: bias.to_vec(),
            sigmoid,
            lanes: lanes.on_this_cpu(),
        })
    }

    /// `out[0][Y][X] = sigmoid(bias[k] + sum over c of w[k][c] features[c][Y / 8][X / 8]) *
    /// mask[Y][X]` with `k = 8 (Y % 8) + X % 8`, for `features` `[c_in][h][w]` and
    /// `mask_tensor` `[mask_tensor_channels][8 h][8 w]` (its `mask_channel` the mask). Only
    /// call where [`super::cpu_supported`].
    pub fn run(&self, features: &[f32], mask_tensor: &[f32], out: &mut [f32]) {
        let g = &self.geometry;
        let plane = g.h_out() * g.w_out();
        assert_eq!(features.len(), g.c_in * g.h * g.w, "features length");
        assert_eq!(
            mask_tensor.len(),
            g.mask_tensor_channels * plane,
            "mask tensor length"
        );
        assert_eq!(out.len(), plane, "output length");
        assert!(super::cpu_supported(), "the CPU lacks AVX2 or FMA");
        let mask = &mask_tensor[g.mask_channel * plane..][..plane];
        let output = SharedOut::new(out);
        parallel_for(g.h, &|y| {
            with_panel_scratch(g.c_in * g.w, |row| {
                // The row's features pixel by pixel: the broadcasts of one pixel then read one
                // run of memory, not `c_in` values a plane (4 KiB at 32x32) apart in one L1 set.
                for (c, plane) in features.chunks_exact(g.h * g.w).enumerate() {
                    for (x, value) in plane[y * g.w..][..g.w].iter().enumerate() {
                        row[x * g.c_in + c] = *value;
                    }
                }
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the CPU has AVX2 and FMA (asserted) and AVX-512F where `lanes` says so
                // (`new` took `on_this_cpu`); the lengths are asserted above and each task
                // writes only output rows 8 y .. 8 y + 7.
                unsafe {
                    match self.lanes {
                        Lanes::Avx512 => feature_row_avx512(self, row, mask, y, output),
                        Lanes::Avx2 => feature_row(self, row, mask, y, output),
                    }
                }
            })
        });
    }
}

/// Steps 1-3 of the module docs for feature row `y` (`row`: its features `[x][c_in]`): output
/// rows `8 y .. 8 y + 7`.
///
/// # Safety
/// AVX2 and FMA; `row` holds `w c_in` floats, `mask` the length [`Head::run`] asserts, `y <
/// h`, and no other thread writes these output rows meanwhile.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn feature_row(head: &Head, row: &[f32], mask: &[f32], y: usize, out: SharedOut) {
    use std::arch::x86_64::*;
    let g = &head.geometry;
    let (c_in, w, w_out) = (g.c_in, g.w, g.w_out());
    let (f, wts, m, o) = (row.as_ptr(), head.packed.as_ptr(), mask.as_ptr(), out.ptr());
    let bias: [__m256; BLOCK] =
        std::array::from_fn(|i| _mm256_loadu_ps(head.bias.as_ptr().add(8 * i)));
    for x in 0..w {
        let mut acc = bias;
        let pixel = f.add(x * c_in);
        for c in 0..c_in {
            let value = _mm256_broadcast_ss(&*pixel.add(c));
            let w_c = wts.add(c * BLOCK * BLOCK);
            for (i, lanes) in acc.iter_mut().enumerate() {
                *lanes = _mm256_fmadd_ps(_mm256_loadu_ps(w_c.add(8 * i)), value, *lanes);
            }
        }
        for (i, lanes) in acc.iter().enumerate() {
            let at = (BLOCK * y + i) * w_out + BLOCK * x;
            let masked = _mm256_mul_ps(sigmoid(*lanes, head.sigmoid), _mm256_loadu_ps(m.add(at)));
            _mm256_storeu_ps(o.add(at), masked);
        }
    }
}

/// [`feature_row`] in 16-lane registers: four per feature pixel (channels `16 q ..`, output
/// rows `8 y + 2 q` and `8 y + 2 q + 1`), four pixels at a time so that each weight vector
/// loaded serves four; the same multiply-adds and sigmoid per lane.
///
/// # Safety
/// AVX-512F; as [`feature_row`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn feature_row_avx512(head: &Head, row: &[f32], mask: &[f32], y: usize, out: SharedOut) {
    let w = head.geometry.w;
    let mut x = 0;
    while x + 4 <= w {
        pixels_avx512::<4>(head, row, mask, y, x, out);
        x += 4;
    }
    while x < w {
        pixels_avx512::<1>(head, row, mask, y, x, out);
        x += 1;
    }
}

/// Feature pixels `x0 .. x0 + P` of row `y` for [`feature_row_avx512`].
///
/// # Safety
/// AVX-512F; as [`feature_row`], and `x0 + P <= w`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn pixels_avx512<const P: usize>(
    head: &Head,
    row: &[f32],
    mask: &[f32],
    y: usize,
    x0: usize,
    out: SharedOut,
) {
    use std::arch::x86_64::*;
    const VECTORS: usize = BLOCK * BLOCK / 16;
    let g = &head.geometry;
    let (c_in, w_out) = (g.c_in, g.w_out());
    let (f, wts, m, o) = (row.as_ptr(), head.packed.as_ptr(), mask.as_ptr(), out.ptr());
    let bias: [__m512; VECTORS] =
        std::array::from_fn(|q| _mm512_loadu_ps(head.bias.as_ptr().add(16 * q)));
    let mut acc = [bias; P];
    for c in 0..c_in {
        let w_c = wts.add(c * BLOCK * BLOCK);
        let weights: [__m512; VECTORS] = std::array::from_fn(|q| _mm512_loadu_ps(w_c.add(16 * q)));
        for (p, pixel) in acc.iter_mut().enumerate() {
            let value = _mm512_set1_ps(*f.add((x0 + p) * c_in + c));
            for (lanes, weight) in pixel.iter_mut().zip(&weights) {
                *lanes = _mm512_fmadd_ps(*weight, value, *lanes);
            }
        }
    }
    for (p, pixel) in acc.iter().enumerate() {
        for (q, lanes) in pixel.iter().enumerate() {
            // Lanes 0..8 are output row 8 y + 2 q, lanes 8..16 the row below.
            let upper = (BLOCK * y + 2 * q) * w_out + BLOCK * (x0 + p);
            let lower = upper + w_out;
            let below = _mm512_castpd_ps(_mm512_insertf64x4::<1>(
                _mm512_castpd256_pd512(_mm256_castps_pd(_mm256_loadu_ps(m.add(upper)))),
                _mm256_castps_pd(_mm256_loadu_ps(m.add(lower))),
            ));
            let masked =
                _mm512_castps_pd(_mm512_mul_ps(sigmoid_avx512(*lanes, head.sigmoid), below));
            _mm256_storeu_ps(
                o.add(upper),
                _mm256_castpd_ps(_mm512_castpd512_pd256(masked)),
            );
            _mm256_storeu_ps(
                o.add(lower),
                _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(masked)),
            );
        }
    }
}

/// Which of tract's f32 sigmoid kernels the fused head reproduces: the one tract runs on this
/// CPU (tract-linalg 0.23 picks by instruction set). Both are rational fits of
/// `sigmoid(x) - 0.5` on `x` clamped to `[-14.5, 14.5]`, numerator and denominator by Horner's
/// rule in fused multiply-adds, one division; they differ in degree and coefficients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SigmoidFit {
    /// `fma_sigmoid_f32` (AVX2 and FMA; the coefficients of tract's `ssigmoid`).
    Fma,
    /// `avx512_sigmoid_f32` (AVX-512F).
    Avx512,
}

impl SigmoidFit {
    /// The fit of the kernel tract runs here; `None` for any other (then no head is fused,
    /// and the plan's maps stay tract's).
    pub fn of_tract() -> Option<Self> {
        let kernel = tract_linalg::routines::Func::Sigmoid.ew_f32().ok()?;
        [SigmoidFit::Fma, SigmoidFit::Avx512]
            .into_iter()
            .find(|fit| fit.kernel_name() == kernel.name())
    }

    /// The name of tract's kernel.
    pub fn kernel_name(self) -> &'static str {
        match self {
            SigmoidFit::Fma => "fma_sigmoid_f32",
            SigmoidFit::Avx512 => "avx512_sigmoid_f32",
        }
    }

    /// The numerator's odd and the denominator's even coefficients, highest degree first, as
    /// tract's kernels hold them.
    #[allow(clippy::excessive_precision)] // tract's constants as tract writes them
    fn coefficients(self) -> (&'static [f32], &'static [f32]) {
        match self {
            SigmoidFit::Fma => (
                &[
                    -4.433153405e-18,
                    1.169974371e-14,
                    -1.875289645e-11,
                    4.257889523e-8,
                    0.00004811817576,
                    0.008163842030,
                    0.2499999971,
                ],
                &[3.922935744e-6, 0.001524872358, 0.1159886749, 1.0],
            ),
            SigmoidFit::Avx512 => (
                &[
                    4.37031012579801e-11,
                    1.15627324459942e-07,
                    6.08574864600143e-05,
                    8.51377133304701e-03,
                    2.48287947061529e-01,
                ],
                &[
                    6.10247389755681e-13,
                    5.76102136993427e-09,
                    6.29106785017040e-06,
                    1.70198817374094e-03,
                    1.16817656904453e-01,
                    9.93151921023180e-01,
                ],
            ),
        }
    }
}

/// tract's f32 sigmoid of `fit` on 8 lanes: the same operations in the same order as its
/// kernel, so the same bits (test).
///
/// # Safety
/// AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub unsafe fn sigmoid(x: std::arch::x86_64::__m256, fit: SigmoidFit) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    const CLAMP: f32 = 14.5;
    let (alpha, beta) = fit.coefficients();
    let x = _mm256_min_ps(
        _mm256_max_ps(x, _mm256_set1_ps(-CLAMP)),
        _mm256_set1_ps(CLAMP),
    );
    let x2 = _mm256_mul_ps(x, x);
    let mut p = _mm256_set1_ps(alpha[0]);
    for a in &alpha[1..] {
        p = _mm256_fmadd_ps(p, x2, _mm256_set1_ps(*a));
    }
    let num = _mm256_mul_ps(x, p);
    let mut q = _mm256_set1_ps(beta[0]);
    for b in &beta[1..] {
        q = _mm256_fmadd_ps(q, x2, _mm256_set1_ps(*b));
    }
    _mm256_add_ps(_mm256_div_ps(num, q), _mm256_set1_ps(0.5))
}

/// [`sigmoid`] on 16 lanes: the same operations per lane.
///
/// # Safety
/// AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn sigmoid_avx512(
    x: std::arch::x86_64::__m512,
    fit: SigmoidFit,
) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    const CLAMP: f32 = 14.5;
    let (alpha, beta) = fit.coefficients();
    let x = _mm512_min_ps(
        _mm512_max_ps(x, _mm512_set1_ps(-CLAMP)),
        _mm512_set1_ps(CLAMP),
    );
    let x2 = _mm512_mul_ps(x, x);
    let mut p = _mm512_set1_ps(alpha[0]);
    for a in &alpha[1..] {
        p = _mm512_fmadd_ps(p, x2, _mm512_set1_ps(*a));
    }
    let num = _mm512_mul_ps(x, p);
    let mut q = _mm512_set1_ps(beta[0]);
    for b in &beta[1..] {
        q = _mm512_fmadd_ps(q, x2, _mm512_set1_ps(*b));
    }
    _mm512_add_ps(_mm512_div_ps(num, q), _mm512_set1_ps(0.5))
}

/// The fused head as a node of tract's plan: inputs the features `[1, c_in, h, w]` and the
/// tensor holding the mask `[1, mask_tensor_channels, 8 h, 8 w]`, output `[1, 1, 8 h, 8 w]`.
#[derive(Debug, Clone, PartialEq)]
pub struct DirectHead {
    /// The kernel with its packed weights.
    pub head: Head,
}

/// Weights come from a model that passed its load checks (no NaN), so float equality is an
/// equivalence.
impl Eq for DirectHead {}

impl Op for DirectHead {
    fn name(&self) -> StaticName {
        "DirectHead".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let g = &self.head.geometry;
        Ok(vec![format!(
            "{}x{}x{} -> 1x{}x{}, sigmoid, times channel {} of the input",
            g.c_in,
            g.h,
            g.w,
            g.h_out(),
            g.w_out(),
            g.mask_channel
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for DirectHead {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (features, mask_tensor) = args_2!(inputs);
        let g = &self.head.geometry;
        let features = features.try_as_plain_ram()?;
        let mask_tensor = mask_tensor.try_as_plain_ram()?;
        let (features, mask_tensor) = (features.as_slice::<f32>()?, mask_tensor.as_slice::<f32>()?);
        ensure!(
            features.len() == g.c_in * g.h * g.w
                && mask_tensor.len() == g.mask_tensor_channels * g.h_out() * g.w_out(),
            "DirectHead: inputs of {} and {} floats, expected {} and {}",
            features.len(),
            mask_tensor.len(),
            g.c_in * g.h * g.w,
            g.mask_tensor_channels * g.h_out() * g.w_out()
        );
        // SAFETY: f32 has no invalid bit patterns, and the kernel writes every output value.
        let mut output = unsafe { Tensor::uninitialized::<f32>(&[1, 1, g.h_out(), g.w_out()])? };
        {
            let mut view = output.try_as_plain_ram_mut()?;
            self.head
                .run(features, mask_tensor, view.as_slice_mut::<f32>()?);
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for DirectHead {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let g = &self.head.geometry;
        let expected: [TVec<TDim>; 2] = [
            tvec![1.into(), g.c_in.into(), g.h.into(), g.w.into()],
            tvec![
                1.into(),
                g.mask_tensor_channels.into(),
                g.h_out().into(),
                g.w_out().into()
            ],
        ];
        ensure!(
            inputs.len() == 2
                && inputs
                    .iter()
                    .zip(&expected)
                    .all(|(fact, shape)| fact.datum_type == f32::datum_type()
                        && *fact.shape == **shape),
            "DirectHead takes f32 inputs of shapes {expected:?}, got {inputs:?}"
        );
        Ok(tvec!(f32::fact([1, 1, g.h_out(), g.w_out()])))
    }

    as_op!();
}

/// A head [`fold`] found: the op, its two inputs, the nodes it replaces and the last of them.
pub(super) struct HeadFold {
    /// The fused op.
    pub op: DirectHead,
    /// Its inputs: the features and the tensor holding the mask.
    pub inputs: [OutletId; 2],
    /// The nodes it replaces (the convolution's too).
    pub absorbed: Vec<usize>,
    /// The multiplication by the mask, whose output the op's replaces.
    pub end: usize,
}

/// The fused head for the 1x1 convolution `conv` of `model` (its last node `conv.last`, the
/// bias), where its output runs through a sigmoid and AxisOp nodes that together are the
/// DepthToSpace to 8x8 blocks (checked on an index tensor, whatever tract's decomposition)
/// into a product with a `[1, 1, 8 h, 8 w]` mask; the mask taken from the tensor a channel
/// slice reads it from. `None` where the graph is anything else.
pub(super) fn fold(
    model: &TypedModel,
    conv: &super::OneByOne,
    lanes: Lanes,
) -> TractResult<Option<HeadFold>> {
    let pg = &conv.geometry;
    let Some(fit) = SigmoidFit::of_tract() else {
        return Ok(None);
    };
    if pg.c_out != BLOCK * BLOCK {
        return Ok(None);
    }
    // The chain from the bias to the product: one sigmoid, AxisOp nodes in any order.
    let (mut at, mut absorbed, mut axis_ops, mut sigmoids) = (conv.last, vec![], vec![], 0);
    let mul = loop {
        let readers = &model.node(at).outputs[0].successors;
        if readers.len() != 1 || model.output_outlets()?.contains(&OutletId::new(at, 0)) {
            return Ok(None);
        }
        let next = model.node(readers[0].node);
        if let Some(op) = next.op_as::<AxisOp>() {
            axis_ops.push(op.clone());
        } else if next.op.name() == "Sigmoid" {
            sigmoids += 1;
        } else if next.op.name() == "Mul" && next.inputs.len() == 2 {
            break next;
        } else {
            return Ok(None);
        }
        absorbed.push(next.id);
        at = next.id;
    };
    if sigmoids != 1 || !is_depth_to_space(&axis_ops, pg.c_out, pg.h_in, pg.w_in)? {
        return Ok(None);
    }
    let (h_out, w_out) = (BLOCK * pg.h_in, BLOCK * pg.w_in);
    let mask = mul.inputs[if mul.inputs[0].node == at { 1 } else { 0 }];
    let mask_fact = model.outlet_fact(mask)?;
    if mask_fact.datum_type != f32::datum_type()
        || mask_fact.shape.as_concrete() != Some(&[1, 1, h_out, w_out])
    {
        return Ok(None);
    }
    // Read the mask where a channel slice of a wider tensor (the model's input) takes it.
    let mask_node = model.node(mask.node);
    let sliced = mask_node.op_as::<Slice>().and_then(|slice| {
        let source = model.outlet_fact(*mask_node.inputs.first()?).ok()?;
        let start = slice.start.to_usize().ok()?;
        match source.shape.as_concrete()? {
            &[1, channels, h, w]
                if slice.axis == 1
                    && slice.end.to_usize().ok()? == start + 1
                    && (h, w) == (h_out, w_out)
                    && source.datum_type == f32::datum_type() =>
            {
                Some((mask_node.inputs[0], channels, start))
            }
            _ => None,
        }
    });
    let (mask_source, channels, channel) = sliced.unwrap_or((mask, 1, 0));
    let geometry = HeadGeometry {
        c_in: pg.c_in,
        h: pg.h_in,
        w: pg.w_in,
        mask_tensor_channels: channels,
        mask_channel: channel,
    };
    let Some(head) = Head::new(geometry, &conv.weights, &conv.bias, fit, lanes) else {
        return Ok(None);
    };
    let features = model.node(conv.first).inputs[0];
    absorbed.extend([conv.first, conv.last]);
    absorbed.push(mul.id);
    absorbed.sort_unstable();
    absorbed.dedup();
    Ok(Some(HeadFold {
        op: DirectHead { head },
        inputs: [features, mask_source],
        absorbed,
        end: mul.id,
    }))
}

/// Whether `ops`, applied in order to a `[1, channels, h, w]` tensor, are the DepthToSpace of
/// 8x8 blocks (CRD: channel `8 i + j` of pixel `(y, x)` to pixel `(8 y + i, 8 x + j)` of
/// `[1, 1, 8 h, 8 w]`): tried on the tensor of each value's own index.
fn is_depth_to_space(ops: &[AxisOp], channels: usize, h: usize, w: usize) -> TractResult<bool> {
    let n = channels * h * w;
    // Indices below 2^24 are exact in f32.
    ensure!(n < 1 << 24, "head of {n} values");
    let mut t = tract_ndarray::Array4::from_shape_fn((1, channels, h, w), |(_, k, y, x)| {
        ((k * h + y) * w + x) as f32
    })
    .into_tensor();
    for op in ops {
        if op.change_tensor(&mut t, false).is_err() {
            return Ok(false);
        }
    }
    let (h_out, w_out) = (BLOCK * h, BLOCK * w);
    if t.shape() != [1, 1, h_out, w_out] {
        return Ok(false);
    }
    let view = t.try_as_plain_ram()?;
    let values = view.as_slice::<f32>()?;
    Ok(values.iter().enumerate().all(|(at, v)| {
        let (yy, xx) = (at / w_out, at % w_out);
        let k = BLOCK * (yy % BLOCK) + xx % BLOCK;
        *v == ((k * h + yy / BLOCK) * w + xx / BLOCK) as f32
    }))
}

#[cfg(test)]
mod tests {
    use super::super::tests::{assert_same_on_a_team, lanes_here, pseudo_random};
    use super::*;

    /// The definition, as tract's plan computes it: the patch kernel's sum order, tract's
    /// sigmoid routine, the product.
    fn reference(
        g: &HeadGeometry,
        features: &[f32],
        mask_tensor: &[f32],
        oi: &[f32],
        bias: &[f32],
    ) -> Vec<f32> {
        let (w_out, plane) = (g.w_out(), g.h_out() * g.w_out());
        let mut logits = vec![0.0f32; plane];
        for yy in 0..g.h_out() {
            for xx in 0..w_out {
                let k = BLOCK * (yy % BLOCK) + xx % BLOCK;
                let (y, x) = (yy / BLOCK, xx / BLOCK);
                let mut acc = bias[k];
                for c in 0..g.c_in {
                    acc = oi[k * g.c_in + c].mul_add(features[(c * g.h + y) * g.w + x], acc);
                }
                logits[yy * w_out + xx] = acc;
            }
        }
        tract_linalg::routines::Func::Sigmoid
            .ew_f32()
            .expect("tract's sigmoid")
            .run(&mut logits)
            .expect("runs");
        let mask = &mask_tensor[g.mask_channel * plane..][..plane];
        logits.iter().zip(mask).map(|(s, m)| s * m).collect()
    }

    fn check(g: HeadGeometry) {
        let features = pseudo_random(g.c_in * g.h * g.w, 1);
        let oi: Vec<f32> = pseudo_random(64 * g.c_in, 2)
            .iter()
            .map(|v| 4.0 * v)
            .collect();
        let bias = pseudo_random(64, 3);
        let plane = g.h_out() * g.w_out();
        // A mask of 0, 1 and a fraction, as a soft mask would be.
        let mask_tensor: Vec<f32> = pseudo_random(g.mask_tensor_channels * plane, 4)
            .iter()
            .map(|v| {
                if *v < -0.3 {
                    0.0
                } else if *v > 0.3 {
                    1.0
                } else {
                    v + 0.5
                }
            })
            .collect();
        if !super::super::cpu_supported() {
            return;
        }
        let fit = SigmoidFit::of_tract().expect("tract runs one of the two sigmoid kernels here");
        let expected = reference(&g, &features, &mask_tensor, &oi, &bias);
        for lanes in lanes_here() {
            let head = Head::new(g, &oi, &bias, fit, lanes).expect("a supported shape");
            let mut out = vec![f32::NAN; plane];
            head.run(&features, &mask_tensor, &mut out);
            for (i, (a, b)) in out.iter().zip(&expected).enumerate() {
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "{g:?} {lanes:?}: pixel {i}: {a} against {b}"
                );
            }
            assert_same_on_a_team(&out, &format!("{g:?} {lanes:?}"), |split| {
                head.run(&features, &mask_tensor, split)
            });
        }
    }

    #[test]
    fn the_head_is_the_unfused_plan_bit_for_bit() {
        // The shipped model's: 48 features at 32x32, the mask channel 3 of the 4-channel input.
        check(HeadGeometry {
            c_in: 48,
            h: 32,
            w: 32,
            mask_tensor_channels: 4,
            mask_channel: 3,
        });
        check(HeadGeometry {
            c_in: 5,
            h: 3,
            w: 7,
            mask_tensor_channels: 7,
            mask_channel: 3,
        });
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_sigmoid_is_tracts_bit_for_bit() {
        if !super::super::cpu_supported() {
            return;
        }
        // Across the fit's range, its clamps, beyond them, zeros and the smallest values.
        let mut values: Vec<f32> = (-40_000..=40_000).map(|i| i as f32 * 5e-4).collect();
        values.extend([
            14.5, -14.5, 14.500001, 1e30, -1e30, 0.0, -0.0, 1e-40, -1e-40,
        ]);
        values.extend(pseudo_random(4096, 9).iter().map(|v| v * 30.0));
        values.resize(values.len().next_multiple_of(8), 0.0);
        let mut compared = 0;
        for fit in [SigmoidFit::Fma, SigmoidFit::Avx512] {
            // tract's kernel of that fit, where this CPU runs it.
            let native = tract_linalg::isa::native();
            let Some(kernel) = tract_linalg::routines::declared().find(|r| {
                r.func == tract_linalg::routines::Func::Sigmoid
                    && r.name() == fit.kernel_name()
                    && r.runnable_on(&native)
            }) else {
                continue;
            };
            let tract_linalg::routines::RoutineFactory::F32(make) = kernel.factory else {
                panic!("{}: not a plain f32 kernel", fit.kernel_name());
            };
            let mut theirs = values.clone();
            make().run(&mut theirs).expect("runs");
            for (chunk, expected) in values.chunks(8).zip(theirs.chunks(8)) {
                let mut ours = [0.0f32; 8];
                // SAFETY: the CPU has AVX2 and FMA (checked above).
                unsafe {
                    use std::arch::x86_64::*;
                    let x = _mm256_loadu_ps(chunk.as_ptr());
                    _mm256_storeu_ps(ours.as_mut_ptr(), sigmoid(x, fit));
                }
                for ((o, e), x) in ours.iter().zip(expected).zip(chunk) {
                    assert_eq!(
                        o.to_bits(),
                        e.to_bits(),
                        "{fit:?}: sigmoid({x:e}): {o:e} against tract's {e:e}"
                    );
                }
            }
            compared += 1;
        }
        assert!(compared > 0, "no sigmoid kernel of tract's to compare with");
    }

    #[test]
    fn shapes_and_lengths_it_cannot_take_are_refused() {
        let g = HeadGeometry {
            c_in: 4,
            h: 2,
            w: 2,
            mask_tensor_channels: 4,
            mask_channel: 4,
        };
        assert!(
            Head::new(g, &[0.0; 256], &[0.0; 64], SigmoidFit::Fma, Lanes::Avx2).is_none(),
            "mask channel out of range"
        );
        let g = HeadGeometry {
            mask_channel: 3,
            ..g
        };
        assert!(
            Head::new(g, &[0.0; 255], &[0.0; 64], SigmoidFit::Fma, Lanes::Avx2).is_none(),
            "weights"
        );
        assert!(
            Head::new(g, &[0.0; 256], &[0.0; 63], SigmoidFit::Fma, Lanes::Avx2).is_none(),
            "biases"
        );
        assert!(Head::new(g, &[0.0; 256], &[0.0; 64], SigmoidFit::Fma, Lanes::Avx2).is_some());
    }
}
