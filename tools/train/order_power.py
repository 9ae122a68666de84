"""How often one evaluation set shows the thesis' Table 3.4 order, if the methods' true rates
were given: the chance that the order of a 260-scene table is what the methods are, and not
what that set's scenes happened to be.

    python tools/train/order_power.py docs/results/eval-9000000/eval-scenes.csv \\
        docs/results/eval-9100000/eval-scenes.csv docs/results/eval-9200000-2000/eval-scenes.csv

A set's order holds when each method in the thesis' order picks strictly more than the next
(table34.py's test: Full > MSR > w/o PEN > seal > centroid). The set's five rates are the
means of its scenes' per-scene success rates. Over n scenes drawn from the same population
they are close to normal, with the scenes' 5x5 covariance divided by n (the methods run on
the same scenes, so their results are correlated: a hard scene is hard for all). This script
takes that covariance from the measured scenes (pooled over every file given), puts the
true rates at

- the thesis' Table 3.4 rates (a study whose methods differ exactly as the thesis says), and
- the measured rates pooled over the files (a study whose methods are what ours are),

and draws the four neighbour differences of an n-scene set `--draws` times. It prints the
probability that the order holds on one set and on two disjoint sets (independent sets: the
square), and each pair's own probability (normal, no sampling). `--bootstrap SETS` checks
the normal approximation by resampling sets from the measured scenes themselves, shifted to
each hypothesis' rates. Stdlib only: table34.py imports it for its report, and it runs
without the training environment.
"""

import argparse
import csv
import json
import math
import random
import sys
from pathlib import Path

# The thesis' Table 3.4, in its order (percent).
THESIS = [
    ("model", "Dyn(Full)", 88.05),
    ("model-msr", "Dyn w/ MSR", 86.75),
    ("model-no-penalty", "Dyn w/o PEN", 82.93),
    ("seal", "DexNet (seal stand-in)", 81.12),
    ("centroid", "Centroid", 78.78),
]
METHODS = [m for m, _, _ in THESIS]


def read_scenes(path: Path, grasps: int) -> list[list[float]]:
    """Each scene's success rate per method (METHODS' order) from a `dynamo eval`
    eval-scenes.csv."""
    with path.open() as f:
        reader = csv.DictReader(f)
        missing = [f"{m}_successes" for m in METHODS if f"{m}_successes" not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: no column {', '.join(missing)} (run dynamo eval with all five methods)")
        rows = []
        for line, r in enumerate(reader, start=2):
            row = []
            for m in METHODS:
                k = int(r[f"{m}_successes"])
                if not 0 <= k <= grasps:
                    raise ValueError(f"{path}:{line}: {m}_successes {k} outside 0..{grasps} (--grasps {grasps})")
                row.append(k / grasps)
            rows.append(row)
    return rows


def mean_and_covariance(rows: list[list[float]]) -> tuple[list[float], list[list[float]]]:
    """Column means and the sample covariance (n - 1) of the per-scene rates."""
    n = len(rows)
    if n < 2:
        raise ValueError(f"{n} scene(s): a covariance needs at least 2")
    k = len(rows[0])
    mean = [sum(r[j] for r in rows) / n for j in range(k)]
    cov = [[sum((r[a] - mean[a]) * (r[b] - mean[b]) for r in rows) / (n - 1) for b in range(k)] for a in range(k)]
    return mean, cov


def neighbour_differences(mean: list[float], cov: list[list[float]]) -> tuple[list[float], list[list[float]]]:
    """Mean and covariance of the per-scene differences of neighbours in the thesis' order
    (method i minus method i + 1): D mean and D cov D^T."""
    k = len(mean) - 1
    d_mean = [mean[i] - mean[i + 1] for i in range(k)]
    d_cov = [[cov[i][j] - cov[i][j + 1] - cov[i + 1][j] + cov[i + 1][j + 1] for j in range(k)] for i in range(k)]
    return d_mean, d_cov


def cholesky(a: list[list[float]]) -> list[list[float]]:
    """Lower-triangular L with L L^T = a, for a symmetric positive semi-definite matrix: a
    pivot that rounding drives to or below zero (two methods with identical results) gives
    a zero column instead of failing."""
    k = len(a)
    low = [[0.0] * k for _ in range(k)]
    for i in range(k):
        for j in range(i + 1):
            s = a[i][j] - sum(low[i][t] * low[j][t] for t in range(j))
            if i == j:
                low[i][i] = math.sqrt(s) if s > 1e-15 else 0.0
            else:
                low[i][j] = s / low[j][j] if low[j][j] > 0 else 0.0
    return low


def order_probability(d_mean: list[float], d_cov: list[list[float]], scenes: int, draws: int, seed: int) -> float:
    """The chance that every neighbour difference of an n-scene set's means is > 0, by
    drawing the differences from the normal N(d_mean, d_cov / scenes)."""
    low = cholesky([[c / scenes for c in row] for row in d_cov])
    rng = random.Random(seed)
    k = len(d_mean)
    held = 0
    for _ in range(draws):
        z = [rng.gauss(0.0, 1.0) for _ in range(k)]
        if all(d_mean[i] + sum(low[i][t] * z[t] for t in range(i + 1)) > 0 for i in range(k)):
            held += 1
    return held / draws


def pair_probability(d: float, var: float, scenes: int) -> float:
    """The chance that one difference of an n-scene set's means is > 0 (normal)."""
    sd = math.sqrt(max(var, 0.0) / scenes)
    if sd == 0.0:
        return 1.0 if d > 0 else 0.0
    return 0.5 * (1.0 + math.erf(d / (sd * math.sqrt(2.0))))


def bootstrap_order_probability(rows: list[list[float]], shift: list[float], scenes: int,
                                draws: int, seed: int) -> float:
    """The same chance without the normal approximation: sets of `scenes` scenes drawn with
    replacement from the measured ones, each method's mean moved by `shift` (to the
    hypothesis' rates)."""
    rng = random.Random(seed)
    k = len(shift)
    held = 0
    for _ in range(draws):
        sums = [0.0] * k
        for _ in range(scenes):
            r = rows[rng.randrange(len(rows))]
            for j in range(k):
                sums[j] += r[j]
        m = [sums[j] / scenes + shift[j] for j in range(k)]
        held += all(m[j] > m[j + 1] for j in range(k - 1))
    return held / draws


def analyse(rows: list[list[float]], scene_counts: list[int], draws: int, seed: int,
            bootstrap: int = 0) -> dict:
    """For each true-rate hypothesis and set size: the order's probability on one set and on
    two disjoint sets, and each neighbour pair's; with `bootstrap` > 0 also the one-set
    chance from that many resampled sets."""
    measured, cov = mean_and_covariance(rows)
    hypotheses = {"thesis": [t / 100 for _, _, t in THESIS], "measured": measured}
    out = {"scenes_measured": len(rows), "draws": draws, "bootstrap_draws": bootstrap,
           "methods": METHODS, "measured_rates": measured, "hypotheses": {}}
    for name, mean in hypotheses.items():
        d_mean, d_cov = neighbour_differences(mean, cov)
        shift = [a - b for a, b in zip(mean, measured)]
        per_size = {}
        for n in scene_counts:
            one = order_probability(d_mean, d_cov, n, draws, seed)
            per_size[str(n)] = {
                "one_set": one,
                "two_disjoint_sets": one * one,
                "pairs": [pair_probability(d_mean[i], d_cov[i][i], n) for i in range(len(d_mean))],
            }
            if bootstrap > 0:
                per_size[str(n)]["one_set_bootstrap"] = bootstrap_order_probability(rows, shift, n, bootstrap, seed)
        out["hypotheses"][name] = {"rates": mean, "differences": d_mean, "sets": per_size}
    return out


def markdown(result: dict) -> str:
    """The analysis as the tables table34.md and the docs carry."""
    sizes = list(result["hypotheses"]["thesis"]["sets"])
    head = " | ".join(f"one set of {n} | two disjoint sets of {n}" for n in sizes)
    lines = [
        f"Chance that an evaluation set shows the thesis' order (per-scene covariance of the "
        f"{result['scenes_measured']} measured scenes, {result['draws']} normal draws per cell):",
        "",
        f"| true rates | {head} |",
        "|---|" + "---:|---:|" * len(sizes),
    ]
    labels = {"thesis": "the thesis' (Table 3.4)", "measured": "the measured (pooled)"}
    for name, h in result["hypotheses"].items():
        cells = " | ".join(f"{h['sets'][n]['one_set']:.2f} | {h['sets'][n]['two_disjoint_sets']:.2f}" for n in sizes)
        lines.append(f"| {labels[name]} | {cells} |")
    if result["bootstrap_draws"]:
        lines += ["", f"One set's chance from {result['bootstrap_draws']} sets resampled from the measured scenes "
                  "(no normal approximation): " + "; ".join(
                      f"{labels[name]} rates, {n} scenes: {h['sets'][n]['one_set_bootstrap']:.3f}"
                      for name, h in result["hypotheses"].items() for n in sizes) + "."]
    lines += ["", "Each neighbour pair's own chance of coming out in the thesis' order:", "",
              "| pair | " + " | ".join(f"thesis' rates, {n} | measured, {n}" for n in sizes) + " |",
              "|---|" + "---:|---:|" * len(sizes)]
    for i, ((_, an, _), (_, bn, _)) in enumerate(zip(THESIS, THESIS[1:])):
        cells = " | ".join(f"{result['hypotheses']['thesis']['sets'][n]['pairs'][i]:.2f} | "
                           f"{result['hypotheses']['measured']['sets'][n]['pairs'][i]:.2f}" for n in sizes)
        lines.append(f"| {an} > {bn} | {cells} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes_csv", type=Path, nargs="+", help="dynamo eval's eval-scenes.csv, with all five methods")
    ap.add_argument("--grasps", type=int, default=5, help="grasps per scene and method (dynamo eval --grasps)")
    ap.add_argument("--set-scenes", type=int, action="append", help="set size to assess, repeatable (default 260, 2000)")
    ap.add_argument("--draws", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bootstrap", type=int, default=0, metavar="SETS",
                    help="also resample this many sets of scenes (no normal approximation; slow: ~1 min per 10 000 sets of 260)")
    ap.add_argument("--json", action="store_true", help="print the numbers as JSON instead of markdown")
    args = ap.parse_args()
    if args.grasps < 1:
        ap.error(f"--grasps {args.grasps}: at least 1")
    if args.draws < 1:
        ap.error(f"--draws {args.draws}: at least 1")
    if args.bootstrap < 0:
        ap.error(f"--bootstrap {args.bootstrap}: 0 (off) or more")
    sizes = args.set_scenes or [260, 2000]
    if any(n < 1 for n in sizes):
        ap.error(f"--set-scenes {min(sizes)}: at least 1")
    try:
        rows = [r for p in args.scenes_csv for r in read_scenes(p, args.grasps)]
        result = analyse(rows, sizes, args.draws, args.seed, args.bootstrap)
    except (OSError, ValueError, KeyError) as e:
        print(f"order_power: {e}", file=sys.stderr)
        return 1
    print(json.dumps(result, indent=1) if args.json else markdown(result), end="" if not args.json else "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
