"""Loader for `dynamo sim gen` datasets (manifest.json + scenes/*.input.npy, *.label.npy).

Everything is loaded into memory once (2000 scenes: 2.1 GB of inputs, 0.5 GB of labels),
split by scene index: the last `val_fraction` of the indices are held out for validation.
Augmentation (training only), as the original: smooth Gaussian-process-like noise on x, y,
z (sigma drawn up to 3 mm, a 16x16 random field upsampled bilinearly), and a horizontal flip
with its labels (x mirrored about the target's mean x; a GRASP-OPT pitch label changes sign,
roll does not: mirroring x commutes with a turn about x and reverses one about y).
"""

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

UNLABELLED = -100.0


LABELS = ("penalty", "no-penalty", "original", "original-no-penalty")
# The original's rule for a success's label from the target's movement (dynamo_sim::grasp::
# success_label): 1 - m below MAX_P_MOVE, 1 - MAX_P_MOVE below ZERO_LABEL_MOVEMENT, else 0.
MAX_P_MOVE = 0.3
ZERO_LABEL_MOVEMENT = 0.8


def success_label(movement: float) -> float:
    if movement < MAX_P_MOVE:
        return 1.0 - movement
    return 1.0 - MAX_P_MOVE if movement < ZERO_LABEL_MOVEMENT else 0.0


def grasp_opt_labels(label: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """GRASP-OPT's (3, 256, 256) targets from a scene's label map and angle map: the
    affordance is the best trial's score where angle trials ran and the normal's elsewhere;
    roll and pitch are labelled where a trial succeeded (score > 0), -100 elsewhere."""
    y = np.full((3, 256, 256), UNLABELLED, np.float32)
    tried = angle[0] != UNLABELLED
    y[0] = np.where(tried, angle[0], label)
    ok = tried & (angle[0] > 0)
    y[1:3] = np.where(ok[None], angle[1:3], UNLABELLED)
    return y


def load(dataset_dir: Path, limit: int | None = None, labels: str = "penalty", outputs: int = 1,
         channels: int | None = None):
    """Inputs (N, C, 256, 256) float32, labels (N, 256, 256) float32 (or (N, 3, 256, 256)
    with `outputs` 3: GRASP-OPT's targets from the angle maps, [`grasp_opt_labels`]),
    manifest entries.

    C is 4 (x, y, z, mask) or, for a dataset generated with `camera.colour = true`, 7 (and
    r, g, b in 0..1: DYNAMO-GRASP RGB); every scene of a dataset has the same C. `channels` 4
    reads only the first four of a colour dataset (its depth channels are a depth dataset's,
    byte for byte), so one colour dataset serves a depth model too.

    `labels`: "penalty" reads the dataset's label maps (a success scores 1 - p_move by the
    original's rule); "no-penalty" rebuilds them from the manifest's grasps with every success
    scored 1 (the thesis' "Dyn w/o PEN" ablation, with `--loss mse`); "original" is the
    original's preprocessing (`process_raw_files.py`), which also labels a timed-out push in
    contact (its `penetration`) by the target's movement as it labels a success, where the
    thesis and the dataset label it 0: an experiment on label noise, not a shipped recipe;
    "original-no-penalty" is the same without p_move (success and such a timeout score 1), the
    thesis' w/o PEN ablation on the original's labels.
    """
    if labels not in LABELS:
        raise ValueError(f"labels {labels!r}: expected one of {LABELS}")
    dataset_dir = Path(dataset_dir)
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    if manifest.get("format") != "dynamo-sim-dataset/2":
        raise ValueError(f"{dataset_dir}/manifest.json: format {manifest.get('format')!r}")
    entries = manifest["entries"][:limit] if limit else manifest["entries"]
    n = len(entries)
    stored = np.load(dataset_dir / entries[0]["input"], mmap_mode="r").shape[0] if n else 4
    if stored not in (4, 7):
        raise ValueError(f"{entries[0]['input']}: {stored} channels; expected 4 or 7")
    if channels is None:
        channels = stored
    elif channels not in (4, 7) or channels > stored:
        raise ValueError(f"channels {channels}: the dataset has {stored}; expected 4 or {stored}")
    if outputs == 3 and n and "angle" not in entries[0]:
        raise ValueError(f"{dataset_dir}: no angle labels (generate with --sim tools/sim/grasp_opt.toml)")
    x = np.empty((n, channels, 256, 256), np.float32)
    y = np.empty((n, 256, 256) if outputs == 1 else (n, 3, 256, 256), np.float32)
    for i, e in enumerate(entries):
        xi = np.load(dataset_dir / e["input"], mmap_mode="r")
        yi = np.load(dataset_dir / e["label"])
        if xi.shape != (stored, 256, 256) or yi.shape != (256, 256):
            raise ValueError(f"{e['input']}: shapes {xi.shape}, {yi.shape}; expected ({stored}, 256, 256)")
        x[i] = xi[:channels]
        if outputs == 3:
            y[i] = grasp_opt_labels(yi, np.load(dataset_dir / e["angle"]))
            continue
        if labels in ("no-penalty", "original-no-penalty"):
            # Every grasp 1 or 0: the original's rule also counts a timed-out push in.
            positive = ("success",) if labels == "no-penalty" else ("success", "timeout")
            yi = np.full((256, 256), UNLABELLED, np.float32)
            for g in e["grasps"]:
                r, c = g["cell"]
                yi[r, c] = 1.0 if g["outcome"] in positive else 0.0
        elif labels == "original":
            yi = yi.copy()
            for g in e["grasps"]:
                if g["outcome"] == "timeout":
                    r, c = g["cell"]
                    yi[r, c] = success_label(g["movement"])
        y[i] = yi
    return x, y, manifest, entries


def split(n: int, val_fraction: float):
    k = max(1, int(round(n * val_fraction)))
    return np.arange(0, n - k), np.arange(n - k, n)


def augment(
    x: torch.Tensor,
    y: torch.Tensor,
    gen: torch.Generator,
    max_sigma_m: float = 0.003,
    colour_dropout: float = 0.5,
):
    """Noise and flips on a batch (in place on copies); with colour channels also colour
    jitter (per-sample channel gains 0.7-1.3 and a random channel order) and colour dropout
    (the channels set to neutral grey for `colour_dropout` of the samples). The scenes'
    colours are random and say nothing of a grasp by themselves: without these, a small
    network trained on 1900 scenes learns the colours instead of the geometry (val pick
    quality 0.24 against the depth model's 0.73 here), with them it must work from depth
    and may use colour where it helps (edges, labels)."""
    x = x.clone()
    y = y.clone()
    b = x.shape[0]
    dev = x.device  # `gen` must live there too
    if x.shape[1] == 7:
        gains = 0.7 + 0.6 * torch.rand(b, 3, 1, 1, generator=gen, device=dev)
        order = torch.argsort(torch.rand(b, 3, generator=gen, device=dev), dim=1)
        rgb = torch.gather(x[:, 4:7], 1, order[:, :, None, None].expand(-1, -1, 256, 256))
        rgb = (rgb * gains).clamp(0, 1)
        drop = (torch.rand(b, generator=gen, device=dev) < colour_dropout)[:, None, None, None]
        x[:, 4:7] = torch.where(drop, torch.full_like(rgb, 0.5), rgb)
    sigma = torch.rand(b, 1, 1, 1, generator=gen, device=dev) * max_sigma_m
    field = torch.randn(b, 3, 16, 16, generator=gen, device=dev)
    field = F.interpolate(field, size=(256, 256), mode="bilinear", align_corners=False)
    valid = (x[:, 2:3] > 0).float()
    x[:, 0:3] += field * sigma * valid
    flip = torch.rand(b, generator=gen, device=dev) < 0.5
    if flip.any():
        xf = torch.flip(x[flip], dims=[-1])
        mask = xf[:, 3:4]
        mean_x = (xf[:, 0:1] * mask).sum(dim=(2, 3), keepdim=True) / mask.sum(dim=(2, 3), keepdim=True).clamp(min=1)
        xf[:, 0:1] = torch.where(valid[flip].flip(-1) > 0, 2 * mean_x - xf[:, 0:1], xf[:, 0:1])
        x[flip] = xf
        yf = torch.flip(y[flip], dims=[-1])
        if yf.dim() == 4:  # GRASP-OPT: pitch changes sign under the mirror
            pitch = yf[:, 2]
            yf[:, 2] = torch.where(pitch != UNLABELLED, -pitch, pitch)
        y[flip] = yf
    return x, y
