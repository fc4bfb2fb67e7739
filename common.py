"""What the algorithm scripts share: the run around the algorithm, plus the dynamics ensemble.

The shared command-line flags and one-line error handling, seeding and device,
expert-trajectory sampling, observation statistics, tensors and a device-resident
batch sampler, evaluation of a policy in the real environment, IQM and its
bootstrap, logging and checkpoints. Datasets come from offline_data.py (readers,
checks, the built-in dataset builder); the names the scripts call as `common.X`
(load_dataset, UserError, ENV_IDS, make_env, normalized_score, ...) are
re-exported here, so a script imports only this module.

The last section, the MBPO dynamics ensemble, is algorithm code, not plumbing:
its math (the Gaussian NLL, the elites' mixture log-likelihood, model rollouts)
is part of i-RMIRL and RMIRL, and it lives here only because irmirl.py and
rmirl.py share it.
"""

import argparse
import contextlib
import hashlib
import importlib.util
import itertools
import json
import math
import os
import random
import re
import sys
import time
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# The data layer. Re-exported (`X as X`) are the names the scripts, the tests and this
# module use as common.X; `progress` is offline_data.progress_bar.
from offline_data import BUILTIN_DATASETS as BUILTIN_DATASETS
from offline_data import D4RL_KEYS as D4RL_KEYS
from offline_data import D4RL_REF as D4RL_REF
from offline_data import DATA_DIR_ENV as DATA_DIR_ENV
from offline_data import ENV_IDS as ENV_IDS
from offline_data import UserError as UserError
from offline_data import atomic_write as atomic_write
from offline_data import builtin_path as builtin_path
from offline_data import data_dir as data_dir
from offline_data import file_lock as file_lock
from offline_data import folder_problem as folder_problem
from offline_data import load_dataset as load_dataset
from offline_data import make_env as make_env
from offline_data import normalized_score as normalized_score
from offline_data import progress_bar as progress
from offline_data import read_d4rl_hdf5 as read_d4rl_hdf5
from offline_data import split_trajectories as split_trajectories
from offline_data import write_d4rl_hdf5 as write_d4rl_hdf5


def run_cli(main, parse_args, argv=None):
    """`if __name__ == "__main__"` body of every script: one-line errors for user mistakes."""
    try:
        main(parse_args(argv))
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted; the last checkpoint is intact", file=sys.stderr)
        sys.exit(130)


# ---------------------------------------------------------------- flags
class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error message (argparse prints usage + error), a record of its
    flags (`actions`, `option`), and checks f(parser, args) run after parsing, for what one flag's
    type cannot see alone: first `run_checks`, what a run checks before any work (the disk, a
    checkpoint), then `checks`, how flags fit together (and defaults that depend on other flags),
    so that a run refuses before it does any work. `parse_flags` leaves the run checks out."""

    def __init__(self, *args, **kwargs):
        self.actions = []  # every argparse.Action added, through argument groups too (argparse adds -h first)
        super().__init__(*args, **kwargs)
        self.checks, self.run_checks = [], []

    def add_argument(self, *args, **kwargs):
        action = super().add_argument(*args, **kwargs)
        self.actions.append(action)
        return action

    def add_argument_group(self, *args, **kwargs):
        group = super().add_argument_group(*args, **kwargs)
        add = group.add_argument

        def add_argument(*a, **k):
            action = add(*a, **k)
            self.actions.append(action)
            return action

        group.add_argument = add_argument
        return group

    def option(self, flag):
        """The argparse.Action of `flag` (say "--td-weight"), or None."""
        return next((a for a in self.actions if flag in a.option_strings), None)

    def parse_args(self, args=None, namespace=None):
        parsed = super().parse_args(args, namespace)
        for check in self.run_checks + self.checks:
            check(self, parsed)
        return parsed

    def parse_flags(self, args):
        """parse_args without the run checks: the flags and how they fit together, as sweep.py
        checks a run it starts later, maybe on another machine, which checks its own disk then."""
        parsed = super().parse_args(args)
        for check in self.checks:
            check(self, parsed)
        return parsed

    def error(self, message):
        # "argument --x: must be in [0, 1], got 2.0" reads better as "--x must be in [0, 1], got 2.0"
        message = re.sub(r"^argument (\S+): must ", r"\1 must ", message)
        print(f"error: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


def ranged(kind=float, low=None, high=None, low_open=False):
    """An argparse `type=` that parses with `kind` and checks the range next to the flag,
    so a bad value is reported by argparse as one line: `argument --x: must be in [0, 1], got 2.0`."""

    def parse(text):
        value = kind(text)  # a ValueError becomes argparse's "invalid float value: 'x'"
        too_low = low is not None and (value <= low if low_open else value < low)
        if too_low or (high is not None and value > high):
            lo, hi = ("-inf" if low is None else low), ("inf" if high is None else high)
            raise argparse.ArgumentTypeError(f"must be in {'(' if low_open else '['}{lo}, {hi}], got {value}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its "invalid <type> value" message
    return parse


POSITIVE_INT = ranged(int, 0, low_open=True)
POSITIVE_FLOAT = ranged(float, 0, low_open=True)
NON_NEGATIVE_INT = ranged(int, 0)
NON_NEGATIVE_FLOAT = ranged(float, 0)
UNIT_FLOAT = ranged(float, 0, 1)
OPEN_UNIT_FLOAT = ranged(float, 0, 1, low_open=True)  # (0, 1]: gamma, tau
SEED = ranged(int, 0, 2**32 - 1)  # what numpy's global seed accepts


def env_name(text):
    if text not in ENV_IDS:
        raise argparse.ArgumentTypeError(f"unknown env {text!r}; choose one of: {', '.join(ENV_IDS)}")
    return text


def checkpoint_file(text):
    """--resume: a checkpoint file, or a run folder standing for the checkpoint.pt in it."""
    inside = os.path.join(text, "checkpoint.pt")
    if os.path.isdir(text) and os.path.isfile(inside):
        return inside
    if os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"{text} is a folder without a checkpoint.pt; give a run's checkpoint.pt")
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"{text}: no such checkpoint file")
    return text


def add_common_args(parser, total_steps, num_expert_trajs, eval_every=10_000, dataset="medium-replay"):
    """The shared flag vocabulary: same names, meanings and range checks in all five scripts
    (tests/test_scripts.py holds the table of names and defaults)."""
    g = parser.add_argument_group("shared")
    g.add_argument("--env", type=env_name, default="hopper", help=f"one of {', '.join(ENV_IDS)}")
    g.add_argument(
        "--dataset",
        default=dataset,
        help=f"suboptimal dataset: a built-in name ({', '.join(BUILTIN_DATASETS)}), a D4RL-layout .hdf5 path, "
        "or minari:<id>",
    )
    g.add_argument(
        "--expert-dataset", default="expert", help="where expert trajectories come from (same forms as --dataset)"
    )
    g.add_argument(
        "--num-expert-trajs",
        type=POSITIVE_INT,
        default=num_expert_trajs,
        help="complete expert trajectories used for training, drawn at random with --seed",
    )
    g.add_argument(
        "--allow-terminated-demos",
        action="store_true",
        help="expert trajectories may end in a termination (default: full-length ones only, ended by a timeout)",
    )
    g.add_argument("--seed", type=SEED, default=1, help="seed of everything: data selection, networks, evaluation")
    g.add_argument("--total-steps", type=POSITIVE_INT, default=total_steps, help="gradient steps of the policy")
    g.add_argument("--eval-every", type=POSITIVE_INT, default=eval_every, help="evaluate in the real env every N steps")
    g.add_argument("--eval-episodes", type=POSITIVE_INT, default=10, help="episodes per periodic evaluation")
    g.add_argument(
        "--final-eval-episodes",
        type=POSITIVE_INT,
        default=30,
        help="episodes of the final evaluation (IQM is reported over them)",
    )
    g.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="auto = cuda when available")
    g.add_argument("--threads", type=POSITIVE_INT, default=2, help="torch CPU threads")
    g.add_argument(
        "--data-dir", default=None, help=f"cache of built-in datasets (default ${DATA_DIR_ENV} or ~/.cache/offline-irl)"
    )
    g.add_argument("--out", default="runs", help="runs are written to <out>/<script>-<env>-<dataset>-s<seed>-<time>")
    g.add_argument(
        "--save-model", action="store_true", help="save the final model (+ observation stats) to the run folder"
    )
    g.add_argument(
        "--resume",
        type=checkpoint_file,
        default=None,
        help="a checkpoint.pt (or its run folder) to continue from, with the flags of the run that wrote it",
    )
    g.add_argument(
        "--checkpoint-every",
        type=POSITIVE_INT,
        default=None,
        help="write checkpoint.pt every N steps (default: every evaluation)",
    )
    g.add_argument("--log-every", type=POSITIVE_INT, default=1000, help="log losses every N steps (the only host sync)")
    g.add_argument(
        "--benchmark",
        type=NON_NEGATIVE_INT,
        default=0,
        help="time N training steps of the full loop (untrained models, no files written), print updates/s, exit",
    )
    g.add_argument("--track", action="store_true", help="also log to Weights & Biases (needs `pip install wandb`)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar (for log files)")
    parser.run_checks.append(check_run_args)
    return parser


# The flags a --resume may give other values than the run that wrote the checkpoint: how long it
# trains (no schedule depends on --total-steps), what it logs, evaluates and saves (evaluation
# runs its own envs, on seeds of its own), where and how fast it runs, where data are cached
# (built-in datasets are the same arrays in any cache; a resumed run loads its dynamics model
# from the checkpoint, not from --dynamics-path). Any other flag changes the training itself:
# the resume refuses it, as continuing one run under another run's settings gives numbers of
# neither. --device may change its spelling (auto, cuda), not the device the run was on.
RESUME_MAY_CHANGE = frozenset(
    {
        "total_steps", "eval_every", "eval_episodes", "final_eval_episodes", "log_every", "checkpoint_every",
        "save_model", "track", "no_progress", "out", "resume", "threads", "device", "benchmark", "data_dir",
        "dynamics_path",
    }
)  # fmt: skip


def check_run_args(parser, args):
    """What a run checks before any work (parser.run_checks of every script): a run folder can be
    written, and a --resume continues the run its checkpoint is from. A --benchmark writes nothing."""
    if args.benchmark:
        return
    if args.track and importlib.util.find_spec("wandb") is None:
        raise UserError("--track needs wandb: pip install wandb")
    if args.resume:
        check_resume(parser, args)
    elif not args.out:
        raise UserError("--out is empty; give the folder runs are written to")
    elif problem := folder_problem(args.out):
        raise UserError(f"--out {args.out}: {problem}; give --out a folder you can write")
    if hasattr(args, "dynamics_path") and not args.resume:  # irmirl.py and rmirl.py pretrain a model
        check_dynamics_cache(args)


def check_dynamics_cache(args):
    """The pretrained dynamics model is loaded or saved at --dynamics-path, or in the data dir: that
    folder must be writable (a lock file is taken there even to load), or pretraining is lost."""
    if args.dynamics_path and os.path.isdir(args.dynamics_path):
        raise UserError(f"--dynamics-path {args.dynamics_path} is a folder; give a file name (say model.pt) in it")
    if args.dynamics_path:
        problem = folder_problem(os.path.dirname(os.path.abspath(args.dynamics_path)))
        where = f"--dynamics-path {args.dynamics_path}"
    else:
        problem = folder_problem(os.path.join(data_dir(args.data_dir), "dynamics"))
        where = f"the dynamics model cache in --data-dir {data_dir(args.data_dir)}"
    if problem:
        raise UserError(f"{where}: {problem}; give a writable --dynamics-path (or --data-dir)")


def _flag(parser, dest):
    names = [o for a in parser.actions if a.dest == dest for o in a.option_strings if o.startswith("--")]
    return names[0] if names else "--" + dest.replace("_", "-")


def _same_setting(saved, given):
    # a dataset file named by another path (relative here, absolute there) is the same setting
    if saved == given:
        return True
    paths = isinstance(saved, str) and isinstance(given, str) and os.path.isfile(saved) and os.path.isfile(given)
    return paths and os.path.samefile(saved, given)


def refuse_other_settings(path, saved, given, flag=lambda k: "--" + k.replace("_", "-")):
    """UserError when a flag outside RESUME_MAY_CHANGE has another value in `given` (this run's
    arguments) than in `saved` (the checkpoint's); `flag` names a flag from its dest."""
    changed = [k for k in given if k not in RESUME_MAY_CHANGE and k in saved and not _same_setting(saved[k], given[k])]
    if changed:
        diff = "; ".join(f"{flag(k)} {saved[k]!r}, now {given[k]!r}" for k in changed[:4])
        may = ", ".join(sorted(flag(k) for k in RESUME_MAY_CHANGE if k in saved or k in given))
        raise UserError(
            f"--resume {path}: the run was trained with other settings ({diff}); resume it with its own flags "
            f"(args.json in its folder) or start a new run; a resume may change only {may}"
        )


def check_resume(parser, args):
    """Refuse a --resume that would not continue the run its checkpoint is from: a file that is no
    training checkpoint or is another script's, other training settings (RESUME_MAY_CHANGE aside),
    a --total-steps the run has passed, another device, a run folder that cannot be written."""
    path = args.resume
    ckpt = load_checkpoint(path, mmap=True)  # the arguments only: the tensors stay on disk
    if not isinstance(ckpt, dict) or not {"step", "args", "generator"} <= set(ckpt):
        raise UserError(f"--resume {path} is not a training checkpoint (a model.pt?); give a run's checkpoint.pt")
    saved, given = ckpt["args"], vars(args)
    foreign = ", ".join("--" + k.replace("_", "-") for k in sorted(set(saved) - set(given))[:4])
    if foreign:
        raise UserError(
            f"--resume {path} was written by another script or version (its flags {foreign} are not this "
            "script's); resume it with the script that wrote it"
        )
    # a flag added since the checkpoint was written counts as its default, which was then the behaviour;
    # one left at a default of None is the script's to fill in after parsing (recoil's --gp-weight
    # is the env's), and load_training_state compares what it became
    defaults = {a.dest: a.default for a in parser.actions}
    known = {k: v for k, v in given.items() if not (v is None and defaults.get(k) is None)}
    refuse_other_settings(path, {**defaults, **saved}, known, lambda k: _flag(parser, k))
    if ckpt["step"] > args.total_steps:
        raise UserError(
            f"--resume {path} is at step {ckpt['step']}, past --total-steps {args.total_steps}; "
            f"give --total-steps {ckpt['step']} or more"
        )
    device = get_device(args.device).type
    if ckpt.get("device", device) != device:
        raise UserError(
            f"--resume {path} was trained on {ckpt['device']}, this run is on {device}: their random streams "
            f"differ; resume it with --device {ckpt['device']}"
        )
    if problem := folder_problem(os.path.dirname(os.path.abspath(path))):
        raise UserError(
            f"--resume {path}: {problem}, and a resumed run goes on writing in its folder; "
            "copy the run folder somewhere writable and resume from the copy"
        )


# ---------------------------------------------------------------- seeding, device
def set_seed(seed, deterministic=True):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if deterministic:
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False


def get_device(name="auto"):
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available; use --device cpu")
    return torch.device(name)


COMPILE_MODES = ("off", "default", "reduce-overhead", "max-autotune")
_COMPILED = {}


def compiled(fn, mode="off"):
    """`fn` itself (mode "off"), or its torch.compile'd form in `mode`, built once per function
    and mode. Looked up at every call, so a test that replaces `fn` sees its replacement run.
    Static shapes: a training run's batches never change size, and dynamic ones break randn."""
    if mode == "off":
        return fn
    if (fn, mode) not in _COMPILED:
        _COMPILED[fn, mode] = torch.compile(fn, mode=None if mode == "default" else mode, dynamic=False)
    return _COMPILED[fn, mode]


def adam_kwargs(device):
    """Fused Adam (one kernel for all parameters) on CPU and CUDA; foreach elsewhere."""
    return {"fused": True} if device.type in ("cpu", "cuda") else {"foreach": True}


# ---------------------------------------------------------------- expert trajectories, statistics, tensors
def select(data, index):
    return {k: v[index] for k, v in data.items()}


def sample_expert_trajectories(
    data, num_trajs, seed, num_heldout=None, source="expert dataset", allow_terminated=False
):
    """`num_trajs` full-length trajectories drawn at random with `seed` (not the first N),
    and a disjoint held-out set (default: up to 10 of the remaining) for validation.
    Full-length means ended by a timeout, as the paper's "10 expert trajectories (10k steps)"
    and the release's filter: an expert episode that ends in a fall is not a demonstration
    of the task (40% of the episodes of an unsteady SAC expert's dataset can be falls).
    `allow_terminated` (--allow-terminated-demos) admits episodes ended by a termination too."""
    episodes = split_trajectories(data)
    timeouts = np.asarray(data["timeouts"], bool)
    complete = [(s, e) for s, e, ok in episodes if ok and (allow_terminated or timeouts[e - 1])]
    if len(complete) < num_trajs:
        kind = "complete" if allow_terminated else "full-length (ended by a timeout)"
        fix = "" if allow_terminated else "; --allow-terminated-demos also admits episodes that end in a termination"
        raise UserError(
            f"{source} has {len(complete)} {kind} trajectories, fewer than --num-expert-trajs {num_trajs}{fix}"
        )
    order = np.random.default_rng(seed).permutation(len(complete))
    chosen = [complete[i] for i in order[:num_trajs]]
    rest = [complete[i] for i in order[num_trajs:]]
    rest = rest[: (10 if num_heldout is None else num_heldout)]

    def gather(eps):
        if not eps:
            return select(data, np.zeros(0, int))
        return select(data, np.concatenate([np.arange(s, e) for s, e in eps]))

    return gather(chosen), gather(rest)


def obs_stats(*datasets, eps=1e-3):
    """Mean/std of observations over all given datasets combined (expert + suboptimal)."""
    obs = np.concatenate([d["observations"] for d in datasets], 0).astype(np.float64)
    return obs.mean(0).astype(np.float32), (obs.std(0) + eps).astype(np.float32)


def to_tensors(data, device, obs_mean=None, obs_std=None):
    """Dataset -> dict of float tensors on `device`, observations normalised."""
    out = {}
    for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        out[k] = torch.as_tensor(np.asarray(data[k], np.float32), device=device)
    if obs_mean is not None:
        m, s = torch.as_tensor(obs_mean, device=device), torch.as_tensor(obs_std, device=device)
        out["observations"] = (out["observations"] - m) / s
        out["next_observations"] = (out["next_observations"] - m) / s
    return out


def sample_batch(tensors, batch_size, generator=None, keys=("observations", "actions", "next_observations")):
    """Uniform minibatch by torch indexing: no host round trip, no numpy in the loop."""
    first = tensors[keys[0]]
    idx = torch.randint(0, first.shape[0], (batch_size,), device=first.device, generator=generator)
    return {k: tensors[k][idx] for k in keys}


# ---------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(policy, env, episodes, seed, obs_mean, obs_std, device):
    """Run `episodes` episodes at once (one batched policy call per step).

    `policy(obs_tensor) -> action tensor` gets normalised observations and must
    act deterministically. Returns a dict with per-episode `returns`,
    `normalized` (our reference) and `d4rl_normalized` (D4RL's reference)."""
    envs = [make_env(env) for _ in range(episodes)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    alive = np.ones(episodes, bool)
    returns = np.zeros(episodes)
    mean = torch.as_tensor(obs_mean, device=device)
    std = torch.as_tensor(obs_std, device=device)
    while alive.any():
        idx = np.flatnonzero(alive)
        o = (torch.as_tensor(obs[idx], dtype=torch.float32, device=device) - mean) / std
        actions = policy(o).cpu().numpy()
        for j, i in enumerate(idx):
            ob, r, term, trunc, _ = envs[i].step(actions[j])
            obs[i] = ob
            returns[i] += r
            if term or trunc:
                alive[i] = False
    for e in envs:
        e.close()
    return {
        "returns": returns,
        "normalized": normalized_score(env, returns),
        "d4rl_normalized": normalized_score(env, returns, D4RL_REF[env]),
    }


def iqm(x):
    """Interquartile mean (Agarwal et al. 2021): mean of the middle 50%, as
    scipy.stats.trim_mean(x, 0.25) computes it."""
    x = np.sort(np.asarray(x, np.float64).reshape(-1))
    cut = int(0.25 * len(x))
    return float(x[cut : len(x) - cut].mean())


def bootstrap_iqm_ci(scores_per_seed, reps=2000, alpha=0.05, seed=0):
    """IQM across seeds (all episodes pooled) with a stratified bootstrap CI."""
    rng = np.random.default_rng(seed)
    runs = [np.asarray(s, np.float64) for s in scores_per_seed]
    point = iqm(np.concatenate(runs))
    stats = [iqm(np.concatenate([r[rng.integers(0, len(r), len(r))] for r in runs])) for _ in range(reps)]
    return point, float(np.quantile(stats, alpha / 2)), float(np.quantile(stats, 1 - alpha / 2))


# ---------------------------------------------------------------- logging, checkpoints
def _logged_step(line):
    """The step of one metrics.jsonl row; inf for a line cut short by a kill (dropped on resume)."""
    try:
        return json.loads(line)["step"]
    except (ValueError, KeyError):
        return math.inf


class Logger:
    """TensorBoard + metrics.jsonl in the run folder (+ W&B with --track)."""

    def __init__(self, run_dir, args, track=False, start_step=0):
        """`start_step`: the step a resumed run continues from. A run killed after its last
        checkpoint had already logged steps it will now log again; those rows are dropped from
        metrics.jsonl and hidden in TensorBoard (purge_step), so each step appears once."""
        from torch.utils.tensorboard import SummaryWriter

        self.run_dir = run_dir
        os.makedirs(run_dir, exist_ok=True)
        self._lock = _lock_run_dir(run_dir)  # before anything is written there
        with open(os.path.join(run_dir, "args.json"), "w") as f:
            json.dump(vars(args), f, indent=1, default=str)
        path = os.path.join(run_dir, "metrics.jsonl")
        if start_step and os.path.exists(path):
            with open(path) as f:
                kept = [line for line in f if _logged_step(line) <= start_step]
            with atomic_write(path) as tmp, open(tmp, "w") as f:
                f.writelines(kept)
        self.writer = SummaryWriter(run_dir, purge_step=start_step + 1 if start_step else None)
        self.jsonl = open(path, "a")
        self.wandb = None
        if track:
            try:
                import wandb
            except ImportError:
                raise UserError("--track needs wandb: pip install wandb")
            self.wandb = wandb.init(config=vars(args), name=os.path.basename(run_dir), dir=run_dir)

    def log(self, metrics, step):
        clean = {k: float(v) for k, v in metrics.items()}
        for k, v in clean.items():
            self.writer.add_scalar(k, v, step)
        self.jsonl.write(json.dumps({"step": step, **clean}) + "\n")
        self.jsonl.flush()
        if self.wandb is not None:
            self.wandb.log(clean, step=step)

    def close(self):
        self.writer.close()
        self.jsonl.close()
        if self.wandb is not None:
            self.wandb.finish()
        if self._lock is not None:
            os.close(self._lock)


def _lock_run_dir(run_dir):
    """A lock on the run folder itself (flock of the directory; POSIX only), held while a run
    writes there, so that a second process resuming the same run refuses instead of interleaving
    its checkpoints and metrics with the first's. Returns the descriptor that holds it, or None."""
    try:
        import fcntl
    except ImportError:  # Windows
        return None
    fd = os.open(run_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise UserError(f"{run_dir} is in use by another process running this run; wait for it to end")
    return fd


def run_dir_for(args, script, dataset=None):
    """<out>/<script>-<env>-<dataset>-s<seed>-<time>, created here; a resumed run keeps its folder.
    The name has a one-second clock, so two runs started together could pick the same one: the
    folder is made with an atomic mkdir, and a run that finds its name taken takes <name>-2, -3..."""
    if args.resume:
        return os.path.dirname(os.path.abspath(args.resume))
    tag = os.path.splitext(os.path.basename(dataset or args.dataset))[0].replace(":", "_").replace("/", "_")
    name = os.path.join(args.out, f"{script}-{args.env}-{tag}-s{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        os.makedirs(args.out, exist_ok=True)
        for n in itertools.count(1):
            path = name if n == 1 else f"{name}-{n}"
            try:
                os.mkdir(path)
                return path
            except FileExistsError:
                continue
    except OSError as e:  # --out was checked at the start; it changed since
        raise UserError(f"--out {args.out}: cannot make the run folder ({e.strerror}); give a folder you can write")


def save_checkpoint(path, state):
    """Atomic torch.save: a killed run never leaves a half-written checkpoint."""
    with atomic_write(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path, mmap=False):
    """The checkpoint at `path` (mmap: tensors left on disk until read)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except PermissionError:
        raise UserError(f"--resume {path}: permission denied; make it readable (chmod u+r) or copy the run folder")
    except Exception as e:  # a truncated zip raises RuntimeError, a wrong file UnpicklingError
        raise UserError(f"--resume {path}: cannot read checkpoint ({str(e).splitlines()[0]})")


def rng_state():
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
    }


def set_rng_state(state):
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def check_finite(losses, step):
    """Stop with a message naming the loss and the step; called every log period."""
    for name, value in losses.items():
        if not math.isfinite(float(value)):
            raise UserError(
                f"loss {name} became non-finite at step {step}; stopping, the last checkpoint is kept "
                f"(try a lower learning rate or another seed)"
            )


class RunningMeans:
    """Training metrics without a host sync per step: `add` sums 0-dim tensors on the device,
    `latest` keeps the last value of a periodic one (rollout length, adversarial loss), and
    `flush` reads everything in one transfer per log period, checks it is finite and adds
    the period's updates/s: training throughput, with the time spent in `paused` blocks
    (evaluation episodes, checkpoint writes) left out, so that a reduced run that evaluates
    every few hundred steps logs the speed a full-length run trains at (sweep.py prices
    the full Table 1 with it)."""

    def __init__(self, start_step):
        self.names, self.sums, self.count, self.latest = None, None, 0, {}
        self.t0, self.t0_step = time.perf_counter(), start_step

    def add(self, metrics):
        values = torch.stack([v.detach() for v in metrics.values()])
        if self.names is None:
            self.names, self.sums = list(metrics), torch.zeros_like(values)
        self.sums += values
        self.count += 1

    @contextlib.contextmanager
    def paused(self):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.t0 += time.perf_counter() - start

    def flush(self, step):
        names = (self.names or []) + list(self.latest)
        parts = ([self.sums / max(self.count, 1)] if self.names else []) + [
            torch.as_tensor(v, dtype=torch.float32).reshape(1).to(self.sums.device if self.names else "cpu")
            for v in self.latest.values()
        ]
        values = dict(zip(names, torch.cat(parts).tolist() if parts else []))
        check_finite(values, step)
        now = time.perf_counter()
        values["charts/updates_per_second"] = (step - self.t0_step) / max(now - self.t0, 1e-9)
        if self.sums is not None:
            self.sums.zero_()
        self.count, self.t0, self.t0_step = 0, now, step
        return values


def evaluate_policy(act, args, episodes, step, obs_mean, obs_std, device):
    """The shared evaluation metrics of every script: mean return and the IQM of both
    normalised scores over `episodes` deterministic episodes of `act` in args.env. The
    episodes' seeds depend on the run's seed and the step, so no two evaluations share them."""
    result = evaluate(act, args.env, episodes, args.seed * 1000 + step, obs_mean, obs_std, device)
    return {
        "eval/return": float(result["returns"].mean()),
        "eval/normalized_score": iqm(result["normalized"]),
        "eval/d4rl_normalized_score": iqm(result["d4rl_normalized"]),
    }


def save_training_state(path, step, modules, generator, **extra):
    """Atomic checkpoint of everything a bit-identical resume needs: each module's or
    optimiser's state_dict under its name, the sampling generator, the global RNGs, the step."""
    state = {name: m.state_dict() for name, m in modules.items()}
    # the device too: a generator's state (hence the resume) is the device kind's own
    state.update(step=step, generator=generator.get_state(), rng=rng_state(), device=generator.device.type, **extra)
    save_checkpoint(path, state)


def load_training_state(path, modules, generator, args=None):
    """Restore what save_training_state wrote into `modules` and `generator`; returns the step.
    With `args`, the run's arguments as the script filled them in, a resume under other training
    settings is refused (the flags given were compared when parsed: check_resume)."""
    ckpt = load_checkpoint(path)
    if args is not None:
        refuse_other_settings(path, ckpt.get("args", {}), vars(args))
    try:
        for name, m in modules.items():
            m.load_state_dict(ckpt[name])
        generator.set_state(ckpt["generator"])
    except (KeyError, RuntimeError, ValueError) as e:
        raise UserError(
            f"--resume {path}: the checkpoint does not fit this script and these flags "
            f"({str(e).splitlines()[0][:200]}); resume with the flags of the run that wrote it"
        )
    set_rng_state(ckpt["rng"])
    return ckpt["step"]


# ===== Dynamics ensemble (irmirl.py, rmirl.py) =====
# MBPO's probabilistic ensemble (Janner et al. 2019, https://arxiv.org/abs/1906.08253),
# paper Appendix C "Dynamics model pre-training". The model lives in the run's
# normalised observation space (obs_stats of expert + suboptimal data), so the
# rollout stop threshold of 30 is measured in dataset standard deviations.
# penalty on the learned log-variance bounds: the authors' release uses 0.001 (MBPO's code 0.01)
LOGVAR_BOUND_WEIGHT = 1e-3
# MBPO's per-layer L2 on the weights, input layer to output layer, as the authors' release sets it
# (its output layer 7.5e-5, not MBPO's 1e-4) and applies it: a loss term, inside the gradient clip
DYNAMICS_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5)
# initial learned log-variance bounds: the release's log(0.04^2) and log(1.6^2). Its targets are
# normalised-unit deltas, ours standardised ones (unit variance per dimension): the bounds start
# looser than they need, and are learned either way
LOGVAR_BOUNDS_INIT = (math.log(0.04**2), math.log(1.6**2))
# the saved model's format, part of its cache key: v2 (2026-12-18) is the release's decay and bounds,
# so a model pretrained under the old loss is not loaded as if it were one of these
DYNAMICS_FORMAT = "offline-irl-dynamics-v2"


class EnsembleLinear(nn.Module):
    """`members` independent linear layers evaluated as one batched matmul (weights [members, in, out]).
    Used by the dynamics ensemble and by the critics (one member per Q head)."""

    def __init__(self, members, in_features, out_features):
        super().__init__()
        bound = 1 / math.sqrt(in_features)  # nn.Linear's default init, per member
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x, members=None):
        """x: [members, batch, in], or [batch, in] fed to every member. `members` (an index
        tensor) evaluates only those members, x then being [len(members), batch, in]."""
        weight, bias = (self.weight, self.bias) if members is None else (self.weight[members], self.bias[members])
        if x.dim() == 2:
            x = x.expand(weight.shape[0], -1, -1)
        return torch.baddbmm(bias, x, weight)


class DynamicsEnsemble(nn.Module):
    """Each member predicts a diagonal Gaussian over the standardised change of the
    normalised observation: z = (s' - s - delta_mean) / delta_std."""

    def __init__(self, obs_dim, act_dim, members=7, elites=5, hidden=200, layers=3):
        super().__init__()
        if not 0 < elites <= members:
            raise UserError(f"--num-elites must be in [1, --num-members={members}], got {elites}")
        dims = [obs_dim + act_dim] + [hidden] * layers + [2 * obs_dim]
        if len(dims) - 1 != len(DYNAMICS_WEIGHT_DECAYS):
            raise ValueError(f"MBPO's weight decays are given for {len(DYNAMICS_WEIGHT_DECAYS) - 1} hidden layers")
        self.layers = nn.ModuleList(EnsembleLinear(members, i, o) for i, o in zip(dims[:-1], dims[1:]))
        self.min_logvar = nn.Parameter(torch.full((obs_dim,), LOGVAR_BOUNDS_INIT[0]))
        self.max_logvar = nn.Parameter(torch.full((obs_dim,), LOGVAR_BOUNDS_INIT[1]))
        self.register_buffer("delta_mean", torch.zeros(obs_dim))
        self.register_buffer("delta_std", torch.ones(obs_dim))
        self.register_buffer("elites", torch.arange(elites))

    def forward(self, obs, act, members=None):
        """-> (mean, logvar) of z, each [members, batch, obs_dim]."""
        x = torch.cat([obs, act], -1)
        for layer in self.layers[:-1]:
            x = F.silu(layer(x, members))
        mean, logvar = self.layers[-1](x, members).chunk(2, -1)
        # MBPO's soft bounds: smooth clamps whose limits are learned (and pulled in by the penalty)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def decay_loss(self):
        """MBPO's per-layer L2 as a loss term, sum_l c_l ||W_l||^2 / 2 over every member's weights
        (not the biases): added to the model's loss, so the gradient clip sees it too."""
        return sum(c * layer.weight.pow(2).sum() / 2 for layer, c in zip(self.layers, DYNAMICS_WEIGHT_DECAYS))

    def target(self, obs, next_obs):
        return (next_obs - obs - self.delta_mean) / self.delta_std

    def next_obs(self, obs, z):
        return obs + self.delta_mean + self.delta_std * z

    def sample_next(self, obs, act):
        """One model step: each row goes through one elite, chosen uniformly at random.
        A random permutation deals the rows to the elites (in a random order) in shares of
        ceil(n / K), so each row costs one member's forward pass instead of all of them."""
        n, k = obs.shape[0], self.elites.numel()
        per = -(-n // k)
        perm = torch.randperm(n, device=obs.device)
        rows = torch.cat([perm, perm[: per * k - n]])  # pad by repeating rows; their results are dropped
        members = self.elites[torch.randperm(k, device=obs.device)]  # the short last share lands on a random elite
        mean, logvar = self(obs[rows].view(k, per, -1), act[rows].view(k, per, -1), members)
        z = (mean + torch.randn_like(mean) * (0.5 * logvar).exp()).reshape(k * per, -1)[:n]
        out = torch.empty_like(obs)
        out[perm] = z
        return self.next_obs(obs, out)


def dynamics_nll(mean, logvar, target, max_logvar, min_logvar, reduce="sum", bound_weight=LOGVAR_BOUND_WEIGHT):
    """MBPO's training loss: per member, the Gaussian NLL up to constants
    mean((mu - z)^2 / var + log var) over rows and dims; averaged over the members given
    (reduce="mean": the authors' release, in pretraining over all 7 and in the adversarial update
    over the 5 elites it keeps) or summed; plus bound_weight (sum max_logvar - sum min_logvar) so
    the learned soft bounds do not drift apart. The weight decay is DynamicsEnsemble.decay_loss."""
    per_member = ((mean - target).pow(2) * torch.exp(-logvar) + logvar).mean((-2, -1))
    members = per_member.sum() if reduce == "sum" else per_member.mean()
    return members + bound_weight * (max_logvar.sum() - min_logvar.sum())


def elite_log_likelihood(mean, logvar, target, elites):
    """log M(s'|s,a) of the uniform mixture of the elites, per row: logsumexp over members of
    the full Gaussian log-density, minus log K. (A float32 mean of exps underflows to log 0 once
    the member densities drop below e^-100, which an 11- to 17-dim Gaussian reaches easily.)"""
    mean, logvar = mean[elites], logvar[elites]
    log_density = -0.5 * ((target - mean).pow(2) * torch.exp(-logvar) + logvar + math.log(2 * math.pi)).sum(-1)
    return torch.logsumexp(log_density, 0) - math.log(elites.numel())


def batches_of_shuffles(rows, members, batch_size):
    """Endless minibatches of `rows` indices, [members, <= batch_size]: every member walks through
    its own shuffle of the rows (independent orders), and a fresh shuffle starts when one is used up."""
    while True:
        order = rows[torch.argsort(torch.rand(members, rows.numel(), device=rows.device), 1)]
        for s in range(0, rows.numel(), batch_size):
            yield order[:, s : s + batch_size]


@torch.no_grad()
def _holdout_mse(model, obs, act, target, chunk=10_000):
    sq = torch.zeros(model.layers[0].weight.shape[0], device=obs.device)
    for s in range(0, obs.shape[0], chunk):
        mean, _ = model(obs[s : s + chunk], act[s : s + chunk])
        sq += (mean - target[s : s + chunk]).pow(2).mean(-1).sum(-1)
    return sq / obs.shape[0]


def train_dynamics(
    model,
    obs,
    act,
    next_obs,
    batch_size=256,
    lr=1e-3,
    holdout_ratio=0.2,
    max_holdout=1000,
    patience=5,
    min_improvement=0.01,
    max_epochs=None,
    disable_progress=False,
    time_budget=None,
    final_lr=None,
    epoch_steps=None,
):
    """Supervised pretraining (MBPO): a held-out split (20%, at most 1000 rows) is scored
    by each member's mean-squared error after every epoch; training stops once `patience`
    epochs in a row bring no member a relative improvement above `min_improvement`, after
    `max_epochs`, or once `time_budget` seconds have passed. An epoch is `epoch_steps` gradient
    steps (each member walking through its own shuffles of the training rows, reshuffled when
    used up), so the cost does not grow with the data; None makes it one pass over the rows
    (MBPO's epoch). Each member keeps its best parameters; the `elites` best members are
    selected. Inputs are normalised observations on the model's device. Returns a dict of
    diagnostics, with the held-out error of the elites after every epoch (`history`: epoch,
    seconds, mean elite MSE). With `final_lr` and `max_epochs`, the learning rate is
    cosine-annealed from `lr` to `final_lr` over the epochs (per epoch)."""
    n = obs.shape[0]
    n_hold = min(int(n * holdout_ratio), max_holdout)
    if n - n_hold < batch_size:
        raise UserError(f"only {n} transitions for the dynamics model; need more than {batch_size + n_hold}")
    perm = torch.randperm(n, device=obs.device)
    hold, train = perm[:n_hold], perm[n_hold:]
    delta = next_obs - obs
    model.delta_mean.copy_(delta[train].mean(0))
    model.delta_std.copy_(delta[train].std(0).clamp_min(1e-6))
    target = model.target(obs, next_obs)
    members = model.layers[0].weight.shape[0]
    opt = torch.optim.Adam(model.parameters(), lr=lr, **adam_kwargs(obs.device))
    per_member = [p for layer in model.layers for p in (layer.weight, layer.bias)]
    best_mse = _holdout_mse(model, obs[hold], act[hold], target[hold])
    best_params = [p.detach().clone() for p in per_member]
    bar = progress(max_epochs, 0, "dynamics pretraining (epochs)", disable_progress)
    epoch, stale, history, start = 0, 0, [], time.perf_counter()
    elites = model.elites.numel()
    passes = batches_of_shuffles(train, members, batch_size)
    steps = epoch_steps or -(-train.numel() // batch_size)
    while max_epochs is None or epoch < max_epochs:
        if final_lr is not None and max_epochs is not None:
            for group in opt.param_groups:
                group["lr"] = final_lr + 0.5 * (lr - final_lr) * (1 + math.cos(math.pi * epoch / max_epochs))
        for _ in range(steps):
            idx = next(passes)
            mean, logvar = model(obs[idx], act[idx])
            # the release's per-member mean: with Adam the NLL's scale cancels, but not its ratio
            # to the decay term (a sum over members would weaken the decay 7-fold)
            loss = dynamics_nll(mean, logvar, target[idx], model.max_logvar, model.min_logvar, "mean")
            loss = loss + model.decay_loss()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        epoch += 1
        mse = _holdout_mse(model, obs[hold], act[hold], target[hold])
        improved = (best_mse - mse) / best_mse > min_improvement
        with torch.no_grad():
            for p, best in zip(per_member, best_params):
                best[improved] = p[improved]
        best_mse = torch.where(improved, mse, best_mse)
        stale = 0 if bool(improved.any()) else stale + 1
        seconds, elite_mse = time.perf_counter() - start, best_mse.sort().values[:elites].mean().item()
        history.append((epoch, round(seconds, 2), elite_mse))
        bar.set_postfix(elite_holdout_mse=f"{elite_mse:.4f}", stale=stale, refresh=False)
        bar.update(1)
        if stale >= patience or (time_budget is not None and seconds >= time_budget):
            break
    bar.close()
    with torch.no_grad():
        for p, best in zip(per_member, best_params):
            p.copy_(best)
    model.elites.copy_(torch.argsort(best_mse)[: model.elites.numel()])
    return {
        "epochs": epoch,
        "holdout_mse": best_mse.tolist(),
        "elites": model.elites.tolist(),
        "train_loss": loss.item(),
        "seconds": round(time.perf_counter() - start, 2),
        "history": history,
    }


def termination_fn(env, obs_mean, obs_std):
    """The real env's termination rule on normalised observations (gymnasium v5, where
    obs[0] is the torso height and obs[1] its angle), or None for halfcheetah (never ends).
    Only used with --use-terminals: by default model rollouts ignore terminal flags."""
    mean, std = torch.as_tensor(obs_mean), torch.as_tensor(obs_std)

    def raw(obs):
        return obs * std.to(obs.device) + mean.to(obs.device)

    if env == "hopper":

        def done(obs):
            o = raw(obs)
            healthy = (o[:, 0] > 0.7) & (o[:, 1].abs() < 0.2) & (o[:, 1:].abs() < 100).all(-1)
            return ~healthy

        return done
    if env == "walker2d":

        def done(obs):
            o = raw(obs)
            return ~((o[:, 0] > 0.8) & (o[:, 0] < 2.0) & (o[:, 1].abs() < 1.0))

        return done
    return None


@torch.no_grad()
def model_rollout(model, policy, start_states, batch_size, horizon, obs_limit=30.0, terminal_fn=None):
    """Batched branched rollouts of `policy` in the model (MBPO; paper Appendix C, RMIRL).

    A trajectory stops when any coordinate of its next (normalised) observation exceeds
    `obs_limit` in absolute value; that last step is not stored, its state being a model
    artefact. With `terminal_fn` it also stops (step stored, flagged) where the real env
    would terminate. A stopped row restarts from `start_states(n)` at once, so every model
    step runs a full batch. Returns the stored transitions and the mean trajectory length."""
    obs = start_states(batch_size)
    parts = {"observations": [], "actions": [], "next_observations": [], "terminals": []}
    trajectories = torch.tensor(float(batch_size), device=obs.device)
    for t in range(horizon):
        act = policy(obs)
        nxt = model.sample_next(obs, act)
        inside = (nxt.abs() <= obs_limit).all(-1)
        done = terminal_fn(nxt) & inside if terminal_fn is not None else torch.zeros_like(inside)
        for k, v in zip(parts, (obs, act, nxt, done.float())):
            parts[k].append(v[inside])
        stop = ~inside | done
        if t + 1 < horizon:
            obs = torch.where(stop[:, None], start_states(batch_size), nxt)
            trajectories += stop.sum()
    out = {k: torch.cat(v) for k, v in parts.items()}
    out["mean_length"] = out["observations"].shape[0] / trajectories
    return out


class TransitionBuffer:
    """Ring buffer of model transitions on the device (MBPO's model pool): holding
    `capacity` rows keeps the rollouts of the last few epochs."""

    def __init__(self, capacity, obs_dim, act_dim, device):
        self.capacity, self.size, self.ptr = capacity, 0, 0
        self.data = {
            "observations": torch.zeros(capacity, obs_dim, device=device),
            "actions": torch.zeros(capacity, act_dim, device=device),
            "next_observations": torch.zeros(capacity, obs_dim, device=device),
            "terminals": torch.zeros(capacity, device=device),
        }

    def add(self, batch):
        n = min(batch["observations"].shape[0], self.capacity)
        idx = (self.ptr + torch.arange(n, device=self.data["observations"].device)) % self.capacity
        for k, v in self.data.items():
            v[idx] = batch[k][-n:]
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size, generator=None):
        idx = torch.randint(0, self.size, (batch_size,), device=self.data["observations"].device, generator=generator)
        return {k: v[idx] for k, v in self.data.items()}

    def state_dict(self):
        return {"size": self.size, "ptr": self.ptr, **{k: v[: self.size].clone() for k, v in self.data.items()}}

    def load_state_dict(self, state):
        self.size, self.ptr = state["size"], state["ptr"]
        for k, v in self.data.items():
            v[: self.size] = state[k].to(v.device)


def dynamics_fingerprint(config, obs, act, next_obs):
    """Short hash of the model configuration and of the exact training data (rows and
    their normalisation), so a cached model is never reused for other data."""
    h = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode())
    for t in (obs, act, next_obs):
        h.update(t.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def _exclusive(path):
    """An exclusive lock on `path`.lock: two runs that need the same model take turns, so the
    second loads what the first trained instead of training it again."""
    return file_lock(path, f"waiting for another run that is pretraining {path}")


def pretrained_dynamics(path, model, obs, act, next_obs, config, train_kwargs, fingerprint=None):
    """Load the dynamics model from `path` when it holds one trained on this exact data
    and configuration; otherwise pretrain it (train_dynamics) and save it there atomically.
    Runs that share `path` take turns (a file lock), so a model is pretrained once."""
    fingerprint = fingerprint or dynamics_fingerprint(config, obs, act, next_obs)
    with _exclusive(path):
        return _load_or_pretrain(path, model, obs, act, next_obs, config, train_kwargs, fingerprint)


def _load_or_pretrain(path, model, obs, act, next_obs, config, train_kwargs, fingerprint):
    if os.path.isfile(path):
        try:
            saved = torch.load(path, map_location=obs.device, weights_only=True)
        except Exception as e:
            raise UserError(
                f"--dynamics-path {path}: cannot read dynamics model ({str(e).splitlines()[0]}); delete it to retrain"
            )
        if saved.get("fingerprint") != fingerprint:
            raise UserError(
                f"{path} holds a dynamics model trained on other data or settings "
                f"({saved.get('config')}); delete it or give another --dynamics-path"
            )
        model.load_state_dict(saved["state_dict"])
        return {"loaded": path, **saved["info"]}
    info = train_dynamics(model, obs, act, next_obs, **train_kwargs)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    save_checkpoint(
        path,
        {
            "format": DYNAMICS_FORMAT,
            "fingerprint": fingerprint,
            "config": config,
            "state_dict": model.state_dict(),
            "info": info,
        },
    )
    return {"saved": path, **info}


def add_dynamics_args(parser):
    """Flags of the dynamics ensemble shared by irmirl.py and rmirl.py: one vocabulary, one set
    of defaults, and so one pretraining cache key, so that both scripts load the same model."""
    g = parser.add_argument_group("dynamics ensemble: pretraining (Appendix C; shared with rmirl.py/irmirl.py)")
    # fmt: off
    g.add_argument("--num-members", type=POSITIVE_INT, default=7, help="ensemble members")
    g.add_argument("--num-elites", type=POSITIVE_INT, default=5, help="members kept by held-out error")
    g.add_argument("--dynamics-path", default=None,
                   help="load the pretrained ensemble from this file, or pretrain and save it there")
    g.add_argument("--dynamics-pretrain-lr", type=POSITIVE_FLOAT, default=6e-3,
                   help="Adam learning rate of supervised pretraining (docs/irmirl.md: measured choice)")
    g.add_argument("--dynamics-final-lr", type=POSITIVE_FLOAT, default=None,
                   help="cosine-anneal the pretraining learning rate to this over --dynamics-max-epochs (default: "
                   "constant; measured worse at 60 epochs, docs/irmirl.md)")
    g.add_argument("--dynamics-batch-size", type=POSITIVE_INT, default=256, help="pretraining minibatch per member")
    g.add_argument("--dynamics-patience", type=POSITIVE_INT, default=5,
                   help="stop pretraining after N epochs without a >1%% held-out gain")
    # a budget of gradient steps, not of passes: the same cost for 100k rows or 2M (docs/irmirl.md)
    g.add_argument("--dynamics-epoch-steps", type=NON_NEGATIVE_INT, default=1000,
                   help="gradient steps per pretraining epoch, between held-out checks (0 = one pass over the rows, "
                   "MBPO's epoch)")
    g.add_argument("--dynamics-max-epochs", type=POSITIVE_INT, default=20,
                   help="cap on pretraining epochs, the length of the annealing (release: 500 passes)")
    g.add_argument("--dynamics-time-budget", type=POSITIVE_FLOAT, default=None,
                   help="stop pretraining after this many seconds, keeping the best members so far")
    g.add_argument("--no-dynamics-expert-data", dest="dynamics_expert_data", action="store_false",
                   help="train the model on suboptimal data only (Appendix C adds the expert trajectories)")
    g.add_argument("--max-suboptimal", type=POSITIVE_INT, default=1_000_000,
                   help="at most this many suboptimal transitions (random subset)")
    # fmt: on
    return g


def load_irl_data(args, device):
    """The data of a model-based IRL run, on `device`: --num-expert-trajs random full expert
    trajectories D^E (+ held-out ones), the suboptimal data D^S (at most --max-suboptimal rows,
    a random subset), both normalised with the statistics of D^E and D^S combined, and D^ES,
    the rows the dynamics model is fitted to. irmirl.py and rmirl.py load here, so that they
    fit, and share, one dynamics model."""
    expert_all = load_dataset(args.env, args.expert_dataset, args.data_dir)
    expert, heldout = sample_expert_trajectories(
        expert_all,
        args.num_expert_trajs,
        args.seed,
        source=args.expert_dataset,
        allow_terminated=args.allow_terminated_demos,
    )
    subopt = load_dataset(args.env, args.dataset, args.data_dir)
    if len(subopt["observations"]) > args.max_suboptimal:
        rng = np.random.default_rng(args.seed)
        subopt = select(subopt, np.sort(rng.choice(len(subopt["observations"]), args.max_suboptimal, False)))
    obs_mean, obs_std = obs_stats(expert, subopt)
    data = SimpleNamespace(obs_mean=obs_mean, obs_std=obs_std)
    data.expert = to_tensors(expert, device, obs_mean, obs_std)
    data.subopt = to_tensors(subopt, device, obs_mean, obs_std)
    data.heldout = to_tensors(heldout, device, obs_mean, obs_std) if len(heldout["observations"]) else None
    # D^ES (Appendix C adds the expert trajectories to the model's data)
    sources = (data.expert, data.subopt) if args.dynamics_expert_data else (data.subopt,)
    data.model_data = {k: torch.cat([s[k] for s in sources]) for k in ("observations", "actions", "next_observations")}
    return data


def check_dynamics_args(parser, args):
    if args.num_elites > args.num_members:
        parser.error(f"--num-elites must be at most --num-members ({args.num_members}), got {args.num_elites}")


def dynamics_config(args):
    """The settings a pretrained model depends on beside its training rows: pretrain_dynamics's
    cache key hashes it with the rows themselves; sweep.py adds DYNAMICS_SOURCE_FLAGS to name the
    model two runs share (and wait for) without loading the data."""
    return {
        "format": DYNAMICS_FORMAT,
        "env": args.env, "dataset": args.dataset, "expert_dataset": args.expert_dataset, "seed": args.seed,
        "num_expert_trajs": args.num_expert_trajs, "members": args.num_members, "elites": args.num_elites,
        "lr": args.dynamics_pretrain_lr, "batch_size": args.dynamics_batch_size,
        "patience": args.dynamics_patience, "max_epochs": args.dynamics_max_epochs,
        "final_lr": args.dynamics_final_lr, "time_budget": args.dynamics_time_budget,
        "epoch_steps": args.dynamics_epoch_steps,
    }  # fmt: skip


# the other flags that decide which model file a run loads or writes: those that choose its training
# rows (load_irl_data) beside dynamics_config's, then where the file is
DYNAMICS_SOURCE_FLAGS = (
    "allow_terminated_demos", "dynamics_expert_data", "max_suboptimal", "data_dir", "dynamics_path",
)  # fmt: skip


def pretrain_dynamics(args, model, data, device):
    """Supervised MBPO pretraining of `model` on D^ES (`data`: normalised observations,
    actions, next observations), cached per (env, dataset, seed, exact data, settings) under
    the data dir or at --dynamics-path: a second run with the same data and flags, of
    irmirl.py or rmirl.py, loads the model at once. Returns the training diagnostics."""
    config = dynamics_config(args)
    obs, act, next_obs = data["observations"], data["actions"], data["next_observations"]
    fingerprint = dynamics_fingerprint(config, obs, act, next_obs)
    tag = os.path.splitext(os.path.basename(args.dataset))[0].replace(":", "_").replace("/", "_")
    name = f"{args.env}-{tag}-s{args.seed}-{fingerprint}.pt"
    path = args.dynamics_path or os.path.join(data_dir(args.data_dir), "dynamics", name)
    train_kwargs = {
        "batch_size": args.dynamics_batch_size, "lr": args.dynamics_pretrain_lr, "patience": args.dynamics_patience,
        "max_epochs": args.dynamics_max_epochs, "disable_progress": args.no_progress,
        "final_lr": args.dynamics_final_lr, "time_budget": args.dynamics_time_budget,
        "epoch_steps": args.dynamics_epoch_steps or None,
    }  # fmt: skip
    # a forked RNG: training draws the same random numbers whether the model was pretrained now or loaded
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        info = pretrained_dynamics(path, model, obs, act, next_obs, config, train_kwargs, fingerprint)
    how = f"loaded {info['loaded']}" if "loaded" in info else f"pretrained, saved to {info['saved']}"
    print(f"dynamics: {how} (elites {info['elites']}, {info['epochs']} epochs)")
    return info
