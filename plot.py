"""Plot learning curves from run folders' metrics.jsonl to a PNG.

    python plot.py runs/irmirl-hopper-* --out curves.png
    python plot.py runs/a runs/b --metric eval/d4rl_normalized_score --label i-RMIRL --label BC

Needs matplotlib (`pip install -e ".[plot]"`). Runs that share a label are
averaged per step (e.g. seeds); the band is their min-max.
"""

import argparse
import json
import os
import sys
from collections import defaultdict

import numpy as np


def read_curve(run_dir, metric):
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.isfile(path):
        raise SystemExit(f"error: {path} does not exist; give run folders written by the scripts")
    points = {}
    with open(path) as f:
        for line in f:
            row = json.loads(line)
            if metric in row:
                points[row["step"]] = row[metric]  # a resumed run may log a step twice: keep the last
    return sorted(points.items())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run folders (each with metrics.jsonl)")
    p.add_argument("--metric", default="eval/normalized_score", help="metric to plot against step")
    p.add_argument("--label", action="append", default=None, help="one per run; equal labels are averaged")
    p.add_argument("--title", default=None)
    p.add_argument("--out", default="curves.png", help="PNG to write")
    args = p.parse_args(argv)
    if args.label is not None and len(args.label) != len(args.runs):
        raise SystemExit(f"error: {len(args.label)} --label for {len(args.runs)} runs; give one per run or none")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit('error: plotting needs matplotlib: pip install -e ".[plot]"')

    groups = defaultdict(list)
    for i, run in enumerate(args.runs):
        groups[args.label[i] if args.label else os.path.basename(os.path.normpath(run))].append(
            read_curve(run, args.metric)
        )
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for label, curves in groups.items():
        steps = sorted(set.intersection(*[{s for s, _ in c} for c in curves]))
        if not steps:
            raise SystemExit(f"error: no common steps with {args.metric} for {label}")
        values = np.array([[dict(c)[s] for s in steps] for c in curves])
        ax.plot(np.array(steps) / 1000, values.mean(0), label=f"{label} (n={len(curves)})")
        if len(curves) > 1:
            ax.fill_between(np.array(steps) / 1000, values.min(0), values.max(0), alpha=0.2)
    ax.set_xlabel("policy updates (thousands)")
    ax.set_ylabel(args.metric)
    ax.grid(alpha=0.3)
    ax.legend()
    if args.title:
        ax.set_title(args.title)
    fig.tight_layout()
    tmp = args.out + ".tmp.png"
    fig.savefig(tmp)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
