"""Export an affordance network to ONNX (1x4x256x256 'xyzm' in, 1x1x256x256 'affordance' out).

    python tools/train/export.py --arch fast --width 16 --weights run/weights.pt --out models/x.onnx
    python tools/train/export.py --arch reference --out models/reference/dynamo_grasp_linformer.onnx

Without --weights the network keeps its seeded initial weights (for latency benchmarks).
After export, onnxruntime's output is compared with PyTorch's on random inputs.
"""

import argparse
import copy
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import models  # noqa: E402

OPSET = 17


def export(model: torch.nn.Module, out: Path) -> None:
    """Write `model` as ONNX; the input normalisation folded into the stem where that is
    exact (`models.fold_input_normalisation`), on a copy: `model` itself is left as it is,
    so the caller's PyTorch-against-onnxruntime check also checks the fold."""
    model.eval()
    model = copy.deepcopy(model)
    models.fold_input_normalisation(model)
    channels = getattr(model, "in_channels", 4)
    dummy = torch.zeros(1, channels, 256, 256)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        model,
        (dummy,),
        str(out),
        input_names=["xyzm" if channels == 4 else "xyzmrgb"],
        output_names=["affordance" if getattr(model, "outputs", 1) == 1 else "affordance_roll_pitch"],
        opset_version=OPSET,
        dynamo=False,
    )


def onnxruntime_max_diff(model: torch.nn.Module, path: Path, inputs: np.ndarray) -> float:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst = 0.0
    with torch.no_grad():
        for x in inputs:
            ref = model(torch.from_numpy(x[None])).numpy()
            got = sess.run(None, {sess.get_inputs()[0].name: x[None]})[0]
            worst = max(worst, float(np.abs(ref - got).max()))
    return worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", default="fast", choices=["fast", "fast-s2d", "reference"])
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--weights", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--outputs", type=int, default=1, choices=[1, 3], help="3: GRASP-OPT")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    model = models.build(args.arch, args.width, outputs=args.outputs)
    if args.weights:
        model.load_state_dict(torch.load(args.weights, map_location="cpu"))
    model.eval()
    export(model, args.out)
    rng = np.random.default_rng(args.seed)
    x = np.zeros((3, 4, 256, 256), np.float32)
    x[:, 0:2] = rng.uniform(-0.15, 0.15, (3, 2, 256, 256))
    x[:, 2] = rng.uniform(0.3, 0.7, (3, 256, 256))
    x[:, 3] = rng.uniform(0, 1, (3, 256, 256)) > 0.5
    diff = onnxruntime_max_diff(model, args.out, x)
    params = sum(p.numel() for p in model.parameters())
    print(
        f"{args.out}: {args.arch} width {args.width}, {params} parameters, "
        f"{models.macs(model) / 1e6:.1f} M MACs; onnxruntime vs PyTorch max |diff| {diff:.2e}"
    )
    return 0 if diff <= 1e-4 else 1


if __name__ == "__main__":
    sys.exit(main())
