"""irmirl.py against the authors' release (ran-weii/cleanil), timed side by side.

Both programs train i-RMIRL on the same hopper data for the same number of steps, one after
the other on the same machine, alternating (ours, release, ours, release, ...) so that a
machine that slows down or speeds up during the sitting affects both alike. Ours runs twice
per round: once with the release's work per step (`RELEASE_WORK` below: the flags that make
our loop do what the release's does) and once at our defaults. The table it prints is the
only kind of ratio the README states: two programs, one sitting, one machine.

The release is not a dependency of this project. Install it in a virtual environment of its
own (it pins torch 2.6 and torchrl 0.7.1; it also runs on torch 2.13 with torchrl 0.15 and
tensordict 0.15, which is how this script was checked):

    python -m venv /tmp/release-venv
    /tmp/release-venv/bin/pip install torch tensordict torchrl optree tqdm h5py pyyaml
    git clone https://github.com/ran-weii/cleanil /tmp/cleanil
    /tmp/release-venv/bin/pip install --no-deps -e /tmp/cleanil

then, from this checkout with its own environment active:

    python tools/bench/release_side_by_side.py --release-python /tmp/release-venv/bin/python \
        --threads 1,2 --rounds 2 --steps 1000

Each timed program runs --steps iterations of its own training loop after a warm-up that
compiles what the release compiles (its critic and actor updates and the dynamics' forward
are `torch.compile`d as released) and runs every periodic phase once: the release's
`Trainer.train()` loop itself (model rollouts every 250 steps, the adversarial model update
every 1000, no evaluation episodes), our `irmirl.py --benchmark` (the same phases at the same
periods). Neither writes anything but the release's model.p in a temporary folder.

The release side (`--worker`) runs under the release's interpreter and imports only the
release, torch, tensordict, torchrl, numpy and h5py: not this project.
"""

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))  # the repository

# Our flags for the release's work per step (docs/irmirl.md, "release flags"): TD terms on their
# own minibatch, the BC term of the actor loss, zero-initialised critic heads, 100 adversarial
# model steps a phase with the entropy term in V(s'), and the release's expert-ratio rule.
RELEASE_WORK = (
    "--separate-td-batch --bc-weight 1 --zero-init-critic --adv-steps 100 --adv-entropy "
    "--expert-ratio-mode release"
).split()

OURS_LINE = re.compile(r"irmirl benchmark \S+: ([0-9.]+) updates/s")
RELEASE_LINE = re.compile(r"release benchmark: ([0-9.]+) updates/s")


# ---------------------------------------------------------------- the release's side
def release_worker(args):
    """Build the release's i-RMIRL Trainer with its hopper config on our hopper hdf5 files and
    time Trainer.train() for args.steps steps. Mirrors the release's train_rmirl_implicit.py
    (data, normalisation, networks, buffers) with an untrained dynamics model in place of its
    pretrained one: throughput does not depend on what the model has learnt."""
    import types

    import h5py
    import numpy as np
    import torch

    try:
        from cleanil.dynamics.ensemble_dynamics import (
            EnsembleConfig,
            EnsembleDynamics,
            remove_non_topk_members,
        )
        from cleanil.envs.termination import get_termination_fn
        from cleanil.il import rmirl_implicit
        from cleanil.rl.actor import make_tanh_normal_actor
        from cleanil.rl.critic import DoubleQNetwork
        from tensordict import TensorDict
        from torchrl.data import LazyTensorStorage, ReplayBuffer
    except ImportError as e:
        print(f"error: the release is not importable here ({e}); see this file's docstring")
        sys.exit(2)

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    np.random.seed(0)

    def read(path):
        with h5py.File(path, "r") as f:
            return {k: f[k][:] for k in f if isinstance(f[k], h5py.Dataset)}

    def as_tensordict(d, rows):
        f32 = lambda k: torch.as_tensor(d[k][rows], dtype=torch.float32)  # noqa: E731
        flag = lambda k: torch.as_tensor(d[k][rows], dtype=torch.bool).unsqueeze(-1)  # noqa: E731
        done = flag("terminals") | flag("timeouts")
        n = len(rows)
        zeros = torch.zeros(n, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": f32("observations"),
                "action": f32("actions"),
                "terminated": zeros,
                "truncated": zeros,
                "done": zeros,
                "next": {
                    "observation": f32("next_observations"),
                    "reward": f32("rewards").unsqueeze(-1),
                    "terminated": flag("terminals"),
                    "truncated": flag("timeouts"),
                    "done": done,
                },
            },
            batch_size=n,
        )

    expert, transitions = read(args.expert_dataset), read(args.dataset)
    # 10 full-length expert trajectories, as the release's loader keeps (no terminated ones)
    ends = np.flatnonzero(expert["terminals"] | expert["timeouts"]) + 1
    starts = np.concatenate([[0], ends[:-1]])
    full = [(s, e) for s, e in zip(starts, ends) if not expert["terminals"][e - 1]][:10]
    expert_data = as_tensordict(expert, np.concatenate([np.arange(s, e) for s, e in full]))
    order = torch.randperm(len(expert_data))  # the release's train_test_split(0.9), max 1000
    eval_size = min(round(len(expert_data) * 0.1), 1000)
    expert_data, eval_data = expert_data[order[eval_size:]], expert_data[order[:eval_size]]
    data = torch.cat(
        [expert_data, as_tensordict(transitions, np.arange(len(transitions["actions"])))]
    )

    obs_all = data["observation"]
    obs_mean, obs_std = obs_all.mean(0), obs_all.std(0) + 1e-3
    for td in (data, expert_data, eval_data):
        td["observation"] = (td["observation"] - obs_mean) / obs_std
        td["next", "observation"] = (td["next", "observation"] - obs_mean) / obs_std

    config = rmirl_implicit.RMIRLImplicitConfig(
        expert_dataset="hopper-expert-v2",
        transition_dataset="hopper-medium-replay-v2",
        hidden_dims=[256, 256, 256],  # the release's hopper config (its dataclass default: 2)
        buffer_size=1_000_000,
        epochs=1,
        num_eval_eps=0,  # no evaluation episodes: training throughput only
        save_path=tempfile.mkdtemp(prefix="release-bench-"),
    )
    dynamics_config = EnsembleConfig()  # the release's hopper dynamics config is its defaults
    obs_dim, act_dim = obs_all.shape[-1], data["action"].shape[-1]
    low, high = -torch.ones(act_dim), torch.ones(act_dim)
    actor = make_tanh_normal_actor(obs_dim, act_dim, config.hidden_dims, "silu", low, high)
    critic = DoubleQNetwork(obs_dim, act_dim, config.hidden_dims, "silu")
    dynamics = EnsembleDynamics(obs_dim, act_dim, obs_dim, dynamics_config)
    # a pretrained model keeps its 5 elites of 7 (topk_dist > 0 for the elites only)
    dynamics.topk_dist.data = torch.tensor([0.2] * 5 + [0.0] * 2)
    dynamics = remove_non_topk_members(dynamics, dynamics_config)

    def buffer(td=None, size=None):
        b = ReplayBuffer(storage=LazyTensorStorage(size or len(td)))
        if td is not None:
            b.extend(td)
        return b

    steps_per_sample = config.steps_per_epoch // config.sample_model_every
    model_steps = int(config.rollout_batch_size * config.rollout_max_steps * steps_per_sample * 5)
    # the stand-in for the release's eval env: the Trainer reads its action shape and, with
    # num_eval_eps 0, closes it at the end
    env = types.SimpleNamespace(action_spec=types.SimpleNamespace(shape=(act_dim,)), is_closed=True)
    trainer = rmirl_implicit.Trainer(
        config,
        actor,
        critic,
        dynamics,
        buffer(expert_data),
        buffer(data),
        buffer(eval_data),
        env,
        buffer(size=min(config.buffer_size, model_steps)),
        get_termination_fn("Hopper-v4", obs_mean, obs_std),
        None,
        "cpu",
    )
    # warm-up: compiles the critic and actor updates and the dynamics' forward, fills the
    # model buffer, and runs one adversarial model phase (its first call compiles too)
    config.steps_per_epoch = 50
    trainer.train()
    trainer.train_dynamics_epoch(0)
    config.steps_per_epoch = args.steps
    start = time.perf_counter()
    trainer.train()
    seconds = time.perf_counter() - start
    print(
        f"release benchmark: {args.steps / seconds:.1f} updates/s over {args.steps} steps "
        f"({args.threads} threads)"
    )


# ---------------------------------------------------------------- the driver
def run(cmd, pattern, what):
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    found = pattern.findall(out.stdout)
    if out.returncode != 0 or not found:
        tail = (out.stdout + out.stderr).strip().splitlines()[-3:]
        sys.exit(f"error: {what} failed (exit {out.returncode}): {' | '.join(tail)}")
    return float(found[-1])


def main(args):
    sys.path.insert(0, ROOT)
    import common

    try:
        check = subprocess.run(
            [args.release_python, "-c", "import cleanil.il.rmirl_implicit, h5py"],
            capture_output=True,
            text=True,
        )
        returncode, stderr = check.returncode, check.stderr
    except OSError as e:  # no such interpreter
        returncode, stderr = 1, e.strerror
    if returncode != 0:
        last = (stderr.strip().splitlines() or ["no output"])[-1]
        sys.exit(
            f"error: --release-python {args.release_python} cannot import the release ({last}); "
            "install it as this file's docstring says"
        )
    paths = {}
    for name in ("expert", "medium-replay"):  # built here on first use, as irmirl.py would
        common.load_dataset("hopper", name, args.data_dir)
        paths[name] = common.builtin_path("hopper", name, args.data_dir)
    data = ["--dataset", paths["medium-replay"], "--expert-dataset", paths["expert"]]
    results = {}
    for threads in args.threads:
        ours = [sys.executable, "irmirl.py", "--env", "hopper", "--threads", str(threads)]
        ours += ["--benchmark", str(args.steps)] + data
        release = [args.release_python, os.path.join("tools", "bench", os.path.basename(__file__))]
        release += ["--worker", "--steps", str(args.steps), "--threads", str(threads)] + data
        for r in range(args.rounds):
            for kind, cmd, pattern in (
                ("ours, release work", ours + RELEASE_WORK, OURS_LINE),
                ("release", release, RELEASE_LINE),
                ("ours, defaults", ours, OURS_LINE),
            ):
                ups = run(cmd, pattern, f"{kind} ({threads} threads)")
                results.setdefault((threads, kind), []).append(ups)
                print(f"round {r + 1}, {threads} threads, {kind}: {ups:.1f} updates/s", flush=True)
    print(
        f"\n{time.strftime('%Y-%m-%d %H:%M')}, {os.uname().nodename}, {args.steps} steps, "
        f"{args.rounds} rounds, alternating; updates/s per round (median)\n"
    )
    print("| threads | ours, release work | release | ratio | ours, defaults | ratio |")
    print("|---|---:|---:|---:|---:|---:|")
    for threads in args.threads:
        cells = [results[(threads, k)] for k in ("ours, release work", "release", "ours, defaults")]
        same, rel, ours_default = (statistics.median(c) for c in cells)
        fmt = lambda c: ", ".join(f"{v:.1f}" for v in c)  # noqa: E731
        print(
            f"| {threads} | {fmt(cells[0])} | {fmt(cells[1])} | {same / rel:.2f}x | "
            f"{fmt(cells[2])} | {ours_default / rel:.2f}x |"
        )


class OneLineErrors(argparse.ArgumentParser):
    def error(self, message):
        sys.exit(f"error: {message} (see --help)")


def parse_args(argv=None):
    p = OneLineErrors(description=__doc__.split("\n\n")[0])
    p.add_argument("--release-python", help="the interpreter of the release's environment")
    p.add_argument(
        "--threads",
        default=None,
        type=lambda s: [int(t) for t in s.split(",")],
        help="thread counts to time, comma-separated (default 1,2; one with --worker: 1)",
    )
    p.add_argument("--rounds", type=int, default=2, help="alternating rounds per thread count")
    p.add_argument("--steps", type=int, default=1000, help="timed training steps per program")
    p.add_argument("--data-dir", default=None, help="cache of built-in datasets")
    p.add_argument("--worker", action="store_true", help="(internal) time the release, print")
    p.add_argument("--dataset", help="(with --worker) suboptimal hdf5")
    p.add_argument("--expert-dataset", help="(with --worker) expert hdf5")
    args = p.parse_args(argv)
    if args.worker:
        if len(args.threads or [1]) != 1:
            p.error("--worker times one thread count")
        args.threads = (args.threads or [1])[0]
    elif not args.release_python:
        p.error("--release-python is required: the release's interpreter (see the docstring)")
    else:
        args.threads = args.threads or [1, 2]
    return args


if __name__ == "__main__":
    args = parse_args()
    release_worker(args) if args.worker else main(args)
