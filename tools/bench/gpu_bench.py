"""Updates/s of every script's training loop (--benchmark) on small hopper data, each at its
defaults and i-RMIRL also under --compile, with CUDA's sync debugging on: what
`tools/bench/gpu_check.sh` prints on a GPU machine (and, with --device cpu, what its test runs
here).

    python tools/bench/gpu_bench.py                          # cuda; ~3 min with the compiles
    python tools/bench/gpu_bench.py --device cpu --steps 3 --compile-modes default  # CPU fallback

The data are random-policy hopper transitions (tests/conftest.py's builder): throughput does not
depend on what the data show, and building the D4RL-sized sets would take the GPU check's time."""

import argparse
import importlib
import json
import os
import sys
import tempfile
import time
import warnings

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

import torch  # noqa: E402
from conftest import rollout_d4rl  # noqa: E402

from tools import datasets  # noqa: E402

SCRIPTS = ("irmirl", "rmirl", "recoil", "ibc", "bc")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    p.add_argument(
        "--steps",
        type=int,
        default=500,
        help="benchmark steps per run (after the scripts' warm-up)",
    )
    p.add_argument("--scripts", default=",".join(SCRIPTS))
    p.add_argument(
        "--compile-modes",
        default="default,reduce-overhead",
        help="i-RMIRL's --compile modes to time besides off (comma-separated; empty = none)",
    )
    p.add_argument("--out", default=None, help="also write the table as JSON here")
    args = p.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("no CUDA device here; run with --device cpu for the CPU fallback")
    return args


def small_hopper_data(folder):
    """Two D4RL-layout files: 10+ full 12-step 'expert' trajectories and 'suboptimal' rows."""
    paths = {}
    for name, steps, seed in (("expert", 1500, 0), ("suboptimal", 5000, 100)):
        paths[name] = os.path.join(folder, f"hopper-{name}.hdf5")
        datasets.write_d4rl_hdf5(
            paths[name], rollout_d4rl("hopper", steps, seed, max_episode_steps=12)
        )
    return paths


def run(script, files, folder, args, *extra):
    module = importlib.import_module(script)
    argv = ["--env", "hopper", "--dataset", files["suboptimal"],
            "--expert-dataset", files["expert"], "--num-expert-trajs", "10",
            "--device", args.device, "--threads", "1", "--no-progress",
            "--data-dir", folder, "--benchmark", str(args.steps), *extra]  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        start = time.perf_counter()
        result = module.main(module.parse_args(argv))
        seconds = time.perf_counter() - start
    syncs = sum("synchroniz" in str(w.message) for w in caught)
    ups = round(result["charts/updates_per_second"], 1)
    return {"script": script, "flags": " ".join(extra), "updates_per_second": ups,
            "host_syncs_warned": syncs, "wall_s": round(seconds, 1)}  # fmt: skip


def main(argv=None):
    args = parse_args(argv)
    if args.device == "cuda":
        print(f"torch {torch.__version__}, {torch.cuda.get_device_name()}", flush=True)
        # every host sync inside the loop warns once per call site
        torch.cuda.set_sync_debug_mode("warn")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        files = small_hopper_data(folder)
        for script in args.scripts.split(","):
            rows.append(run(script, files, folder, args))
            print(rows[-1], flush=True)
        for mode in filter(None, args.compile_modes.split(",")):
            rows.append(run("irmirl", files, folder, args, "--compile", mode))
            print(rows[-1], flush=True)
    print("\n| script | flags | updates/s | host syncs warned | wall s |\n|---|---|---:|---:|---:|")
    for r in rows:
        cells = (
            r["script"],
            r["flags"] or "defaults",
            r["updates_per_second"],
            r["host_syncs_warned"],
            r["wall_s"],
        )
        print("| " + " | ".join(map(str, cells)) + " |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
