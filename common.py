"""What the algorithm scripts share: the run around the algorithm.

The shared command-line flags and one-line error handling, the checks of a --resume, seeding
and device, expert-trajectory sampling, observation statistics, tensors and a device-resident
batch sampler, evaluation of a policy in the real environment and its IQM. Datasets come from
offline_data.py (readers, checks, the built-in dataset builder), a run's files (its folder,
logging and metrics.jsonl, checkpoints) from runlog.py; the names the scripts call as `common.X`
(load_dataset, UserError, ENV_IDS, make_env, Logger, save_training_state, ...) are
re-exported here, so a script imports only this module. The batched linear layer
(EnsembleLinear) is the critics' and the dynamics ensemble's; the ensemble itself,
algorithm code of irmirl.py and rmirl.py, is dynamics.py.
"""

import argparse
import importlib.util
import math
import os
import random
import re
import sys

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
from offline_data import array_fingerprint as array_fingerprint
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

# A run's files, re-exported the same way; check_resume reads the checkpoint and refuses
# other settings with them.
from runlog import RESUME_MAY_CHANGE as RESUME_MAY_CHANGE
from runlog import Logger as Logger
from runlog import RunningMeans as RunningMeans
from runlog import dataset_tag as dataset_tag
from runlog import load_checkpoint as load_checkpoint
from runlog import load_training_state as load_training_state
from runlog import read_metrics as read_metrics
from runlog import refuse_other_settings
from runlog import rng_state as rng_state
from runlog import run_dir_for as run_dir_for
from runlog import save_checkpoint as save_checkpoint
from runlog import save_training_state as save_training_state
from runlog import set_rng_state as set_rng_state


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
    # what the run recorded beside its flags (record_data) is no flag of a script
    recorded = {"data_sha256"}
    foreign = ", ".join(
        "--" + k.replace("_", "-") for k in sorted(set(saved) - set(given) - recorded)[:4]
    )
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


def record_data(args, **datasets):
    """args.data_sha256: the fingerprint (array_fingerprint) of each dataset the run loaded, by
    role (expert, suboptimal), so its args.json names the bytes it trained on and a resume
    refuses other ones (runlog.refuse_other_settings)."""
    args.data_sha256 = {role: array_fingerprint(d) for role, d in datasets.items()}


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
