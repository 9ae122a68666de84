//! Direct convolutions for x86-64 CPUs with AVX2 and FMA, put into tract's plan in place of the
//! affordance models' convolutions.
//!
//! Why: tract lowers every convolution to im2col and its packed matrix product. On the AVX2
//! parts we measured (docs/performance.md, "Direct convolutions") that ran the models' 3x3
//! convolutions at 33-37 G multiply-accumulates per second and the 4x4 stride-4 stem at 14,
//! where onnxruntime's direct NCHWc convolutions run near the core's peak. Both shapes the
//! models use need no im2col: a stride-1 3x3 convolution reads, for each tap, the same 16
//! consecutive input pixels as 16 consecutive outputs ([`conv3x3`]), and a convolution whose
//! kernel equals its stride is one matrix product over non-overlapping patches
//! ([`patchify`]). Both broadcast one weight per output channel into 12 accumulators, which
//! keeps both FMA pipes of a Zen 3 or Skylake core busy (the 3x3 kernel at 45 G MAC/s, 88 % of
//! the measured FMA peak of the Zen 3 VM). tract has no such lowering for x86
//! (its direct spatial convolution is for rows of 128 pixels and more), and its op API lets a
//! model carry one, so it lives here; the report for tract upstream is in docs/performance.md.
//!
//! [`substitute_direct_convolutions`] runs at model load on the decluttered model: every `Conv`
//! node one of the two kernels takes (f32, NCHW, batch 1, one group, constant weights, the
//! shapes each kernel's `supported` names) becomes a [`DirectConv`] node, with the `Max(x, 0)`
//! that ONNX's Relu becomes folded into it when it is the convolution's only reader; so does
//! every 1x1 convolution that tract's simplification already turned into an `EinSum`
//! (`NIHW,OI->NOHW`, with its bias `Add`), as a patch convolution of f = 1. The rest of
//! the plan, and every convolution neither kernel takes, stay tract's. Where asked, the
//! stride-1 3x3 convolutions whose outputs (each dilation phase's) tile into 2x2 tiles and
//! 16-tile panels run as Winograd's F(2x2, 3x3) instead ([`winograd`]: 2.25x fewer
//! multiplications), and the Linformer reference's transposed 3x3 stride-2 convolutions (with
//! their batch norm) by [`deconv`]'s four phase products. Every kernel
//! splits its rows or panels over this thread's [`team`] (the caller and `threads - 1`
//! helpers; none by default). Sums run in another
//! order than tract's, so outputs differ from tract's plan by float rounding (the tests bound it
//! against each kernel's definition and against tract on the shipped model).

pub mod conv3x3;
pub mod deconv;
pub mod head;
pub mod patchify;
pub mod team;
pub mod winograd;

use conv3x3::{Conv3x3, Conv3x3Geometry};
use deconv::Deconv3x3s2;
use patchify::{PatchGeometry, Patchify};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Conv, Deconv, KernelFormat, PaddingSpec, PoolSpec};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::nn::DataFormat;
use winograd::Winograd3x3;

/// Output pixels per segment or panel: two 8-lane registers.
const SEGMENT_PX: usize = 16;

/// Whether this CPU runs the kernels (x86-64 with AVX2 and FMA); elsewhere every convolution
/// stays tract's.
pub fn cpu_supported() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// How wide the patch and Winograd kernels' matrix products run: a panel's 16 pixels or tiles
/// as two 8-lane AVX2 registers, or as one 16-lane AVX-512F register. The sums and their order
/// are the same, so the outputs are the same bits either way (tests); AVX-512 does each panel
/// row's multiply-adds in half the instructions and keeps more output channels in registers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Lanes {
    /// Two `__m256` per panel row.
    Avx2,
    /// One `__m512` per panel row.
    Avx512,
}

impl Lanes {
    /// AVX-512 where `allow_avx512` and this CPU has AVX-512F, else AVX2.
    pub fn detect(allow_avx512: bool) -> Self {
        #[cfg(target_arch = "x86_64")]
        if allow_avx512 && std::arch::is_x86_feature_detected!("avx512f") {
            return Lanes::Avx512;
        }
        let _ = allow_avx512;
        Lanes::Avx2
    }

    /// `self` where this CPU runs it, else AVX2: what a kernel built for `self` may run (the
    /// kernels' constructors take it, so no kernel can run AVX-512 on a CPU without it).
    pub fn on_this_cpu(self) -> Self {
        Lanes::detect(self == Lanes::Avx512)
    }
}

/// Output channels per block: the largest of 6, 4, 2, 1 that divides `c_out` for AVX2 (6 and 4
/// give 12 and 8 accumulators of two registers each), of 16, 12, 8, 6, 4, 2, 1 for AVX-512
/// (up to 16 accumulators of one register: enough independent sums to keep both FMA pipes
/// busy, with the other 16 registers free).
fn block_rows(c_out: usize, lanes: Lanes) -> usize {
    let choices: &[usize] = match lanes {
        Lanes::Avx2 => &[6, 4, 2, 1],
        Lanes::Avx512 => &[16, 12, 8, 6, 4, 2, 1],
    };
    choices
        .iter()
        .copied()
        .find(|r| c_out.is_multiple_of(*r))
        .unwrap_or(1)
}

/// `acc[r] += w[k R + r] * panel[k][0..16]` for every `k < depth`: the product at the heart of
/// the patch and Winograd kernels (a panel of 16 pixels or tiles, `R` output channels, one
/// weight broadcast per output channel), at the width `lanes`.
///
/// # Safety
/// AVX2 and FMA, and AVX-512F where `lanes` says so; `panel` holds `depth x 16` floats and `w`
/// `depth x R`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn panel_product<const R: usize>(
    acc: &mut [[std::arch::x86_64::__m256; 2]; R],
    panel: *const f32,
    w: *const f32,
    depth: usize,
    lanes: Lanes,
) {
    use std::arch::x86_64::*;
    if lanes == Lanes::Avx512 {
        return panel_product_avx512(acc, panel, w, depth);
    }
    for k in 0..depth {
        let lo = _mm256_loadu_ps(panel.add(k * SEGMENT_PX));
        let hi = _mm256_loadu_ps(panel.add(k * SEGMENT_PX + 8));
        let w_k = w.add(k * R);
        for (r, lanes) in acc.iter_mut().enumerate() {
            let w = _mm256_broadcast_ss(&*w_k.add(r));
            lanes[0] = _mm256_fmadd_ps(w, lo, lanes[0]);
            lanes[1] = _mm256_fmadd_ps(w, hi, lanes[1]);
        }
    }
}

/// [`panel_product`] with each accumulator pair as one 16-lane register: the same
/// multiply-add per lane in the same order.
///
/// # Safety
/// AVX-512F; as [`panel_product`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn panel_product_avx512<const R: usize>(
    acc: &mut [[std::arch::x86_64::__m256; 2]; R],
    panel: *const f32,
    w: *const f32,
    depth: usize,
) {
    use std::arch::x86_64::*;
    let mut wide: [__m512; R] = std::array::from_fn(|r| {
        let lo = _mm512_castpd256_pd512(_mm256_castps_pd(acc[r][0]));
        _mm512_castpd_ps(_mm512_insertf64x4::<1>(lo, _mm256_castps_pd(acc[r][1])))
    });
    for k in 0..depth {
        let v = _mm512_loadu_ps(panel.add(k * SEGMENT_PX));
        let w_k = w.add(k * R);
        for (r, lanes) in wide.iter_mut().enumerate() {
            *lanes = _mm512_fmadd_ps(_mm512_set1_ps(*w_k.add(r)), v, *lanes);
        }
    }
    for (pair, lanes) in acc.iter_mut().zip(wide) {
        let as_pd = _mm512_castps_pd(lanes);
        *pair = [
            _mm512_castps512_ps256(lanes),
            _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(as_pd)),
        ];
    }
}

/// Which kernel a [`DirectConv`] runs.
#[derive(Debug, Clone, PartialEq)]
pub enum DirectKernel {
    /// Stride 1, 3x3, any padding and dilation.
    Conv3x3(Conv3x3),
    /// Stride 1, 3x3, no dilation, by Winograd's F(2x2, 3x3) (the shapes
    /// [`winograd::supported`] names).
    Winograd3x3(Winograd3x3),
    /// Kernel = stride, no padding.
    Patchify(Patchify),
    /// The transposed 3x3 stride-2 convolution that doubles the resolution ([`deconv`]).
    Deconv(Deconv3x3s2),
}

/// One convolution of tract's plan run by a direct kernel.
#[derive(Debug, Clone, PartialEq)]
pub struct DirectConv {
    /// The kernel with its packed weights.
    pub kernel: DirectKernel,
    /// `[c_in, h_in, w_in]` of the input (batch 1).
    input_chw: [usize; 3],
    /// `[c_out, h_out, w_out]` of the output.
    output_chw: [usize; 3],
}

/// Weights and biases come from a model that passed its load checks (no NaN reaches an
/// output), so equality of their floats is an equivalence.
impl Eq for DirectConv {}

impl DirectConv {
    fn new(kernel: DirectKernel) -> Self {
        let (input_chw, output_chw) = match &kernel {
            DirectKernel::Conv3x3(Conv3x3 { geometry: g, .. })
            | DirectKernel::Winograd3x3(Winograd3x3 { geometry: g, .. }) => {
                ([g.c_in, g.h_in, g.w_in], [g.c_out, g.h_out(), g.w_out()])
            }
            DirectKernel::Patchify(k) => {
                let g = &k.geometry;
                ([g.c_in, g.h_in, g.w_in], [g.c_out, g.h_out(), g.w_out()])
            }
            DirectKernel::Deconv(k) => {
                let g = &k.geometry;
                ([g.c_in, g.h_in, g.w_in], [g.c_out, g.h_out(), g.w_out()])
            }
        };
        Self {
            kernel,
            input_chw,
            output_chw,
        }
    }

    /// Whether ReLU is folded in.
    pub fn relu(&self) -> bool {
        match &self.kernel {
            DirectKernel::Conv3x3(k) => k.relu,
            DirectKernel::Winograd3x3(k) => k.relu,
            DirectKernel::Patchify(k) => k.relu,
            DirectKernel::Deconv(k) => k.relu,
        }
    }

    fn set_relu(&mut self, relu: bool) {
        match &mut self.kernel {
            DirectKernel::Conv3x3(k) => k.relu = relu,
            DirectKernel::Winograd3x3(k) => k.relu = relu,
            DirectKernel::Patchify(k) => k.relu = relu,
            DirectKernel::Deconv(k) => k.relu = relu,
        }
    }
}

impl Op for DirectConv {
    fn name(&self) -> StaticName {
        match self.kernel {
            DirectKernel::Conv3x3(_) => "DirectConv3x3".into(),
            DirectKernel::Winograd3x3(_) => "DirectWinograd3x3".into(),
            DirectKernel::Patchify(_) => "DirectPatchify".into(),
            DirectKernel::Deconv(_) => "DirectDeconv3x3s2".into(),
        }
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let [c, h, w] = self.input_chw;
        let [o, ho, wo] = self.output_chw;
        Ok(vec![format!(
            "{c}x{h}x{w} -> {o}x{ho}x{wo}{}",
            if self.relu() { ", ReLU" } else { "" }
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for DirectConv {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let view = input.try_as_plain_ram()?;
        let x = view.as_slice::<f32>()?;
        let [c, h, w] = self.input_chw;
        ensure!(
            x.len() == c * h * w,
            "{}: input of {} floats, expected {}",
            self.name(),
            x.len(),
            c * h * w
        );
        let [o, ho, wo] = self.output_chw;
        // SAFETY: f32 has no invalid bit patterns, and both kernels write every output value
        // (every row, block and segment, or every panel and block) before anything reads it.
        let mut output = unsafe { Tensor::uninitialized::<f32>(&[1, o, ho, wo])? };
        {
            let mut out_view = output.try_as_plain_ram_mut()?;
            let out = out_view.as_slice_mut::<f32>()?;
            match &self.kernel {
                // The padded input is shared by the team's tasks; the patch tasks take their
                // own panels' scratch on the thread that runs them.
                DirectKernel::Conv3x3(k) => {
                    with_scratch(k.geometry.scratch_len(), |scratch| k.run(x, scratch, out))
                }
                DirectKernel::Winograd3x3(k) => {
                    with_scratch(k.geometry.scratch_len(), |scratch| k.run(x, scratch, out))
                }
                DirectKernel::Patchify(k) => k.run(x, out),
                DirectKernel::Deconv(k) => {
                    with_scratch(k.geometry.scratch_len(), |scratch| k.run(x, scratch, out))
                }
            }
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

thread_local! {
    /// The kernels' shared scratch on this thread (the padded input the team's tasks read),
    /// grown to the largest a plan needs on its first run and kept: no allocation for it per
    /// frame.
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// One task's own scratch on the thread that runs it (patch or Winograd panels), kept the
    /// same way.
    static PANEL_SCRATCH: std::cell::RefCell<Vec<f32>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// Run `f` on `len` floats of `cell` (contents unspecified), grown if shorter.
fn with_cell<R>(
    cell: &'static std::thread::LocalKey<std::cell::RefCell<Vec<f32>>>,
    len: usize,
    f: impl FnOnce(&mut [f32]) -> R,
) -> R {
    cell.with_borrow_mut(|scratch| {
        if scratch.len() < len {
            scratch.resize(len, 0.0);
        }
        f(&mut scratch[..len])
    })
}

/// Run `f` on `len` floats of this thread's shared scratch.
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    with_cell(&SCRATCH, len, f)
}

/// Run `f` on `len` floats of this thread's panel scratch (a task's own).
fn with_panel_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    with_cell(&PANEL_SCRATCH, len, f)
}

impl TypedOp for DirectConv {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let [c, h, w] = self.input_chw;
        let expected: TVec<TDim> = tvec![1.into(), c.into(), h.into(), w.into()];
        ensure!(
            inputs.len() == 1 && inputs[0].datum_type == f32::datum_type(),
            "{} takes one f32 input",
            self.name()
        );
        ensure!(
            *inputs[0].shape == *expected,
            "{}: input shape {:?}, expected {:?}",
            self.name(),
            inputs[0].shape,
            expected
        );
        let [o, ho, wo] = self.output_chw;
        Ok(tvec!(f32::fact([1, o, ho, wo])))
    }

    as_op!();
}

/// What [`substitute_direct_convolutions`] did to a model.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Substitution {
    /// The convolution nodes now run by a direct kernel, by name, with the kernel's op name.
    pub replaced: Vec<(String, String)>,
    /// How many of them took their ReLU in.
    pub relu_folded: usize,
}

/// Replace every `Conv` node of a decluttered model that a direct kernel takes (module docs),
/// every `Deconv` that [`deconv`] takes (with the batch norm after it), and every 1x1
/// convolution tract has already turned into an `EinSum` (`NIHW,OI->NOHW`, its bias `Add`
/// folded in too), the models' affordance head with its sigmoid, DepthToSpace and mask as one
/// [`head`] node; a model with none, or a CPU without AVX2 and FMA, is left as it is.
///
/// `winograd`: stride-1 3x3 convolutions of the shapes [`winograd::supported`] takes
/// run as Winograd's F(2x2, 3x3) (2.25x fewer multiplications, a few more float roundings);
/// otherwise by [`conv3x3`]. `lanes`: the width of the patch and Winograd kernels' products.
pub fn substitute_direct_convolutions(
    model: &mut TypedModel,
    winograd: bool,
    lanes: Lanes,
) -> TractResult<Substitution> {
    let mut done = Substitution::default();
    if !cpu_supported() {
        return Ok(done);
    }
    for id in model.eval_order()? {
        let node = model.node(id);
        // The op, and the nodes of the chain it replaces after the first (its bias, its
        // batch norm), the last of them last.
        let found = if let Some(conv) = node.op_as::<Conv>() {
            direct_op_for(model, node, conv, winograd, lanes)?.map(|op| (op, vec![]))
        } else if let Some(deconv) = node.op_as::<Deconv>() {
            direct_op_for_deconv(model, node, deconv, lanes)?
        } else if let Some(einsum) = node.op_as::<EinSum>() {
            let Some(conv) = one_by_one(model, node, einsum)? else {
                continue;
            };
            if let Some(fold) = head::fold(model, &conv, lanes)? {
                let name = node.name.clone();
                let mut patch = TypedModelPatch::new(format!("direct head {name}"));
                let inputs = [
                    patch.tap_model(model, fold.inputs[0])?,
                    patch.tap_model(model, fold.inputs[1])?,
                ];
                let wire = patch.wire_node(format!("{name}.head"), fold.op, &inputs)?[0];
                patch.shunt_outside(model, OutletId::new(fold.end, 0), wire)?;
                for absorbed in fold.absorbed {
                    patch.obliterate(absorbed)?;
                }
                patch.apply(model)?;
                done.replaced.push((name, "DirectHead".into()));
                continue;
            }
            let bias_node = (conv.last != id).then_some(conv.last);
            Patchify::new(conv.geometry, &conv.weights, &conv.bias, false, lanes).map(|k| {
                (
                    DirectConv::new(DirectKernel::Patchify(k)),
                    bias_node.into_iter().collect(),
                )
            })
        } else {
            None
        };
        let Some((mut op, chain)) = found else {
            continue;
        };
        let last = chain.last().copied().unwrap_or(id);
        let name = node.name.clone();
        let relu = relu_reading(model, last)?;
        op.set_relu(relu.is_some());
        let kind = op.name().to_string();
        let mut patch = TypedModelPatch::new(format!("direct convolution {name}"));
        let x = patch.tap_model(model, node.inputs[0])?;
        let wire = patch.wire_node(format!("{name}.direct"), op, &[x])?[0];
        let end = relu.unwrap_or(last);
        patch.shunt_outside(model, OutletId::new(end, 0), wire)?;
        for absorbed in std::iter::once(id).chain(chain).chain(relu) {
            patch.obliterate(absorbed)?;
        }
        done.relu_folded += relu.is_some() as usize;
        patch.apply(model)?;
        done.replaced.push((name, kind));
    }
    Ok(done)
}

/// Node `id`'s only reader when it is the binary op `op` with a constant as its other input,
/// and that constant; the reader's output has node `id`'s shape (no broadcast beyond it).
fn sole_reader_with_const(
    model: &TypedModel,
    id: usize,
    op: &str,
) -> TractResult<Option<(usize, Arc<Tensor>)>> {
    let readers = &model.node(id).outputs[0].successors;
    if readers.len() != 1 || model.output_outlets()?.contains(&OutletId::new(id, 0)) {
        return Ok(None);
    }
    let reader = model.node(readers[0].node);
    if reader.op.name() != op || reader.inputs.len() != 2 || reader.outputs.len() != 1 {
        return Ok(None);
    }
    let other = reader.inputs[1 - readers[0].slot];
    let Some(konst) = model.outlet_fact(other)?.konst.clone() else {
        return Ok(None);
    };
    let same_shape = model.outlet_fact(OutletId::new(reader.id, 0))?.shape
        == model.outlet_fact(OutletId::new(id, 0))?.shape;
    Ok((same_shape && konst.datum_type() == f32::datum_type()).then_some((reader.id, konst)))
}

/// The node computing `max(x, 0)` when it is the only reader of node `id`'s output.
fn relu_reading(model: &TypedModel, id: usize) -> TractResult<Option<usize>> {
    let Some((reader, bound)) = sole_reader_with_const(model, id, "Max")? else {
        return Ok(None);
    };
    let zero = bound.len() == 1 && bound.try_as_plain_ram()?.as_slice::<f32>()?[0] == 0.0;
    Ok(zero.then_some(reader))
}

/// A 1x1 convolution as tract's simplification leaves it: an `EinSum` `NIHW,OI->NOHW` with
/// constant `OI` weights, and the `Add` of a `[1, O, 1, 1]` constant after it as its bias.
pub(crate) struct OneByOne {
    /// Its shape (a patch convolution of f = 1).
    pub geometry: PatchGeometry,
    /// `[c_out][c_in]`.
    pub weights: Vec<f32>,
    /// One per output channel (zeros where there is no `Add`).
    pub bias: Vec<f32>,
    /// The `EinSum` node.
    pub first: usize,
    /// The last node of the convolution: the bias `Add`, or the `EinSum`.
    pub last: usize,
}

/// The 1x1 convolution `node` is, if it is one ([`OneByOne`]).
fn one_by_one(
    model: &TypedModel,
    node: &TypedNode,
    einsum: &EinSum,
) -> TractResult<Option<OneByOne>> {
    let (inputs, outputs) = einsum.axes.to_strs();
    let letters = |s: &str| s.chars().collect::<Vec<char>>();
    let (Some(a), Some(b), Some(c)) = (inputs.first(), inputs.get(1), outputs.first()) else {
        return Ok(None);
    };
    let (a, b, c) = (letters(a), letters(b), letters(c));
    let pattern = inputs.len() == 2
        && outputs.len() == 1
        && a.len() == 4
        && b.len() == 2
        && c == [a[0], b[0], a[2], a[3]]
        && b[1] == a[1]
        && !a.contains(&b[0]);
    if !pattern || einsum.q_params.is_some() || node.inputs.len() != 2 {
        return Ok(None);
    }
    let x = model.outlet_fact(node.inputs[0])?;
    let Some(&[1, c_in, h_in, w_in]) = x.shape.as_concrete() else {
        return Ok(None);
    };
    let Some(weights) = model.outlet_fact(node.inputs[1])?.konst.clone() else {
        return Ok(None);
    };
    if x.datum_type != f32::datum_type()
        || weights.datum_type() != f32::datum_type()
        || weights.rank() != 2
        || weights.shape()[1] != c_in
    {
        return Ok(None);
    }
    let c_out = weights.shape()[0];
    let (last, bias) = match sole_reader_with_const(model, node.id, "Add")? {
        Some((add, b)) if b.shape() == [1, c_out, 1, 1] => {
            (add, b.try_as_plain_ram()?.as_slice::<f32>()?.to_vec())
        }
        _ => (node.id, vec![0.0; c_out]),
    };
    let geometry = PatchGeometry {
        c_in,
        c_out,
        h_in,
        w_in,
        factor: 1,
    };
    let weights = weights.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
    Ok(Some(OneByOne {
        geometry,
        weights,
        bias,
        first: node.id,
        last,
    }))
}

/// The input shape and constant weights of a convolution node (`Conv` or `Deconv`): an f32
/// `[1, c_in, h_in, w_in]` input with `c_in` the spec's, a constant f32 kernel `[c_out, c_in,
/// kh, kw]`, and a constant bias of one value or one per output channel (expanded).
struct NodeWeights {
    c_in: usize,
    h_in: usize,
    w_in: usize,
    c_out: usize,
    kernel: Arc<Tensor>,
    bias: Vec<f32>,
}

/// [`NodeWeights`] of `node` (inputs: data, kernel, bias), or `None` where it has others.
fn node_weights(
    model: &TypedModel,
    node: &TypedNode,
    spec: &PoolSpec,
) -> TractResult<Option<NodeWeights>> {
    if node.inputs.len() != 3 || spec.kernel_shape.len() != 2 {
        return Ok(None);
    }
    let x = model.outlet_fact(node.inputs[0])?;
    let Some(&[1, c_in, h_in, w_in]) = x.shape.as_concrete() else {
        return Ok(None);
    };
    let (Some(kernel), Some(bias)) = (
        model.outlet_fact(node.inputs[1])?.konst.clone(),
        model.outlet_fact(node.inputs[2])?.konst.clone(),
    ) else {
        return Ok(None);
    };
    let c_out = spec.output_channels;
    let (kh, kw) = (spec.kernel_shape[0], spec.kernel_shape[1]);
    if x.datum_type != f32::datum_type()
        || c_in != spec.input_channels
        || kernel.datum_type() != f32::datum_type()
        || bias.datum_type() != f32::datum_type()
        || kernel.shape() != [c_out, c_in, kh, kw]
    {
        return Ok(None);
    }
    let bias: Vec<f32> = match bias.try_as_plain_ram()?.as_slice::<f32>()? {
        [b] => vec![*b; c_out],
        b if b.len() == c_out => b.to_vec(),
        _ => return Ok(None),
    };
    Ok(Some(NodeWeights {
        c_in,
        h_in,
        w_in,
        c_out,
        kernel,
        bias,
    }))
}

/// The doubling step ([`deconv`]) for one `Deconv` node (kernel 3x3, stride 2, padding 1,
/// output padding 1, one group, constant weights and bias), with the batch norm's `Mul` and
/// `Add` of `[1, c_out, 1, 1]` constants after it folded in where they follow; and those nodes.
fn direct_op_for_deconv(
    model: &TypedModel,
    node: &TypedNode,
    deconv: &Deconv,
    lanes: Lanes,
) -> TractResult<Option<(DirectConv, Vec<usize>)>> {
    let spec = &deconv.pool_spec;
    let ones = |v: &[usize], n: usize| v.len() == 2 && v.iter().all(|&x| x == n);
    let padded_by_one = matches!(&spec.padding,
        PaddingSpec::Explicit(before, after) if ones(before, 1) && ones(after, 1));
    if deconv.group != 1
        || deconv.kernel_format != KernelFormat::OIHW
        || spec.data_format != DataFormat::NCHW
        || spec.kernel_shape.as_slice() != [3, 3]
        || !ones(&spec.strides(), 2)
        || !ones(&spec.dilations(), 1)
        || !ones(&deconv.adjustments, 1)
        || !padded_by_one
    {
        return Ok(None);
    }
    let Some(NodeWeights {
        c_in,
        h_in,
        w_in,
        c_out,
        kernel,
        bias,
    }) = node_weights(model, node, spec)?
    else {
        return Ok(None);
    };
    let g = deconv::DeconvGeometry {
        c_in,
        c_out,
        h_in,
        w_in,
    };
    let kernel = kernel.try_as_plain_ram()?;
    let Some(mut step) = deconv::Deconv3x3s2::new(g, kernel.as_slice::<f32>()?, &bias, lanes)
    else {
        return Ok(None);
    };
    // The batch norm tract leaves as `x * slope + inter`, per channel.
    let per_channel = |t: &Arc<Tensor>| -> TractResult<Option<Vec<f32>>> {
        if t.shape() != [1, c_out, 1, 1] {
            return Ok(None);
        }
        Ok(Some(t.try_as_plain_ram()?.as_slice::<f32>()?.to_vec()))
    };
    let mut chain = vec![];
    if let Some((mul, slope)) = sole_reader_with_const(model, node.id, "Mul")? {
        if let Some((add, inter)) = sole_reader_with_const(model, mul, "Add")? {
            if let (Some(scale), Some(shift)) = (per_channel(&slope)?, per_channel(&inter)?) {
                if step.set_affine(&scale, &shift) {
                    chain = vec![mul, add];
                }
            }
        }
    }
    Ok(Some((DirectConv::new(DirectKernel::Deconv(step)), chain)))
}

/// The direct op for one `Conv` node, or `None` where neither kernel takes it.
fn direct_op_for(
    model: &TypedModel,
    node: &TypedNode,
    conv: &Conv,
    winograd: bool,
    lanes: Lanes,
) -> TractResult<Option<DirectConv>> {
    let spec = &conv.pool_spec;
    if conv.q_params.is_some() || conv.group != 1 || spec.data_format != DataFormat::NCHW {
        return Ok(None);
    }
    let Some(NodeWeights {
        c_in,
        h_in,
        w_in,
        c_out,
        kernel,
        bias,
    }) = node_weights(model, node, spec)?
    else {
        return Ok(None);
    };
    let (kh, kw) = (spec.kernel_shape[0], spec.kernel_shape[1]);
    let kernel = kernel.try_as_plain_ram()?;
    let weights = kernel.as_slice::<f32>()?;
    let (strides, dilations) = (spec.strides(), spec.dilations());
    let pads = match &spec.padding {
        PaddingSpec::Valid => Some(([0, 0], [0, 0])),
        PaddingSpec::Explicit(before, after) if before.len() == 2 && after.len() == 2 => {
            Some(([before[0], before[1]], [after[0], after[1]]))
        }
        _ => None,
    };
    let Some((before, after)) = pads else {
        return Ok(None);
    };
    let kernel =
        if (kh, kw) == (3, 3) && strides.iter().all(|&s| s == 1) && dilations[0] == dilations[1] {
            let g = Conv3x3Geometry {
                c_in,
                c_out,
                h_in,
                w_in,
                pad_top: before[0],
                pad_bottom: after[0],
                pad_left: before[1],
                pad_right: after[1],
                dilation: dilations[0],
            };
            if winograd && winograd::supported(&g) {
                Winograd3x3::new(g, weights, &bias, false, lanes).map(DirectKernel::Winograd3x3)
            } else {
                Conv3x3::new(g, weights, &bias, false).map(DirectKernel::Conv3x3)
            }
        } else if kh == kw
            && strides.iter().all(|&s| s == kh)
            && dilations.iter().all(|&d| d == 1)
            && before == [0, 0]
            && after == [0, 0]
        {
            let g = PatchGeometry {
                c_in,
                c_out,
                h_in,
                w_in,
                factor: kh,
            };
            Patchify::new(g, weights, &bias, false, lanes).map(DirectKernel::Patchify)
        } else {
            None
        };
    Ok(kernel.map(DirectConv::new))
}

#[cfg(test)]
pub(crate) mod tests {
    /// Deterministic values in [-0.5, 0.5).
    pub fn pseudo_random(n: usize, seed: u64) -> Vec<f32> {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-0.5..0.5)).collect()
    }

    /// `run` (writing a kernel's output) split over a team of three threads gives `single`, the
    /// one-thread output, bit for bit.
    pub fn assert_same_on_a_team(single: &[f32], what: &str, run: impl FnOnce(&mut [f32])) {
        let team = super::team::Team::new(3, 50, "test-team").unwrap();
        let mut split = vec![f32::NAN; single.len()];
        super::team::with_team(Some(&team), || run(&mut split));
        assert!(
            single
                .iter()
                .zip(&split)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{what}: the team's output differs"
        );
    }

    /// The product widths this CPU runs: AVX2, and AVX-512 where it has AVX-512F.
    pub fn lanes_here() -> Vec<super::Lanes> {
        let mut lanes = vec![super::Lanes::Avx2];
        if super::Lanes::detect(true) == super::Lanes::Avx512 {
            lanes.push(super::Lanes::Avx512);
        }
        lanes
    }

    /// One kernel's outputs at every width of [`lanes_here`], the same bits.
    pub fn assert_same_widths(outputs: &[Vec<f32>], what: &str) {
        for out in &outputs[1..] {
            assert!(
                out.iter()
                    .zip(&outputs[0])
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{what}: AVX-512 and AVX2 outputs differ"
            );
        }
    }

    /// Every output within float rounding of a sum of `terms` products of values in [-0.5, 0.5).
    pub fn assert_close(got: &[f32], expected: &[f32], terms: usize, what: &str) {
        let tolerance = 1e-6 * terms as f32;
        for (i, (a, b)) in got.iter().zip(expected).enumerate() {
            assert!(
                (a - b).abs() <= tolerance,
                "{what}: output {i}: {a} against {b}"
            );
        }
    }
}
