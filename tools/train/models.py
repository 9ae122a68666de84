"""Affordance networks: the DYNAMO-GRASP reference and the variant dynamo-rt ships.

Both take the crop stage's tensor (N, 4, 256, 256: x, y, z in metres in the camera frame,
target mask) and return (N, 1, 256, 256) grasp affordance in [0, 1]; the fast network with
``outputs=3`` is GRASP-OPT's (thesis chapter 5): affordance, then roll and pitch offsets
from the normal approach in radians (within +-``ANGLE_RANGE_RAD``; dynamo_grasp::approach).

- ``DynamoGraspLinformer``: the architecture the original repository trained (FACTS.md
  section 1): 16x16 patches, Linformer encoder (dim 128, depth 12, 8 heads, k = 64), CLS-token
  head decoded by three transposed convolutions. About 3 M parameters.
- ``FastAffordanceNet``: what we ship. An encoder to 1/16 resolution (receptive field ~190
  cells, i.e. the whole object in the 0.30 m window), one skip at 1/8, and a DepthToSpace
  (PixelShuffle) decoder that predicts each 8x8 output block from one feature vector, so no
  convolution runs at full resolution (FACTS.md section 7: tract's cost is in
  full-resolution convolutions and resizes). Arch ``fast-s2d`` (the shipped depth models)
  downsamples by SpaceToDepth and 1x1 convolutions, ``fast`` (RGB, GRASP-OPT) by strided
  3x3 convolutions.
"""

import torch
import torch.nn as nn
import torch.nn.functional as F

# Fixed input normalisation (metres -> ~unit range); part of the exported graph.
XY_SCALE_M = 0.1
Z_CENTRE_M = 0.5
Z_SCALE_M = 0.1
# GRASP-OPT's roll and pitch outputs lie within +- this, radians (tanh-bounded; the labels'
# tilt is 15 deg = 0.26 rad, the cluster stage accepts at most 30 deg).
ANGLE_RANGE_RAD = 0.5


def normalisation(channels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel (scale, shift), shape (1, C, 1, 1): x, y, z to about unit scale, the mask as
    it is, r, g, b (if any) centred. A broadcast multiply-add in training; in the exported
    ``fast-s2d`` graph folded into the stem (`fold_input_normalisation`). Slicing the channels
    apart and concatenating them again, as this once did, cost tract two full copies of the
    1 MiB input (docs/performance.md)."""
    scale = [1.0 / XY_SCALE_M, 1.0 / XY_SCALE_M, 1.0 / Z_SCALE_M, 1.0]
    shift = [0.0, 0.0, -Z_CENTRE_M / Z_SCALE_M, 0.0]
    if channels > 4:
        scale += [1.0 / 0.25] * (channels - 4)
        shift += [-0.5 / 0.25] * (channels - 4)
    as_tensor = lambda v: torch.tensor(v, dtype=torch.float32).reshape(1, channels, 1, 1)  # noqa: E731
    return as_tensor(scale), as_tensor(shift)


def conv_bn(cin, cout, stride=1, dilation=1, kernel=3):
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=dilation * (kernel // 2), dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def space_to_depth_down(cin, cout, factor=2):
    """Downsampling by ``factor`` as SpaceToDepth and a 1x1 conv+BN+ReLU, written as the one
    convolution that is: kernel ``factor`` x ``factor``, stride ``factor``, no padding (the
    kernel's weight [o, c, i, j] is the 1x1's weight on SpaceToDepth channel c*f*f + i*f + j).
    tract runs it as one matrix product over a lazily gathered input; written as
    PixelUnshuffle and a 1x1 conv, tract materialised the block transpose in three MoveAxis
    copies per step, 31 % of the run (docs/performance.md)."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, factor, stride=factor, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class FastAffordanceNet(nn.Module):
    """Strided conv encoder, one skip, DepthToSpace decoder. ``width`` scales all channels.

    ``downsample="conv"``: each halving a 3x3 stride-2 convolution (stem at 1/2, then 1/4,
    1/8, 1/16). ``"s2d"`` (arch ``fast-s2d``): SpaceToDepth steps instead, the stem straight
    to 1/4 (4x4 blocks, 1x1 conv to ``width``), then 2x2 blocks to 1/8 and 1/16; the 3x3
    convolutions at 1/8 and 1/16, the skip and the decoder are the same. Fewer
    multiply-accumulates (82 M against 121 M at width 16) and no strided convolution, which
    tract runs slowest (docs/performance.md)."""

    def __init__(self, width: int = 16, in_channels: int = 4, outputs: int = 1, downsample: str = "conv"):
        super().__init__()
        if outputs not in (1, 3):
            raise ValueError(f"outputs {outputs}: expected 1 (affordance) or 3 (and roll, pitch)")
        if downsample not in ("conv", "s2d"):
            raise ValueError(f"downsample {downsample!r}: expected conv or s2d")
        w = width
        self.in_channels = in_channels
        self.outputs = outputs
        scale, shift = normalisation(in_channels)
        self.register_buffer("input_scale", scale, persistent=False)
        self.register_buffer("input_shift", shift, persistent=False)
        # Set by `fold_input_normalisation` (export only): the stem's weights carry it.
        self.normalisation_folded = False
        if downsample == "conv":
            self.stem = conv_bn(in_channels, w, stride=2)  # 128
            self.enc1 = conv_bn(w, 2 * w, stride=2)  # 64
            down8, down16 = conv_bn(2 * w, 3 * w, stride=2), conv_bn(3 * w, 4 * w, stride=2)
        else:
            self.stem = space_to_depth_down(in_channels, w, factor=4)  # 64
            self.enc1 = nn.Identity()
            down8, down16 = space_to_depth_down(w, 3 * w), space_to_depth_down(3 * w, 4 * w)
        self.enc2 = nn.Sequential(down8, conv_bn(3 * w, 3 * w))  # 32
        self.enc3 = nn.Sequential(
            down16,  # 16
            conv_bn(4 * w, 4 * w, dilation=2),
            conv_bn(4 * w, 4 * w, dilation=2),
        )
        # 1/16 -> 1/8: 4w channels -> w channels at twice the resolution.
        self.up = nn.PixelShuffle(2)
        self.fuse = conv_bn(w + 3 * w, 3 * w)
        # 1/8 -> full: each feature predicts its 8x8 block.
        self.head = nn.Conv2d(3 * w, 64 * outputs, 1)
        self.to_full = nn.PixelShuffle(8)

    def forward(self, x):
        mask = x[:, 3:4]
        h = x if self.normalisation_folded else x * self.input_scale + self.input_shift
        h = self.stem(h)
        h = self.enc1(h)
        s8 = self.enc2(h)
        h = self.enc3(s8)
        h = torch.cat([self.up(h), s8], dim=1)
        h = self.fuse(h)
        logits = self.to_full(self.head(h))
        if self.outputs == 1:
            return torch.sigmoid(logits) * mask
        affordance = torch.sigmoid(logits[:, 0:1]) * mask
        angles = torch.tanh(logits[:, 1:3]) * ANGLE_RANGE_RAD * mask
        return torch.cat([affordance, angles], dim=1)


def fold_input_normalisation(model: nn.Module) -> bool:
    """For export, in place, on a model in eval mode: move the fixed input normalisation into
    the stem, so the exported graph's first node is the stem convolution reading the input
    tensor (no 1 MiB multiply-add pass before it). Exact where the stem convolution has no
    padding (arch ``fast-s2d``): conv(s x + b) = conv_{W s}(x) + sum(W b), and the constant
    moves into the batch norm's running mean. Returns whether it folded (False: another
    architecture, left as it is)."""
    stem = getattr(model, "stem", None)
    if not isinstance(model, FastAffordanceNet) or model.normalisation_folded:
        return False
    conv, bn = stem[0], stem[1]
    if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)) or conv.padding != (0, 0):
        return False
    if model.training:
        raise ValueError("fold_input_normalisation: the model must be in eval mode")
    scale = model.input_scale.reshape(1, -1, 1, 1)
    shift = model.input_shift.reshape(1, -1, 1, 1)
    with torch.no_grad():
        constant = (conv.weight * shift).sum(dim=(1, 2, 3))
        conv.weight.mul_(scale)
        bn.running_mean.sub_(constant)
    model.normalisation_folded = True
    return True


class LinformerSelfAttention(nn.Module):
    """Multi-head attention with keys and values projected from n tokens to k (Linformer)."""

    def __init__(self, dim, seq_len, heads=8, k=64):
        super().__init__()
        self.heads = heads
        self.dim_head = dim // heads
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_k = nn.Linear(dim, dim, bias=False)
        self.to_v = nn.Linear(dim, dim, bias=False)
        self.proj_k = nn.Parameter(torch.randn(seq_len, k) / k**0.5)
        self.proj_v = nn.Parameter(torch.randn(seq_len, k) / k**0.5)
        self.to_out = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape
        h, dh = self.heads, self.dim_head
        q = self.to_q(x)
        # (b, n, d) -> (b, k, d) along the sequence.
        kp = torch.einsum("bnd,nk->bkd", self.to_k(x), self.proj_k)
        vp = torch.einsum("bnd,nk->bkd", self.to_v(x), self.proj_v)
        q = q.reshape(b, n, h, dh).transpose(1, 2)
        kp = kp.reshape(b, -1, h, dh).transpose(1, 2)
        vp = vp.reshape(b, -1, h, dh).transpose(1, 2)
        att = torch.softmax(q @ kp.transpose(-1, -2) / dh**0.5, dim=-1)
        out = (att @ vp).transpose(1, 2).reshape(b, n, d)
        return self.to_out(out)


class LinformerBlock(nn.Module):
    def __init__(self, dim, seq_len, heads, k):
        super().__init__()
        self.n1 = nn.LayerNorm(dim)
        self.att = LinformerSelfAttention(dim, seq_len, heads, k)
        self.n2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x):
        x = x + self.att(self.n1(x))
        return x + self.ff(self.n2(x))


class DynamoGraspLinformer(nn.Module):
    """The original DYNAMO-GRASP network (FACTS.md section 1)."""

    def __init__(self, dim=128, depth=12, heads=8, k=64, patch=16):
        super().__init__()
        self.patch = patch
        n = (256 // patch) ** 2 + 1
        pd = patch * patch * 4
        self.embed = nn.Sequential(nn.LayerNorm(pd), nn.Linear(pd, dim), nn.LayerNorm(dim))
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos = nn.Parameter(torch.randn(1, n, dim) * 0.02)
        self.blocks = nn.ModuleList([LinformerBlock(dim, n, heads, k) for _ in range(depth)])
        self.head_norm = nn.LayerNorm(dim)
        self.head_fc = nn.Linear(dim, 1024)

        def up(cin, cout, last=False):
            layers = [nn.ConvTranspose2d(cin, cout, 3, stride=2, padding=1, output_padding=1)]
            if not last:
                layers += [nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]
            return nn.Sequential(*layers)

        self.decoder = nn.Sequential(up(1, 64), up(64, 32), up(32, 1, last=True))

    def forward(self, x):
        b = x.shape[0]
        p = self.patch
        # (b, 4, 256, 256) -> (b, 256 patches, p*p*4)
        t = x.reshape(b, 4, 256 // p, p, 256 // p, p).permute(0, 2, 4, 3, 5, 1)
        t = t.reshape(b, (256 // p) ** 2, p * p * 4)
        t = self.embed(t)
        t = torch.cat([self.cls.expand(b, -1, -1), t], dim=1) + self.pos
        for blk in self.blocks:
            t = blk(t)
        c = F.relu(self.head_fc(self.head_norm(t[:, 0])))
        return torch.sigmoid(self.decoder(c.reshape(b, 1, 32, 32)))


def build(name: str, width: int = 16, in_channels: int = 4, outputs: int = 1) -> nn.Module:
    """`in_channels` 4 (x, y, z, mask) or 7 (and r, g, b: DYNAMO-GRASP RGB; fast only);
    `outputs` 1 or 3 (GRASP-OPT; fast only)."""
    if name == "fast":
        return FastAffordanceNet(width, in_channels, outputs)
    if name == "fast-s2d":
        return FastAffordanceNet(width, in_channels, outputs, downsample="s2d")
    if name == "reference":
        if in_channels != 4 or outputs != 1:
            raise ValueError("the reference network takes 4 channels and has one output")
        return DynamoGraspLinformer()
    raise ValueError(f"unknown architecture {name!r} (fast, fast-s2d, reference)")


def macs(model: nn.Module) -> int:
    """Multiply-accumulates of one forward pass on 1xCx256x256 (convolutions and linears)."""
    total = 0

    def hook(mod, inp, out):
        nonlocal total
        if isinstance(mod, nn.Conv2d):
            total += out.numel() * mod.in_channels // mod.groups * mod.kernel_size[0] * mod.kernel_size[1]
        elif isinstance(mod, nn.ConvTranspose2d):
            total += inp[0].numel() * mod.out_channels * mod.kernel_size[0] * mod.kernel_size[1]
        elif isinstance(mod, nn.Linear):
            total += out.numel() * mod.in_features

    hs = [m.register_forward_hook(hook) for m in model.modules()]
    with torch.no_grad():
        model.eval()
        model(torch.zeros(1, getattr(model, "in_channels", 4), 256, 256))
    for h in hs:
        h.remove()
    return total
