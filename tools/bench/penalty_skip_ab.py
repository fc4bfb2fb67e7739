"""Updates/s of i-RMIRL's training step with the flat hinge's double backward left out (what
irmirl.py does on a CPU) against always backpropagating it, alternating in one process so
that both sides see the same load: the ratio is what this measures, not a speed to quote.

    python tools/bench/penalty_skip_ab.py             # hopper, one thread, 4 rounds x 200 steps
    python tools/bench/penalty_skip_ab.py --rounds 6 --steps 300 --threads 2

The data are random-policy hopper transitions (tests/conftest.py's builder), the model is
untrained, as in `irmirl.py --benchmark`: hopper's hinge (600) is above every gradient norm
then, as in the whole of the results/ runs on hopper."""

import argparse
import os
import statistics
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

import torch  # noqa: E402
from conftest import rollout_d4rl  # noqa: E402

import common  # noqa: E402
import irmirl  # noqa: E402
from tools import datasets  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--steps", type=int, default=200, help="training steps per side per round")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rows", type=int, default=20_000, help="transitions per dataset")
    a = p.parse_args(argv)
    folder = tempfile.mkdtemp(prefix="penalty-skip-ab-")
    paths = {}
    for name, seed in (("suboptimal", 0), ("expert", 1)):
        paths[name] = os.path.join(folder, f"{name}.hdf5")
        datasets.write_d4rl_hdf5(paths[name], rollout_d4rl("hopper", a.rows, seed, 1000))
    args = irmirl.parse_args(
        ["--env", "hopper", "--dataset", paths["suboptimal"], "--expert-dataset", paths["expert"],
         "--threads", str(a.threads), "--benchmark", str(a.steps), "--no-progress",
         "--allow-terminated-demos"]
    )  # fmt: skip
    run = irmirl.setup(args)
    means, step = common.RunningMeans(0), 0
    skip = common.penalty_is_backpropagated

    def updates_per_second(n):
        nonlocal step
        start = time.perf_counter()
        for _ in range(n):
            step += 1
            irmirl.train_step(run, args, step, means)
        means.flush(step)
        return n / (time.perf_counter() - start)

    updates_per_second(min(50, a.steps))  # warm-up: first rollout, allocator, thread pool
    sides = {"always backpropagated": lambda *_: True, "left out while flat": skip}
    speeds = {name: [] for name in sides}
    try:
        for i in range(a.rounds):
            for name, decide in sides.items():
                common.penalty_is_backpropagated = decide
                speeds[name].append(updates_per_second(a.steps))
            print(f"round {i + 1}: " + ", ".join(f"{n} {v[-1]:.1f}" for n, v in speeds.items()))
    finally:
        common.penalty_is_backpropagated = skip
    ratios = [s / k for s, k in zip(*reversed(speeds.values()))]
    print(
        f"updates/s, {a.threads} thread(s), {torch.get_num_threads()} torch threads: "
        + "; ".join(f"{n} {', '.join(f'{x:.1f}' for x in v)}" for n, v in speeds.items())
        + f"; ratio per round {', '.join(f'{r:.2f}' for r in ratios)}, "
        f"median {statistics.median(ratios):.2f}"
    )
    return speeds


if __name__ == "__main__":
    main()
