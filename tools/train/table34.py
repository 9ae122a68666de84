"""Reproduce the thesis' Table 3.4 end to end: label a dataset, train the three DYNAMO-GRASP
recipes, evaluate them beside the two baselines on held-out scenes, and say whether the
thesis' order holds.

    python tools/train/table34.py --scenes 2000 --epochs 20 --out runs/table34
    python tools/train/table34.py --scenes 6000 --epochs 200 --batch 128 --lr 5e-4 \\
        --device cuda --parallel 3 --out runs/table34-gpu          # one GPU, three runs on it

    python tools/train/table34.py --data data/train2000 --models runs/t34-orig/models \\
        --eval-set cluster.seal_filter_min=0.1 --out runs/t34-orig-filter   # models as they are

Steps, each skipped when its output is already there (a rerun after a crash resumes):
1. `dynamo sim gen --scenes N --seed 1000000` into OUT/data (or `--data DIR`, an existing
   dataset);
2. `train.py` three times on it, as models/README.md trains the shipped models: Dyn(Full)
   (`--loss lymax --all-weight 0`, labels with p_move), Dyn w/ MSR (`--loss mse`), Dyn w/o PEN
   (`--loss mse --labels no-penalty`), `--parallel` of them at once (on one GPU they share
   it; on the CPU give each `--threads`), exported to OUT/models/METHOD.onnx;
   `--label-rule original` trains all three on the original's preprocessing instead (a
   timed-out push labelled like a success: `--labels original`, w/o PEN `original-no-penalty`),
   an experiment on where the thesis' ablation gaps come from, not a shipped recipe;
   `--models DIR` skips training and evaluates DIR/METHOD.onnx as they are;
3. `dynamo eval --methods model,model-msr,model-no-penalty,seal,centroid` with the three
   files (`--model-file`) on every `--eval SEED:SCENES` set (default: the docs' three sets),
   into OUT/eval-SEED, with every `--eval-set KEY=VALUE` passed on as `--set` (e.g. the
   thesis' execution-time DexNet filter, `cluster.seal_filter_min=0.1`);
4. OUT/table34.md (and the same on stdout): the success rates beside the thesis', the paired
   differences of neighbours in the thesis' order (mean over scenes and 95 % CI, from
   eval-scenes.csv), per set whether the order holds, and how much a set's order says: the
   chance that a set of each evaluated size shows the thesis' order if the methods' true
   rates were the thesis' and if they were the measured ones (`order_power.py`, from the
   pooled scenes' covariance).

Exit status: 0 when every step ran (whatever the order), 1 when a step failed.
"""

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import order_power  # noqa: E402
from order_power import THESIS  # noqa: E402  (the thesis' Table 3.4, in its order)

LEARNED = {
    "model": ["--loss", "lymax", "--all-weight", "0", "--labels", "penalty"],
    "model-msr": ["--loss", "mse", "--labels", "penalty"],
    "model-no-penalty": ["--loss", "mse", "--labels", "no-penalty"],
}
# `--label-rule original`: each recipe's `--labels` replaced by the original's preprocessing.
ORIGINAL_LABELS = {"penalty": "original", "no-penalty": "original-no-penalty"}
LABEL_RULES = {"thesis": "the thesis' labels", "original": "the original's labels"}
TRAIN_SEED = 1_000_000
DEFAULT_EVAL = ["9000000:260", "9100000:260", "9200000:2000"]


def eval_set(text: str) -> tuple[int, int]:
    seed, _, scenes = text.partition(":")
    try:
        s, n = int(seed), int(scenes)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--eval {text!r}: expected SEED:SCENES, e.g. 9000000:260")
    if n < 2:
        raise argparse.ArgumentTypeError(f"--eval {text!r}: at least 2 scenes (a paired CI needs them)")
    return s, n


def run(cmd: list[str], log: Path) -> None:
    """Run `cmd` with its output in `log`; raise with the log's tail when it fails."""
    print("+", " ".join(cmd), flush=True)
    with log.open("w") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        tail = log.read_text().splitlines()[-15:]
        raise RuntimeError(f"exit {rc}: {' '.join(cmd)}\n" + "\n".join(tail))


def recipe(method: str, label_rule: str) -> list[str]:
    """train.py's recipe flags for a learned method under the thesis' or the original's labels."""
    flags = list(LEARNED[method])
    if label_rule == "original":
        i = flags.index("--labels") + 1
        flags[i] = ORIGINAL_LABELS[flags[i]]
    return flags


def train_all(args, data: Path, models_dir: Path) -> None:
    """Train the recipes whose ONNX file is missing, `--parallel` at a time."""
    train_py = Path(__file__).resolve().parent / "train.py"
    todo = [m for m in LEARNED if not (models_dir / f"{m}.onnx").exists()]
    running: list[tuple[str, subprocess.Popen, Path, object]] = []
    failed = []
    while todo or running:
        while todo and len(running) < args.parallel:
            m = todo.pop(0)
            out = args.out / "runs" / m
            out.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, str(train_py), "--data", str(data), "--arch", args.arch,
                   "--width", str(args.width), "--epochs", str(args.epochs), "--batch", str(args.batch),
                   "--lr", str(args.lr), "--step", str(args.step), "--gamma", str(args.gamma),
                   "--device", args.device, "--threads", str(args.threads), "--seed", str(args.seed),
                   "--dynamo", str(args.dynamo), "--out", str(out),
                   "--export", str(models_dir / f"{m}.onnx"), *recipe(m, args.label_rule)]
            log = out / "train.log"
            print("+", " ".join(cmd), flush=True)
            f = log.open("w")
            running.append((m, subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT), log, f))
        time.sleep(1)
        for entry in list(running):
            m, p, log, f = entry
            if p.poll() is None:
                continue
            f.close()
            running.remove(entry)
            if p.returncode != 0:
                (models_dir / f"{m}.onnx").unlink(missing_ok=True)
                failed.append(f"{m}: exit {p.returncode}, {log}:\n" + "\n".join(log.read_text().splitlines()[-15:]))
            else:
                print(f"trained {m}: {log.read_text().splitlines()[-1]}", flush=True)
    if failed:
        raise RuntimeError("training failed:\n" + "\n".join(failed))


def scene_rates(rows: list[list[float]]) -> dict[str, list[float]]:
    """Per method, each scene's success rate, from `order_power.read_scenes`' rows."""
    return {m: [r[j] for r in rows] for j, m in enumerate(order_power.METHODS)}


def paired(a: list[float], b: list[float]) -> tuple[float, float]:
    """Mean of a - b and the half-width of its 95 % CI, in points (as `dynamo eval`)."""
    d = [x - y for x, y in zip(a, b)]
    n = len(d)
    mean = sum(d) / n
    var = sum((x - mean) ** 2 for x in d) / (n - 1)
    return 100 * mean, 100 * 1.96 * math.sqrt(var / n)


def report(args, sets: list[tuple[int, int]]) -> str:
    rows = {s: order_power.read_scenes(args.out / f"eval-{s}" / "eval-scenes.csv", args.grasps) for s, _ in sets}
    rates = {s: scene_rates(rows[s]) for s, _ in sets}
    head = " | ".join(f"seeds {s}.. ({n})" for s, n in sets)
    if args.models is None:
        trained = (f"{args.scenes_label}, {args.epochs} epochs ({args.arch} width {args.width}, "
                   f"batch {args.batch}, lr {args.lr}, StepLR {args.step}/{args.gamma}, {args.device}, "
                   f"training seed {args.seed}, {LABEL_RULES[args.label_rule]})")
    else:
        trained = f"the models in {args.models}, held out from {args.scenes_label}"
    settings = "".join(f", `--set {kv}`" for kv in args.eval_set)
    lines = [
        f"Table 3.4 reproduced: {trained}; {args.grasps} grasps per scene and method{settings}.",
        "",
        f"| method | thesis | {head} |",
        "|---|---:|" + "---:|" * len(sets),
    ]
    for m, name, thesis in THESIS:
        cells = " | ".join(f"{100 * sum(rates[s][m]) / len(rates[s][m]):.2f} %" for s, _ in sets)
        lines.append(f"| {name} (`{m}`) | {thesis:.2f} % | {cells} |")
    lines += ["", "Paired differences of neighbours in the thesis' order (points, 95 % CI):", "",
              f"| pair | thesis | {head} |", "|---|---:|" + "---:|" * len(sets)]
    holds = {s: True for s, _ in sets}
    for (a, an, at), (b, bn, bt) in zip(THESIS, THESIS[1:]):
        cells = []
        for s, _ in sets:
            d, h = paired(rates[s][a], rates[s][b])
            holds[s] &= d > 0
            cells.append(f"{d:+.2f} ± {h:.2f}{' *' if abs(d) > h else ''}")
        lines.append(f"| {an} - {bn} | {at - bt:+.2f} | {' | '.join(cells)} |")
    lines += ["", "`*`: the interval excludes 0.", "", "The thesis' order " + "; ".join(
        f"on seeds {s}..: {'holds' if holds[s] else 'does not hold'}" for s, _ in sets) + "."]
    # How much one set's order says: its chance under the thesis' rates and under ours.
    pooled = [r for s, _ in sets for r in rows[s]]
    sizes = sorted({n for _, n in sets})
    lines += ["", order_power.markdown(order_power.analyse(pooled, sizes, draws=100_000, seed=0)).rstrip("\n")]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--data", type=Path, help="an existing `dynamo sim gen` dataset (default: generate OUT/data)")
    ap.add_argument("--scenes", type=int, default=2000, help="scenes to generate (seeds 1000000..)")
    ap.add_argument("--sim-jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--eval", type=eval_set, action="append", help="SEED:SCENES, repeatable "
                    f"(default: {', '.join(DEFAULT_EVAL)})")
    ap.add_argument("--grasps", type=int, default=5)
    ap.add_argument("--dynamo", type=Path, default=Path("target/release/dynamo"))
    # Training: models/README.md's recipe by default.
    ap.add_argument("--arch", default="fast-s2d")
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--step", type=int, default=4, help="StepLR period, epochs")
    ap.add_argument("--gamma", type=float, default=0.7)
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--label-rule", default="thesis", choices=list(LABEL_RULES),
                    help="original: label a timed-out push like a success, as the original's preprocessing")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per training run")
    ap.add_argument("--parallel", type=int, default=1, help="training runs at once")
    ap.add_argument("--models", type=Path, help="evaluate DIR/METHOD.onnx as they are (no training)")
    ap.add_argument("--eval-set", action="append", default=[], metavar="KEY=VALUE",
                    help="passed to every `dynamo eval` as --set, repeatable")
    args = ap.parse_args()
    sets = args.eval or [eval_set(s) for s in DEFAULT_EVAL]
    if not args.dynamo.exists():
        ap.error(f"--dynamo {args.dynamo}: no such binary (cargo build --release -p dynamo)")
    if args.parallel < 1:
        ap.error(f"--parallel {args.parallel}: at least 1")
    for kv in args.eval_set:
        if "=" not in kv:
            ap.error(f"--eval-set {kv!r}: expected KEY=VALUE, e.g. cluster.seal_filter_min=0.1")
    if args.models is not None:
        missing = [m for m in LEARNED if not (args.models / f"{m}.onnx").is_file()]
        if missing:
            ap.error(f"--models {args.models}: no {', '.join(f'{m}.onnx' for m in missing)}")
    args.out.mkdir(parents=True, exist_ok=True)
    logs = args.out / "logs"
    logs.mkdir(exist_ok=True)
    t0 = time.time()
    try:
        data = args.data
        if data is None:
            data = args.out / "data"
            if not (data / "manifest.json").exists():
                run([str(args.dynamo), "sim", "gen", "--scenes", str(args.scenes), "--seed", str(TRAIN_SEED),
                     "--jobs", str(args.sim_jobs), "--quiet", "--out", str(data)], logs / "sim-gen.log")
        lo, hi = json.loads((data / "manifest.json").read_text())["seed_range"]
        args.scenes_label = f"{hi - lo} training scenes (seeds {lo}..{hi}, {data})"
        if args.models is None:
            models_dir = args.out / "models"
            models_dir.mkdir(exist_ok=True)
            train_all(args, data, models_dir)
        else:
            models_dir = args.models
        files = [a for m in LEARNED for a in ("--model-file", f"{m}={models_dir / f'{m}.onnx'}")]
        for seed, n in sets:
            out = args.out / f"eval-{seed}"
            if (out / "eval-scenes.csv").exists():
                continue
            run([str(args.dynamo), "eval", "--scenes", str(n), "--grasps", str(args.grasps), "--seed", str(seed),
                 "--methods", ",".join(m for m, _, _ in THESIS), *files, "--train-dataset", str(data),
                 *[a for kv in args.eval_set for a in ("--set", kv)],
                 "--jobs", str(args.sim_jobs), "--quiet", "--out", str(out)], logs / f"eval-{seed}.log")
        text = report(args, sets)
    except (RuntimeError, OSError, KeyError, ValueError) as e:
        print(f"table34: {e}", file=sys.stderr)
        return 1
    (args.out / "table34.md").write_text(text)
    print(text, end="")
    print(f"wrote {args.out / 'table34.md'} in {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
