"""What the algorithm scripts share: the run around the algorithm.

The shared command-line flags and one-line error handling, seeding and device,
expert-trajectory sampling, observation statistics, tensors and a device-resident
batch sampler, evaluation of a policy in the real environment and its IQM,
logging (and reading back metrics.jsonl) and checkpoints. Datasets come from offline_data.py
(readers, checks, the built-in dataset builder); the names the scripts call as `common.X`
(load_dataset, UserError, ENV_IDS, make_env, normalized_score, ...) are
re-exported here, so a script imports only this module. The batched linear layer
(EnsembleLinear) is the critics' and the dynamics ensemble's; the ensemble itself,
algorithm code of irmirl.py and rmirl.py, is dynamics.py.
"""

import argparse
import contextlib
import importlib.util
import itertools
import json
import math
import os
import random
import re
import sys
import time

import numpy as np
import torch
import torch.nn as nn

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
from offline_data import progress_bar as progress  # noqa: F401
from offline_data import read_d4rl_hdf5 as read_d4rl_hdf5
from offline_data import reference_returns as reference_returns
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
        # every argparse.Action added, through argument groups too (argparse adds -h first)
        self.actions = []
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
        # "argument --x: must be in [0, 1], got 2.0" reads better as
        # "--x must be in [0, 1], got 2.0"
        message = re.sub(r"^argument (\S+): must ", r"\1 must ", message)
        print(f"error: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


def ranged(kind=float, low=None, high=None, low_open=False):
    """An argparse `type=` that parses with `kind` and checks the range next to the flag,
    so a bad value is reported by argparse as one line:
    `argument --x: must be in [0, 1], got 2.0`."""

    def parse(text):
        value = kind(text)  # a ValueError becomes argparse's "invalid float value: 'x'"
        too_low = low is not None and (value <= low if low_open else value < low)
        if too_low or (high is not None and value > high):
            lo, hi = ("-inf" if low is None else low), ("inf" if high is None else high)
            raise argparse.ArgumentTypeError(
                f"must be in {'(' if low_open else '['}{lo}, {hi}], got {value}"
            )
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
        raise argparse.ArgumentTypeError(
            f"unknown env {text!r}; choose one of: {', '.join(ENV_IDS)}"
        )
    return text


def checkpoint_file(text):
    """--resume: a checkpoint file, or a run folder standing for the checkpoint.pt in it."""
    inside = os.path.join(text, "checkpoint.pt")
    if os.path.isdir(text) and os.path.isfile(inside):
        return inside
    if os.path.isdir(text):
        raise argparse.ArgumentTypeError(
            f"{text} is a folder without a checkpoint.pt; give a run's checkpoint.pt"
        )
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"{text}: no such checkpoint file")
    return text


def add_common_args(
    parser, total_steps, num_expert_trajs, eval_every=10_000, dataset="medium-replay"
):
    """The shared flag vocabulary: same names, meanings and range checks in all five scripts
    (tests/test_scripts.py holds the table of names and defaults)."""
    g = parser.add_argument_group("shared")
    # fmt: off
    g.add_argument("--env", type=env_name, default="hopper", help=f"one of {', '.join(ENV_IDS)}")
    g.add_argument("--dataset", default=dataset,
                   help=f"suboptimal dataset: a built-in name ({', '.join(BUILTIN_DATASETS)}), a "
                   "D4RL-layout .hdf5 path, or minari:<id>")
    g.add_argument("--expert-dataset", default="expert",
                   help="where expert trajectories come from (same forms as --dataset)")
    g.add_argument("--num-expert-trajs", type=POSITIVE_INT, default=num_expert_trajs,
                   help="complete expert trajectories used for training, drawn "
                   "at random with --seed")
    g.add_argument("--allow-terminated-demos", action="store_true",
                   help="expert trajectories may end in a termination (default: full-length ones "
                   "only, ended by a timeout)")
    g.add_argument("--seed", type=SEED, default=1,
                   help="seed of everything: data selection, networks, evaluation")
    g.add_argument("--total-steps", type=POSITIVE_INT, default=total_steps,
                   help="gradient steps of the policy")
    g.add_argument("--eval-every", type=POSITIVE_INT, default=eval_every,
                   help="evaluate in the real env every N steps")
    g.add_argument("--eval-episodes", type=POSITIVE_INT, default=10,
                   help="episodes per periodic evaluation")
    g.add_argument("--final-eval-episodes", type=POSITIVE_INT, default=30,
                   help="episodes of the final evaluation (IQM is reported over them)")
    g.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"],
                   help="auto = cuda when available")
    g.add_argument("--threads", type=POSITIVE_INT, default=2, help="torch CPU threads")
    g.add_argument("--data-dir", default=None,
                   help=f"cache of built-in datasets (default ${DATA_DIR_ENV} or "
                   "~/.cache/offline-irl)")
    g.add_argument("--out", default="runs",
                   help="runs are written to <out>/<script>-<env>-<dataset>-s<seed>-<time>")
    g.add_argument("--save-model", action="store_true",
                   help="save the final model (+ observation stats) to the run folder")
    g.add_argument("--resume", type=checkpoint_file, default=None,
                   help="a checkpoint.pt (or its run folder) to continue from, with the flags of "
                   "the run that wrote it")
    g.add_argument("--checkpoint-every", type=POSITIVE_INT, default=None,
                   help="write checkpoint.pt every N steps (default: every evaluation)")
    g.add_argument("--log-every", type=POSITIVE_INT, default=1000,
                   help="log losses every N steps (the only host sync)")
    g.add_argument("--benchmark", type=NON_NEGATIVE_INT, default=0,
                   help="time N training steps of the full loop (untrained models, no files "
                   "written), print updates/s, exit")
    g.add_argument("--track", action="store_true",
                   help="also log to Weights & Biases (needs `pip install wandb`)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar (for log files)")
    # fmt: on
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
        "total_steps", "eval_every", "eval_episodes", "final_eval_episodes", "log_every",
        "checkpoint_every", "save_model", "track", "no_progress", "out", "resume", "threads",
        "device", "benchmark", "data_dir",
        "dynamics_path",
    }
)  # fmt: skip


def check_run_args(parser, args):
    """What a run checks before any work (parser.run_checks of every script): a run folder can be
    written, and a --resume continues the run its checkpoint is from. A
    --benchmark writes nothing."""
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


def _flag(parser, dest):
    names = [
        o for a in parser.actions if a.dest == dest for o in a.option_strings if o.startswith("--")
    ]
    return names[0] if names else "--" + dest.replace("_", "-")


def _same_setting(saved, given):
    # a dataset file named by another path (relative here, absolute there) is the same setting
    if saved == given:
        return True
    paths = (
        isinstance(saved, str)
        and isinstance(given, str)
        and os.path.isfile(saved)
        and os.path.isfile(given)
    )
    return paths and os.path.samefile(saved, given)


def refuse_other_settings(path, saved, given, flag=lambda k: "--" + k.replace("_", "-")):
    """UserError when a flag outside RESUME_MAY_CHANGE has another value in `given` (this run's
    arguments) than in `saved` (the checkpoint's); `flag` names a flag from its dest."""
    changed = [
        k
        for k in given
        if k not in RESUME_MAY_CHANGE and k in saved and not _same_setting(saved[k], given[k])
    ]
    if changed:
        diff = "; ".join(f"{flag(k)} {saved[k]!r}, now {given[k]!r}" for k in changed[:4])
        may = ", ".join(sorted(flag(k) for k in RESUME_MAY_CHANGE if k in saved or k in given))
        raise UserError(
            f"--resume {path}: the run was trained with other settings ({diff}); resume it "
            "with its own flags (args.json in its folder) or start a new run; a resume "
            f"may change only {may}"
        )


def check_resume(parser, args):
    """Refuse a --resume that would not continue the run its checkpoint is from: a file that is no
    training checkpoint or is another script's, other training settings (RESUME_MAY_CHANGE aside),
    a --total-steps the run has passed, another device, a run folder that cannot be written."""
    path = args.resume
    ckpt = load_checkpoint(path, mmap=True)  # the arguments only: the tensors stay on disk
    if not isinstance(ckpt, dict) or not {"step", "args", "generator"} <= set(ckpt):
        raise UserError(
            f"--resume {path} is not a training checkpoint (a model.pt?); give "
            "a run's checkpoint.pt"
        )
    saved, given = ckpt["args"], vars(args)
    foreign = ", ".join("--" + k.replace("_", "-") for k in sorted(set(saved) - set(given))[:4])
    if foreign:
        raise UserError(
            f"--resume {path} was written by another script or version (its flags {foreign} are "
            "not this script's); resume it with the script that wrote it"
        )
    # a flag added since the checkpoint was written counts as its default, which was then the
    # behaviour; one left at a default of None is the script's to fill in after parsing (recoil's
    # --gp-weight is the env's), and load_training_state compares what it became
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
            f"--resume {path} was trained on {ckpt['device']}, this run is on {device}: their "
            f"random streams differ; resume it with --device {ckpt['device']}"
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


def adam_kwargs(device):
    """Fused Adam (one kernel for all parameters) on CPU and CUDA; foreach elsewhere."""
    return {"fused": True} if device.type in ("cpu", "cuda") else {"foreach": True}


# --------------------------------------------------------- expert trajectories, statistics, tensors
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
        fix = (
            ""
            if allow_terminated
            else "; --allow-terminated-demos also admits episodes that end in a termination"
        )
        raise UserError(
            f"{source} has {len(complete)} {kind} trajectories, fewer than "
            f"--num-expert-trajs {num_trajs}{fix}"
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


def sample_batch(
    tensors, batch_size, generator=None, keys=("observations", "actions", "next_observations")
):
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


# ---------------------------------------------------------------- logging, checkpoints
def metrics_row(line):
    """One line of metrics.jsonl as a dict with its "step"; None for a line a kill cut short."""
    try:
        row = json.loads(line)
    except ValueError:
        return None
    return row if isinstance(row, dict) and "step" in row else None


def read_metrics(run_dir):
    """metrics.jsonl of a run folder as {step: that step's rows merged}: a resumed run logs some
    steps twice (the last wins), and a killed one may have left a half-written last line
    (skipped). {} when there is none (run_dir None: a run not started)."""
    rows = {}
    path = os.path.join(run_dir, "metrics.jsonl") if run_dir else ""
    if os.path.isfile(path):
        with open(path) as f:
            for row in filter(None, map(metrics_row, f)):
                rows.setdefault(row["step"], {}).update(row)
    return rows


def dataset_tag(name):
    """A --dataset's short name in run folder and file names: a path's file
    stem, `:` and `/` as `_`."""
    return os.path.splitext(os.path.basename(name))[0].replace(":", "_").replace("/", "_")


def _logged_step(line):
    """The step of one metrics.jsonl row; inf for a line cut short by a kill (dropped on resume)."""
    row = metrics_row(line)
    return math.inf if row is None else row["step"]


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
        raise UserError(
            f"{run_dir} is in use by another process running this run; wait for it to end"
        )
    return fd


def run_dir_for(args, script, dataset=None):
    """<out>/<script>-<env>-<dataset>-s<seed>-<time>, created here; a resumed run keeps its folder.
    The name has a one-second clock, so two runs started together could pick the same one: the
    folder is made with an atomic mkdir, and a run that finds its name
    taken takes <name>-2, -3..."""
    if args.resume:
        return os.path.dirname(os.path.abspath(args.resume))
    tag = dataset_tag(dataset or args.dataset)
    name = os.path.join(
        args.out, f"{script}-{args.env}-{tag}-s{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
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
        raise UserError(
            f"--out {args.out}: cannot make the run folder ({e.strerror}); give a "
            "folder you can write"
        )


def save_checkpoint(path, state):
    """Atomic torch.save: a killed run never leaves a half-written checkpoint."""
    with atomic_write(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path, mmap=False):
    """The checkpoint at `path` (mmap: tensors left on disk until read)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except PermissionError:
        raise UserError(
            f"--resume {path}: permission denied; make it readable (chmod u+r) "
            "or copy the run folder"
        )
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
                f"loss {name} became non-finite at step {step}; stopping, the last checkpoint is "
                "kept (try a lower learning rate or another seed)"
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
            torch.as_tensor(v, dtype=torch.float32)
            .reshape(1)
            .to(self.sums.device if self.names else "cpu")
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
    state.update(
        step=step,
        generator=generator.get_state(),
        rng=rng_state(),
        device=generator.device.type,
        **extra,
    )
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


# ---------------------------------------------------------------- the batched linear layer
class EnsembleLinear(nn.Module):
    """`members` independent linear layers evaluated as one batched matmul
    (weights [members, in, out]). Used by the dynamics ensemble and by the critics (one member per
    Q head)."""

    def __init__(self, members, in_features, out_features):
        super().__init__()
        bound = 1 / math.sqrt(in_features)  # nn.Linear's default init, per member
        self.weight = nn.Parameter(
            torch.empty(members, in_features, out_features).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x, members=None):
        """x: [members, batch, in], or [batch, in] fed to every member. `members` (an index
        tensor) evaluates only those members, x then being [len(members), batch, in]."""
        weight, bias = (
            (self.weight, self.bias)
            if members is None
            else (self.weight[members], self.bias[members])
        )
        if x.dim() == 2:
            x = x.expand(weight.shape[0], -1, -1)
        return torch.baddbmm(bias, x, weight)
