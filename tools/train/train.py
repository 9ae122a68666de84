"""Train an affordance network on a `dynamo sim gen` dataset and export it to ONNX.

    python tools/train/train.py --data data/train2000 --arch fast --width 12 --epochs 20 \
        --out runs/fast12 [--export models/dynamo_grasp_fast.onnx]

Loss (`--loss`): `lymax`, the thesis' L_Ymax, the mean squared error over the `--top-k` (15)
labelled pixels the network currently scores highest, per sample, plus `--all-weight` times
the MSE over every labelled pixel (0 = pure L_Ymax); `mse`, the plain MSE over every labelled
pixel (the thesis' "Dyn w/ MSR" ablation). `--mse-warmup-epochs N` trains the first N epochs
with the plain MSE and the rest with `--loss`: L_Ymax follows the network's own ranking, which
is noise at the start of training; a warm start with the dense MSE gradient gives it a ranking
to refine (same epochs, optimiser and schedule as one run of either loss; an experiment, not
the shipped recipe: docs/results/warm-start/). Labels (`--labels`): `penalty`, the dataset's
(a success scores 1 - p_move); `no-penalty`, every success 1. The thesis' "Dyn w/o PEN"
"further removes" the penalty from "Dyn w/ MSR": `--loss mse --labels no-penalty`.
`original`: the original's preprocessing, which also scores a timed-out push in contact by the
target's movement (label noise: an experiment, docs/results/label-noise/);
`original-no-penalty`, the same with every success and such a timeout 1 (w/o PEN on the
original's labels, `table34.py --label-rule original`).

GRASP-OPT (`--outputs 3`, a dataset generated with `--sim tools/sim/grasp_opt.toml`): the network
also predicts roll and pitch offsets from the normal approach; the loss adds `--angle-weight`
times the MSE (radians^2) over the cells whose best angle trial succeeded. Validation then
also reports the angle accuracy on the held-out trials: the mean angle between the predicted
approach and the best trial's, against the normal approach's.

Seeds are fixed (`--seed`); PyTorch runs deterministically on the CPU. Data-parallel on
several GPUs or hosts with torchrun (each rank trains on its share of every batch, gradients
averaged; rank 0 validates and exports):

    torchrun --nproc-per-node 4 tools/train/train.py --device cuda --data ... --out ...

After training: ONNX export, onnxruntime-vs-PyTorch and tract-vs-PyTorch agreement on
held-out samples (tract through `dynamo model run`), and a metrics.json with the curve,
timings and the checks.
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import dataset  # noqa: E402
import export as exporter  # noqa: E402
import models  # noqa: E402


def l_ymax(pred: torch.Tensor, label: torch.Tensor, top_k: int, all_weight: float) -> torch.Tensor:
    """L_Ymax over (B, 1, H, W) predictions and (B, H, W) labels (-100 = unlabelled)."""
    p = pred.flatten(1)
    y = label.flatten(1)
    labelled = y != dataset.UNLABELLED
    scores = torch.where(labelled, p.detach(), torch.full_like(p, -1.0))
    k = min(top_k, p.shape[1])
    idx = scores.topk(k, dim=1).indices
    sel = labelled.gather(1, idx)
    err = (p.gather(1, idx) - y.gather(1, idx)) ** 2
    loss = (err * sel).sum() / sel.sum().clamp(min=1)
    if all_weight > 0:
        all_err = ((p - torch.where(labelled, y, torch.zeros_like(y))) ** 2) * labelled
        loss = loss + all_weight * all_err.sum() / labelled.sum().clamp(min=1)
    return loss


def mse_all(pred: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Plain MSE over every labelled pixel (the MSR ablation)."""
    p = pred.flatten(1)
    y = label.flatten(1)
    labelled = y != dataset.UNLABELLED
    err = ((p - torch.where(labelled, y, torch.zeros_like(y))) ** 2) * labelled
    return err.sum() / labelled.sum().clamp(min=1)


def angle_mse(pred: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """MSE over the labelled cells of (B, 2, H, W) roll and pitch, radians^2."""
    labelled = label != dataset.UNLABELLED
    err = ((pred - torch.where(labelled, label, torch.zeros_like(label))) ** 2) * labelled
    return err.sum() / labelled.sum().clamp(min=1)


def tilted(v: np.ndarray, roll: float, pitch: float) -> np.ndarray:
    """dynamo_grasp::approach::tilted: v turned by roll about x, then pitch about y."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    x, y, z = v[0], cr * v[1] - sr * v[2], sr * v[1] + cr * v[2]
    out = np.array([cp * x + sp * z, y, -sp * x + cp * z])
    return out / np.linalg.norm(out)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))))


def angle_accuracy(pred: np.ndarray, entries: list) -> dict:
    """GRASP-OPT's angles on held-out trials. Over every point with angle trials whose best
    trial succeeded: the mean angle from the predicted approach (the roll and pitch maps at
    the cell applied to the normal approach) to the best trial's approach, beside the normal
    approach's; over every point with trials: the mean score of the trial nearest the
    predicted approach, beside the normal trial's and the best trial's."""
    err_pred, err_normal, chosen, normal, best, tilted_best = [], [], [], [], [], 0
    for p, e in zip(pred, entries):
        for g in e["grasps"]:
            trials = g.get("angle_trials")
            if not trials:
                continue
            r, c = g["cell"]
            v0 = np.asarray(g["approach_camera"], np.float64)
            offsets = [(0.0, 0.0)] + [(t["roll_rad"], t["pitch_rad"]) for t in trials]
            scores = [g["score"]] + [t["score"] for t in trials]
            dirs = [tilted(v0, a, b) for a, b in offsets]
            k = int(np.argmax(scores))  # first maximum: the normal wins ties, as the labels
            v_pred = tilted(v0, float(p[1, r, c]), float(p[2, r, c]))
            nearest = int(np.argmin([angle_deg(v_pred, d) for d in dirs]))
            chosen.append(scores[nearest])
            normal.append(scores[0])
            best.append(scores[k])
            if scores[k] > 0:
                err_pred.append(angle_deg(v_pred, dirs[k]))
                err_normal.append(angle_deg(dirs[0], dirs[k]))
                tilted_best += k != 0
    mean = lambda v: float(np.mean(v)) if v else float("nan")  # noqa: E731
    return {
        "points_with_trials": len(best), "points_with_a_success": len(err_pred),
        "best_is_tilted": tilted_best,
        "mean_error_deg_predicted": mean(err_pred), "mean_error_deg_normal": mean(err_normal),
        "mean_score_nearest_trial_to_prediction": mean(chosen),
        "mean_score_normal_trial": mean(normal), "mean_score_best_trial": mean(best),
    }


def pick_quality(pred: np.ndarray, label: np.ndarray) -> float:
    """Mean label of the best-scored labelled pixel per sample (what a top-1 pick earns)."""
    vals = []
    for p, y in zip(pred.reshape(len(pred), -1), label.reshape(len(label), -1)):
        lab = y != dataset.UNLABELLED
        if lab.any():
            vals.append(float(y[lab][np.argmax(p[lab])]))
    return float(np.mean(vals)) if vals else float("nan")


def predict(model, x: np.ndarray, batch: int = 16, device: str = "cpu") -> np.ndarray:
    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(x), batch):
            out.append(model(torch.from_numpy(x[i : i + batch]).to(device)).cpu().numpy())
    return np.concatenate(out)


def tract_check(dynamo: Path, onnx_path: Path, model, x: np.ndarray) -> float | None:
    """Max |tract - PyTorch| over `x`, or None when the dynamo binary is missing."""
    if not dynamo.exists():
        return None
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        paths = []
        for i, xi in enumerate(x):
            p = d / f"s{i}.input.npy"
            np.save(p, xi)
            paths.append(str(p))
        subprocess.run(
            [str(dynamo), "model", "run", "--model", str(onnx_path), "--out-dir", str(d / "out"), *paths],
            check=True,
            capture_output=True,
        )
        ref = predict(model, x)
        worst = 0.0
        for i in range(len(x)):
            got = np.load(d / "out" / f"s{i}.out.npy")
            worst = max(worst, float(np.abs(got - ref[i]).max()))
        return worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--arch", default="fast", choices=["fast", "fast-s2d", "reference"])
    ap.add_argument("--width", type=int, default=12)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--gamma", type=float, default=0.7, help="StepLR factor")
    ap.add_argument("--step", type=int, default=4, help="StepLR period, epochs")
    ap.add_argument("--top-k", type=int, default=15)
    ap.add_argument("--all-weight", type=float, default=0.25)
    ap.add_argument("--loss", default="lymax", choices=["lymax", "mse"])
    ap.add_argument("--mse-warmup-epochs", type=int, default=0,
                    help="train the first N epochs with the plain MSE, then with --loss")
    ap.add_argument("--labels", default="penalty", choices=list(dataset.LABELS))
    ap.add_argument("--outputs", type=int, default=1, choices=[1, 3], help="3: GRASP-OPT (angle maps)")
    ap.add_argument("--channels", type=int, choices=[4, 7],
                    help="input channels: 4 trains a depth model on a colour dataset (default: the dataset's)")
    ap.add_argument("--angle-weight", type=float, default=1.0, help="GRASP-OPT: weight of the angle MSE")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (one GPU per torchrun rank)")
    ap.add_argument("--val-fraction", type=float, default=0.05)
    ap.add_argument("--limit", type=int, help="use only the first N scenes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = all CPUs)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--export", type=Path, help="also write the ONNX model here")
    ap.add_argument("--dynamo", type=Path, default=Path("target/release/dynamo"))
    args = ap.parse_args()
    if args.outputs == 3 and (args.labels != "penalty" or args.arch != "fast"):
        ap.error("--outputs 3 (GRASP-OPT) trains the fast network on the penalty labels")

    # torchrun sets these; a plain run is rank 0 of 1.
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = args.device
    if world > 1:
        import torch.distributed as dist

        backend = "nccl" if device == "cuda" else "gloo"
        dist.init_process_group(backend)
        if device == "cuda":
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)
            device = f"cuda:{local}"
    lead = rank == 0
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    if device == "cpu":
        torch.use_deterministic_algorithms(True)
    else:
        # cuBLAS is deterministic only with a fixed workspace; a few CUDA kernels (the
        # backward of L_Ymax's gather among them, in some PyTorch versions) have no
        # deterministic form at all: warn about those instead of stopping the run.
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)
    if args.threads:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)

    t0 = time.time()
    x, y, manifest, entries = dataset.load(args.data, args.limit, args.labels, args.outputs, args.channels)
    tr, va = dataset.split(len(x), args.val_fraction)
    if lead:
        print(f"{len(x)} scenes ({len(tr)} train, {len(va)} val), labels {args.labels}, loss {args.loss}, "
              f"{world} rank(s), loaded in {time.time() - t0:.0f} s", flush=True)

    model = models.build(args.arch, args.width, in_channels=x.shape[1], outputs=args.outputs).to(device)
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[torch.device(device).index] if "cuda" in device else None)

    if not 0 <= args.mse_warmup_epochs <= args.epochs:
        ap.error(f"--mse-warmup-epochs {args.mse_warmup_epochs}: must be within 0..--epochs ({args.epochs})")
    epoch_loss = args.loss  # this epoch's affordance loss, set at the start of each epoch

    def affordance_objective(pred, label):
        if epoch_loss == "mse":
            return mse_all(pred, label)
        return l_ymax(pred, label, args.top_k, args.all_weight)

    def objective(pred, label):
        if args.outputs == 1:
            return affordance_objective(pred, label)
        return affordance_objective(pred[:, 0:1], label[:, 0]) + args.angle_weight * angle_mse(
            pred[:, 1:3], label[:, 1:3]
        )

    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=args.step, gamma=args.gamma)
    gen = torch.Generator().manual_seed(args.seed)
    # Augmentation runs where the batch trains: on a GPU the CPU would otherwise be the
    # bottleneck (a batch of 128 is 134 MB of noise fields and flips). On the CPU it draws
    # from the shuffling generator, as it always has, so CPU runs stay bit for bit the same.
    aug_gen = gen if device == "cpu" else torch.Generator(device=device).manual_seed(args.seed)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    curve = []
    train_start = time.time()
    for epoch in range(args.epochs):
        epoch_loss = "mse" if epoch < args.mse_warmup_epochs else args.loss
        model.train()
        perm = torch.from_numpy(tr)[torch.randperm(len(tr), generator=gen)]
        total, batches = 0.0, 0
        e0 = time.time()
        for i in range(0, len(perm), args.batch):
            # Every rank draws the same augmentation of the whole batch, then trains on its
            # share of it: the ranks together see what one process would.
            idx = perm[i : i + args.batch]
            if len(idx) < world:
                continue  # every rank skips it alike: a rank without samples would stall DDP
            xb, yb = dataset.augment(xt[idx].to(device), yt[idx].to(device), aug_gen)
            xb, yb = xb[rank::world], yb[rank::world]
            loss = objective(net(xb), yb)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item()
            batches += 1
        sched.step()
        if not lead:
            continue
        pv = predict(model, x[va], device=device)
        pa, ya = (pv, y[va]) if args.outputs == 1 else (pv[:, 0:1], y[va][:, 0])
        with torch.no_grad():
            val_loss = float(l_ymax(torch.from_numpy(pa), torch.from_numpy(ya), args.top_k, 0.0))
        q = pick_quality(pa, ya)
        point = {"epoch": epoch + 1, "loss": epoch_loss, "train_loss": total / max(batches, 1), "val_l_ymax": val_loss,
                 "val_pick_quality": q, "epoch_s": time.time() - e0}
        extra = ""
        if args.outputs == 3:
            with torch.no_grad():
                point["val_angle_mse"] = float(angle_mse(torch.from_numpy(pv[:, 1:3]), torch.from_numpy(y[va][:, 1:3])))
            extra = f" val angle MSE {point['val_angle_mse']:.4f} rad^2"
        curve.append(point)
        print(f"epoch {epoch + 1}/{args.epochs} ({epoch_loss}) train {total / max(batches, 1):.4f} val L_Ymax {val_loss:.4f} "
              f"val top-1 pick label {q:.3f}{extra} ({time.time() - e0:.0f} s)", flush=True)
    train_s = time.time() - train_start
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
        if not lead:
            dist.destroy_process_group()
            return 0
    model = model.cpu()

    # Baselines on the same validation scenes: the seal scorer's best labelled cell, and the
    # best and mean labels (what an oracle and a random labelled pick would earn).
    seal_q, best, mean = [], [], []
    for i in va:
        g = entries[i]["grasps"]
        if g:
            seal_q.append(max(g, key=lambda r: r["seal_score"])["score"])
            best.append(max(r["score"] for r in g))
            mean.append(float(np.mean([r["score"] for r in g])))
    weights = args.out / "weights.pt"
    torch.save(model.state_dict(), weights)
    report = {
        "arch": args.arch, "width": args.width, "loss": args.loss, "labels": args.labels, "ranks": world,
        "mse_warmup_epochs": args.mse_warmup_epochs,
        "args": {k: str(v) for k, v in vars(args).items()},
        "parameters": sum(p.numel() for p in model.parameters()), "macs": models.macs(model),
        "scenes": len(x), "train_scenes": len(tr), "val_scenes": len(va),
        "dataset_seed_range": manifest["seed_range"], "train_seconds": train_s,
        "hardware": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads",
        "torch": torch.__version__, "curve": curve,
        "val_pick_quality": {"model": curve[-1]["val_pick_quality"], "seal_best_cell": float(np.mean(seal_q)),
                              "oracle": float(np.mean(best)), "random_labelled": float(np.mean(mean))},
    }
    if args.outputs == 3:
        report["val_angle_accuracy"] = angle_accuracy(predict(model, x[va]), [entries[i] for i in va])
        print("angle accuracy on held-out trials:", json.dumps(report["val_angle_accuracy"]), flush=True)
    if args.export:
        exporter.export(model, args.export)
        sample = x[va[: min(8, len(va))]]
        report["onnxruntime_max_abs_diff"] = exporter.onnxruntime_max_diff(model, args.export, sample)
        report["tract_max_abs_diff"] = tract_check(args.dynamo, args.export, model, sample)
        print(f"exported {args.export}: onnxruntime max |diff| {report['onnxruntime_max_abs_diff']:.2e}, "
              f"tract max |diff| {report['tract_max_abs_diff']}")
    (args.out / "metrics.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report["val_pick_quality"]), f"trained in {train_s:.0f} s")
    ok = all(report.get(k) is None or report[k] <= 1e-4 for k in ["onnxruntime_max_abs_diff", "tract_max_abs_diff"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
