"""What the five scripts share, in the one module they import: data, a run's files, evaluation,
and the dynamics ensemble of irmirl.py and rmirl.py.

Copy a script and this file into a folder and it runs on D4RL-layout files. Top to bottom:
- data: readers of D4RL-layout hdf5 files, Minari datasets on disk and the cache of built-in
  datasets (built by tools/datasets.py from the policy snapshots shipped in data/; imported only
  when a built-in dataset must be built), the checks every dataset passes, the normalised score;
- a run's files: its folder, metrics.jsonl + TensorBoard, atomic checkpoints, the random state,
  the training metrics' running means, what a --resume may change;
- the shared flags and one-line errors, seeding, device, expert trajectories, tensors on the
  device and a batch sampler, evaluation of a policy in the real environment (the one engine)
  and its IQM;
- MBPO's dynamics ensemble (paper Appendix C): its losses, pretraining with held-out early
  stopping and its cache, branched model rollouts and their ring buffer, its flags and the
  data of a model-based IRL run.
Nothing here imports from the scripts or tools/.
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
import socket
import sys
import time
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# ======================================== data: envs, files, D4RL / Minari / built-in datasets
ENV_IDS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}

BUILTIN_DATASETS = ("expert", "medium", "medium-replay", "medium-expert", "random")

# D4RL's reference returns (REF_MIN_SCORE, REF_MAX_SCORE in d4rl/infos.py), reported
# beside our own normalisation so numbers can be compared with papers.
D4RL_REF = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
}

D4RL_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")

DATA_DIR_ENV = "OFFLINE_IRL_DATA"


class UserError(Exception):
    """A mistake in the user's input: printed as one line, exit code 2, no traceback."""


class CorruptFile(UserError):
    """A file that is there and readable but whose bytes are not the HDF5 file it should be
    (cut short by a kill or a full disk, overwritten). A cached built-in one is rebuilt."""

    def __init__(self, path, reason):
        super().__init__(
            f"{path}: corrupt or truncated hdf5 file, or not HDF5 at all ({reason}); "
            "re-download or regenerate it"
        )
        self.reason = reason


# Temporaries are named <path>.tmp.<pid>.<host>: the host tells a folder shared between machines
# (a cluster's file system) which process a temporary belongs to.
_HOST = socket.gethostname()


@contextlib.contextmanager
def atomic_write(path):
    """Yield a temporary path beside `path`; it replaces `path` only if the block
    finishes, so a killed or failed write never leaves a file that looks complete.
    What a killed earlier writer left beside `path` is removed first."""
    remove_stale_temporaries(path)
    tmp = f"{path}.tmp.{os.getpid()}.{_HOST}"
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it runs, as another user
        return True
    return True


def remove_stale_temporaries(path):
    """Delete the temporaries of `path` whose writer, a process of this machine, is gone (killed
    during a checkpoint or dataset write, which no `finally` survives). Those of live processes
    and of other machines are left alone."""
    folder, prefix = os.path.dirname(os.path.abspath(path)), os.path.basename(path) + ".tmp."
    try:
        names = [n for n in os.listdir(folder) if n.startswith(prefix)]
    except OSError:
        return
    for name in names:
        # no host: written before temporaries named it
        pid, _, host = name[len(prefix) :].partition(".")
        if pid.isdigit() and host in ("", _HOST) and not _alive(int(pid)):
            with contextlib.suppress(OSError):
                os.remove(os.path.join(folder, name))


@contextlib.contextmanager
def file_lock(path, waiting):
    """An exclusive lock on `path`.lock (POSIX flock; elsewhere no lock), held for the block: two
    processes that would write `path` take turns. `waiting` is printed when the other has it."""
    try:
        import fcntl
    except ImportError:  # Windows
        yield
        return
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".lock", "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(waiting, file=sys.stderr, flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def folder_problem(path):
    """Why no run (or cache) folder can be made or written at `path`, or None when one can: the
    nearest part of `path` that exists must be a folder this process may write in."""
    existing = os.path.abspath(path)
    while not os.path.lexists(existing):
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        return f"{existing} is a file, not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable (permission denied or a read-only file system)"
    return None


def progress(total, initial, desc, disable=False):
    """The tqdm bar of every long loop (common.progress is this function)."""
    from tqdm import tqdm

    return tqdm(
        total=total, initial=initial, desc=desc, disable=disable, smoothing=0.05, dynamic_ncols=True
    )


# ---------------------------------------------------------------- environment
_mujoco_warning_handler = None  # set once; also keeps the callback alive for MuJoCo


def _route_mujoco_warnings():
    """gymnasium's HalfCheetah XML uses `settotalmass`, which MuJoCo 3 deprecates. Its
    C handler prints that notice to stderr for every env made (16 per vectorised
    build or evaluation) and appends it to MUJOCO_LOG.TXT in the user's working
    directory. That notice is dropped; every other MuJoCo warning becomes a Python
    RuntimeWarning, so nothing else is hidden."""
    global _mujoco_warning_handler
    if _mujoco_warning_handler is not None:
        return
    import warnings

    import mujoco

    def handler(message):
        if "settotalmass" not in message:
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)

    if hasattr(mujoco, "set_mju_user_warning"):
        mujoco.set_mju_user_warning(handler)
    _mujoco_warning_handler = handler


def make_env(env, seed=None):
    import gymnasium as gym

    if env not in ENV_IDS:
        raise UserError(f"unknown env {env!r}; choose one of: {', '.join(ENV_IDS)}")
    _route_mujoco_warnings()
    e = gym.make(ENV_IDS[env])
    if seed is not None:
        e.reset(seed=seed)
        e.action_space.seed(seed)
    return e


# ---------------------------------------------------------------- reading datasets
def data_dir(path=None):
    if path:
        return path
    if os.environ.get(DATA_DIR_ENV):
        return os.environ[DATA_DIR_ENV]
    return os.path.join(os.path.expanduser("~"), ".cache", "offline-irl")


def builtin_path(env, dataset, directory=None):
    return os.path.join(data_dir(directory), f"{env}-{dataset}-v1.hdf5")


def load_dataset(env, dataset, data_dir=None, progress=True):
    """Load `dataset` for `env` as a dict of numpy arrays with D4RL's keys.

    `dataset` is a built-in name (built from the shipped snapshots on first use
    and cached), a path to a D4RL-layout hdf5 file, or `minari:<dataset_id>`.
    `progress=False` (the scripts' --no-progress) builds without the bar, whose
    carriage-return updates would fill a log file.
    """
    if env not in ENV_IDS:
        raise UserError(f"unknown env {env!r}; choose one of: {', '.join(ENV_IDS)}")
    if dataset.startswith("minari:"):
        data = _load_minari(dataset[len("minari:") :])
        source = dataset
    elif dataset in BUILTIN_DATASETS:
        source = builtin_path(env, dataset, data_dir)
        data = _load_builtin(env, dataset, source, progress)
    elif dataset.endswith((".hdf5", ".h5")) or os.path.sep in dataset or os.path.exists(dataset):
        if os.path.isdir(dataset):
            raise UserError(
                f"{dataset} is a folder, not a dataset file; give a D4RL-layout .hdf5 file "
                f"or a built-in name ({', '.join(BUILTIN_DATASETS)})"
            )
        if not os.path.exists(dataset):
            raise UserError(
                f"dataset file {dataset} does not exist; give a D4RL-layout .hdf5 path "
                f"or a built-in name ({', '.join(BUILTIN_DATASETS)})"
            )
        if not os.path.isfile(dataset):
            raise UserError(
                f"{dataset} is not a regular file (a device, a pipe?); give a "
                "D4RL-layout .hdf5 file"
            )
        data = read_d4rl_hdf5(dataset)
        # our builder's files say which env they were rolled out in: walker2d and halfcheetah
        # data have the same dimensions, and only this tells them apart
        built_for = _built_for(dataset)
        if built_for not in (None, ENV_IDS[env]):
            raise UserError(
                f"{dataset} was built for {built_for}, not {ENV_IDS[env]}; is --env right?"
            )
        source = dataset
    else:
        raise UserError(
            f"unknown dataset {dataset!r}; use a built-in name ({', '.join(BUILTIN_DATASETS)}), "
            "a .hdf5 path, or minari:<id>"
        )
    check_dataset(data, env, source)
    return data


def _load_builtin(env, dataset, path, progress=True):
    """The cached built-in dataset at `path`, built first when it is missing or stale. The cache
    is ours to repair: a corrupt file is moved aside (one line on stderr) and rebuilt. Checking and
    building hold a lock on the file, so that two runs that need it build it once. A cache folder
    this process cannot write (one shared read-only, say) is read as it is."""
    remove_stale_temporaries(path)
    if not os.path.isfile(path):
        _check_buildable(env, dataset)  # before the lock: a refusal writes nothing
    unwritable = folder_problem(os.path.dirname(os.path.abspath(path)))
    lock = (
        contextlib.nullcontext()
        if unwritable
        else file_lock(path, f"waiting for another run building {path}")
    )
    with lock:
        aside, note = None, None
        builder = _builder()
        if builder and os.path.isfile(path) and not builder.built_is_current(env, dataset, path):
            note = (
                f"{path} was built from snapshots that no longer ship or under another simulator "
                f"than {builder.simulator()}; rebuilding it"
            )
        elif os.path.isfile(path):
            try:
                return read_d4rl_hdf5(path)
            except CorruptFile as e:
                aside = f"{path}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
                note = f"{path} is corrupt ({e.reason}); moved it aside to {aside}, rebuilding it"
        if unwritable:
            raise UserError(
                f"built-in dataset {path} cannot be built: {unwritable}; "
                f"give --data-dir (or ${DATA_DIR_ENV}) a writable folder"
            )
        _check_buildable(env, dataset)
        if aside:
            os.replace(path, aside)
        if note:
            print(note, file=sys.stderr, flush=True)
        builder.build_dataset(env, dataset, path, progress=progress)
        return read_d4rl_hdf5(path)


def _builder():
    """tools/datasets.py beside this file, imported when a built-in dataset is checked or built;
    None in a copy of a script and this file alone, which reads a cache as it is."""
    here = os.path.dirname(os.path.abspath(__file__))
    if not os.path.isfile(os.path.join(here, "tools", "datasets.py")):
        return None
    if here not in sys.path:
        sys.path.insert(0, here)
    from tools import datasets

    return datasets


def _check_buildable(env, dataset):
    if _builder() is None:
        raise UserError(
            f"built-in dataset {env}-{dataset} is not in the cache, and a copied script builds "
            "none: the builder is tools/datasets.py of the offline-irl repository (`python "
            f"tools/collect.py build --env {env} --dataset {dataset} --data-dir DIR` there, then "
            "--data-dir DIR here), or give --dataset/--expert-dataset a D4RL-layout .hdf5 file"
        )
    # `random` needs no policy, so it builds for every env
    if dataset != "random" and not has_snapshots(env):
        raise UserError(
            f"built-in dataset {env}-{dataset} is not built yet and no policy snapshots for "
            f"{env} ship in data/; pass a D4RL-layout file with --dataset/--expert-dataset "
            "PATH.hdf5 (see README, Data)"
        )


def read_d4rl_hdf5(path):
    """Read a D4RL-layout file. next_observations come from the file when present:
    D4RL's obs[i+1] shortcut is wrong at every episode end."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("observations", "actions", "rewards", "terminals") if k not in f]
            if missing:
                raise UserError(
                    f"{path}: not a D4RL-layout file, missing key(s) {', '.join(missing)}"
                )
            data = {k: _read_array(f, k, path) for k in D4RL_KEYS if k in f}
    except UserError:
        raise
    except (OSError, KeyError, ValueError, RuntimeError) as e:
        raise _unreadable(path, e)
    data.setdefault("timeouts", np.zeros(len(data["observations"]), dtype=bool))
    check_rows(data, path)  # before anything indexes one array with another's length
    if "next_observations" not in data:
        data = _drop_unknown_successors(data)
    return _canonical(data)


def _read_array(f, key, path):
    import h5py

    node = f[key]
    if (
        not isinstance(node, h5py.Dataset)
        or node.ndim == 0
        or not (node.dtype == bool or node.dtype.kind in "iuf")
    ):
        raise UserError(
            f"{path}: not a D4RL-layout file, {key} is not an array of numbers "
            "(one row per transition)"
        )
    return node[()]


def _unreadable(path, error):
    """The UserError of a file h5py cannot open or read: permissions and folders are named as
    such (and never called corrupt); anything else means its bytes are bad."""
    if isinstance(error, PermissionError):
        return UserError(
            f"{path}: permission denied; make it readable (chmod u+r) or copy it somewhere readable"
        )
    if isinstance(error, IsADirectoryError):
        return UserError(f"{path} is a folder, not a dataset file; give a D4RL-layout .hdf5 file")
    if isinstance(error, FileNotFoundError):
        return UserError(f"{path} does not exist")
    return CorruptFile(path, str(error).splitlines()[0] if str(error) else type(error).__name__)


def _built_for(path):
    """The env id our builder (or tools/collect.py) recorded in the file's metadata, or None."""
    import h5py

    with contextlib.suppress(OSError, KeyError, ValueError, TypeError), h5py.File(path, "r") as f:
        value = f["metadata/env_id"][()]
        return value.decode() if isinstance(value, bytes) else str(value)
    return None


def _drop_unknown_successors(data):
    """Files without next_observations: obs[i+1] is the successor inside an episode,
    but at an episode's last row it is the *next* episode's first state (D4RL's
    shortcut gets this wrong). Those rows are dropped; the row before each
    becomes the episode's end (a timeout, since its successor is a real state)."""
    obs = np.asarray(data["observations"])
    flagged = np.asarray(data["terminals"], bool).reshape(-1) | np.asarray(
        data["timeouts"], bool
    ).reshape(-1)
    keep = ~flagged
    keep[-1] = False  # the last row has no successor at all; an unflagged tail stays incomplete
    timeouts = np.asarray(data["timeouts"], bool).reshape(-1).copy()
    prev = np.flatnonzero(flagged) - 1
    prev = prev[(prev >= 0) & keep[np.maximum(prev, 0)]]
    timeouts[prev] = True
    nxt = np.empty_like(obs)
    nxt[:-1] = obs[1:]
    nxt[-1] = obs[-1]
    out = {
        k: np.asarray(v)[keep]
        for k, v in data.items()
        if k in ("observations", "actions", "rewards")
    }
    out.update(
        next_observations=nxt[keep],
        terminals=np.zeros(int(keep.sum()), bool),
        timeouts=timeouts[keep],
    )
    return out


def _canonical(data):
    return {
        "observations": np.asarray(data["observations"], np.float32),
        "actions": np.asarray(data["actions"], np.float32),
        "rewards": np.asarray(data["rewards"], np.float32).reshape(-1),
        "next_observations": np.asarray(data["next_observations"], np.float32),
        "terminals": np.asarray(data["terminals"]).reshape(-1).astype(bool),
        "timeouts": np.asarray(data["timeouts"]).reshape(-1).astype(bool),
    }


def check_rows(data, source):
    """Every array has one row per transition (and there is at least one)."""
    n = len(data["observations"])
    if n == 0:
        raise UserError(f"{source}: dataset is empty")
    for k, v in data.items():
        if len(v) != n:
            raise UserError(
                f"{source}: key {k} has {len(v)} rows, observations has {n}; the arrays must align"
            )


# D4RL's and Minari's files hold actions clipped to the bounds, a float's
# round-off past them at most
ACTION_BOUND_TOLERANCE = 1e-3  # of the half-width of each action dimension's range


def check_dataset(data, env, source):
    check_rows({k: data[k] for k in D4RL_KEYS}, source)
    n = len(data["observations"])
    obs_dim, act_dim, low, high = _env_spaces(env)
    if data["observations"].shape[1:] != (obs_dim,) or data["actions"].shape[1:] != (act_dim,):
        raise UserError(
            f"{source}: observation/action dims "
            f"{data['observations'].shape[1:]}/{data['actions'].shape[1:]} do not match "
            f"{ENV_IDS[env]} ({obs_dim},)/({act_dim},); is --env right?"
        )
    bad = ~(
        np.isfinite(data["observations"]).all(1)
        & np.isfinite(data["actions"]).all(1)
        & np.isfinite(data["next_observations"]).all(1)
        & np.isfinite(data["rewards"])
    )
    if bad.any():
        raise UserError(
            f"{source}: {int(bad.sum())} of {n} rows contain NaN or inf; "
            f"clean the file (first bad row {int(np.flatnonzero(bad)[0])})"
        )
    # the policies squash into the bounds: an action outside them was recorded in other units
    # (unnormalised torques, another env) and would be clamped in silence
    slack = ACTION_BOUND_TOLERANCE * (high - low) / 2
    outside = ((data["actions"] < low - slack) | (data["actions"] > high + slack)).any(1)
    if outside.any():
        raise UserError(
            f"{source}: {int(outside.sum())} of {n} rows have actions outside "
            f"{ENV_IDS[env]}'s bounds [{low.min():g}, {high.max():g}] (max |action| "
            f"{float(np.abs(data['actions']).max()):g}); rescale the actions into the "
            "bounds, or is --env right?"
        )


_SPACES = {}


def _env_spaces(env):
    """(obs_dim, act_dim, action low, action high) of `env`."""
    if env not in _SPACES:
        e = make_env(env)
        space = e.action_space
        _SPACES[env] = (
            e.observation_space.shape[0],
            space.shape[0],
            space.low.copy(),
            space.high.copy(),
        )
        e.close()
    return _SPACES[env]


def array_fingerprint(data):
    """sha256 of a dataset's D4RL arrays as loaded (observations, actions, rewards, next
    observations, terminals, timeouts; each in its canonical dtype, with its name and shape):
    two files with the same fingerprint hold the same data, whatever else they store. Runs
    record it (args.json) so that a rebuilt dataset that came out other bytes shows."""
    h = hashlib.sha256()
    for key in D4RL_KEYS:
        kind = np.bool_ if key in ("terminals", "timeouts") else np.float32
        a = np.ascontiguousarray(np.asarray(data[key], kind))
        h.update(f"{key}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _load_minari(dataset_id):
    """Read a Minari dataset from disk (never downloads) into D4RL's flat layout.

    Minari's on-disk format is plain hdf5 (one `episode_<i>` group per episode,
    T+1 observations for T steps), so h5py reads it; the `minari` package itself
    (the optional extra) is only needed to download datasets elsewhere."""
    root = os.environ.get(
        "MINARI_DATASETS_PATH", os.path.join(os.path.expanduser("~"), ".minari", "datasets")
    )
    path = os.path.join(root, *dataset_id.split("/"), "data", "main_data.hdf5")
    if not os.path.isfile(path):
        raise UserError(
            f"minari dataset {dataset_id} is not on disk ({path}); download it where there is "
            f"internet (pip install minari; minari download {dataset_id}) and copy it there, or "
            "set MINARI_DATASETS_PATH"
        )
    import h5py

    parts = {k: [] for k in D4RL_KEYS}
    try:
        with h5py.File(path, "r") as f:
            names = sorted(
                (k for k in f if k.startswith("episode_")), key=lambda s: int(s.split("_")[1])
            )
            for name in names:
                ep = f[name]
                obs = ep["observations"][()]  # T+1 observations for T steps
                T = len(ep["actions"])
                term = ep["terminations"][()].astype(bool)
                trunc = ep["truncations"][()].astype(bool)
                parts["observations"].append(obs[:T])
                parts["next_observations"].append(obs[1 : T + 1])
                parts["actions"].append(ep["actions"][()])
                parts["rewards"].append(ep["rewards"][()])
                parts["terminals"].append(term)
                # an episode that stopped for neither reason still ends here
                trunc = trunc.copy()
                trunc[-1] = trunc[-1] or not term[-1]
                parts["timeouts"].append(trunc)
    except KeyError as e:
        raise UserError(
            f"{path}: not a Minari dataset (missing {e}); download it again with `minari download`"
        )
    except (OSError, ValueError) as e:
        raise _unreadable(path, e)
    if not parts["observations"]:
        raise UserError(f"{path}: minari dataset has no episodes")
    return _canonical({k: np.concatenate(v) for k, v in parts.items()})


# ---------------------------------------------------------------- trajectories, scores
def split_trajectories(data):
    """(start, end) index pairs of episodes, split on terminals | timeouts.
    A trailing run without either flag is returned too, marked incomplete."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    starts = np.concatenate([[0], ends[:-1] + 1]) if len(ends) else np.zeros(0, int)
    episodes = [(int(s), int(e) + 1, True) for s, e in zip(starts, ends)]
    n = len(data["observations"])
    last = episodes[-1][1] if episodes else 0
    if last < n:
        episodes.append((last, n, False))
    return episodes


def reference_returns(env):
    """(random, expert) mean returns used for eval/normalized_score.

    The built-in datasets store their own measured references (as Minari does);
    without them we fall back to D4RL's published ones."""
    ref = shipped_reference_returns(env)
    return D4RL_REF[env] if ref is None else ref


def normalized_score(env, returns, reference=None):
    low, high = reference_returns(env) if reference is None else reference
    return 100.0 * (np.asarray(returns, np.float64) - low) / (high - low)


# ---------------------------------------------------------------- shipped snapshots
# The repository ships, per env, data/<env>/manifest.json and the actor snapshots it
# names; an env var (or, in tests, this constant) points elsewhere.
DATA_ROOT = os.environ.get("OFFLINE_IRL_SNAPSHOTS") or os.path.join(
    os.path.dirname(os.path.abspath(__file__)), "data"
)

MANIFEST_FORMAT = "irl-snapshots-v1"


def snapshot_dir(env):
    return os.path.join(DATA_ROOT, env)


def read_manifest(env):
    """The shipped manifest of `env`, or None when nothing ships for it."""
    path = os.path.join(snapshot_dir(env), "manifest.json")
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            manifest = json.load(f)
    except (OSError, ValueError) as e:
        raise UserError(
            f"{path} is unreadable ({e}); restore it from git or re-run `tools/collect.py ship`"
        )
    if manifest.get("format") != MANIFEST_FORMAT:
        raise UserError(
            f"{path}: format {manifest.get('format')!r} is not {MANIFEST_FORMAT}; "
            "re-run `tools/collect.py ship`"
        )
    return manifest


def has_snapshots(env):
    return read_manifest(env) is not None


def shipped_reference_returns(env):
    """(random, expert) mean returns measured when the snapshots were shipped, or None."""
    manifest = read_manifest(env)
    if manifest is None:
        return None
    ref = manifest["reference"]
    return ref["random_return_mean"], ref["expert_return_mean"]


# ======================================== a run's files


# -------------------------------------------------------------- the run folder, its log and metrics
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


# ------------------------------------------------------ checkpoints, random state, training metrics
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
    every few hundred steps logs the speed a full-length run trains at (tools/sweep.py prices
    the full Table 1 with it)."""

    def __init__(self, start_step=0):
        self.names, self.sums, self.count, self.latest = None, None, 0, {}
        self.t0, self.t0_step = time.perf_counter(), start_step

    def start(self, step):
        """The clock of updates/s starts now, at `step` (0, or the step a resume continues)."""
        self.t0, self.t0_step = time.perf_counter(), step

    def add(self, metrics):
        values = torch.stack([v.detach() for v in metrics.values()])
        if self.names is None:
            self.names, self.sums = list(metrics), torch.zeros_like(values)
        elif self.sums.device != values.device:  # restored from a checkpoint (on the CPU)
            self.sums = self.sums.to(values.device)
        self.sums += values
        self.count += 1

    def state_dict(self):
        """What a checkpoint keeps so that a resumed run logs the rows the uninterrupted one
        does: the sums and count of the open log period and the last value of each periodic
        metric (an adversarial phase's losses are logged until the next phase)."""
        return {"names": self.names, "sums": self.sums, "count": self.count,
                "latest": dict(self.latest)}  # fmt: skip

    def load_state_dict(self, state):
        self.names, self.sums, self.count = state["names"], state["sums"], state["count"]
        self.latest = dict(state["latest"])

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


# ---------------------------------------------------------------- what a resume may change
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
    arguments) than in `saved` (the checkpoint's); `flag` names a flag from its dest. Data: the
    fingerprints of the datasets loaded (data_sha256) must be the checkpoint's, so that another
    file under the same name, or a dataset rebuilt to other bytes, is refused."""
    other = {
        role: (sha, given.get("data_sha256", {}).get(role))
        for role, sha in (saved.get("data_sha256") or {}).items()
        if "data_sha256" in given and given["data_sha256"].get(role) != sha
    }
    if other:
        diff = "; ".join(
            f"{role} sha256 {a[:12]}, now {(b or 'none')[:12]}" for role, (a, b) in other.items()
        )
        raise UserError(
            f"--resume {path}: the run trained on other data ({diff}); resume it on the dataset "
            "files it trained on (args.json in its folder names them and their data_sha256)"
        )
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


# ---------------------------------------------------------------- training state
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
            if isinstance(m, RunningMeans) and name not in ckpt:
                continue  # a checkpoint from before the metrics travelled with it
            m.load_state_dict(ckpt[name])
        generator.set_state(ckpt["generator"])
    except (KeyError, RuntimeError, ValueError) as e:
        raise UserError(
            f"--resume {path}: the checkpoint does not fit this script and these flags "
            f"({str(e).splitlines()[0][:200]}); resume with the flags of the run that wrote it"
        )
    set_rng_state(ckpt["rng"])
    return ckpt["step"]


# ======================================== flags, seeds, data on the device, evaluation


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
        self.checks, self.run_checks, self.presets = [], [], {}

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

    def add_preset(self, group, flag, values, help):
        """`flag` sets the flags of `values` ({dest: value}) at once; one also given on the
        command line keeps what it is given there."""
        self.presets[group.add_argument(flag, action="store_true", help=help).dest] = values

    def _parse(self, args, checks):
        parsed = super().parse_args(args)
        preset = {k: v for dest, kv in self.presets.items() if getattr(parsed, dest)
                  for k, v in kv.items()}  # fmt: skip
        if preset:  # argparse fills in defaults only where the namespace has no value yet
            parsed = super().parse_args(args, argparse.Namespace(**preset))
        for check in checks:
            check(self, parsed)
        return parsed

    def parse_args(self, args=None, namespace=None):
        return self._parse(args, self.run_checks + self.checks)

    def parse_flags(self, args):
        """parse_args without the run checks: the flags and how they fit together, as
        tools/sweep.py checks a run it starts later, maybe on another machine, which checks its
        own disk then."""
        return self._parse(args, self.checks)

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
    refuses other ones (refuse_other_settings)."""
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
    """The one evaluation engine: `episodes` episodes at once (one batched policy call per step),
    env i reset with seed + i.

    `policy(obs_tensor) -> action tensor` gets observations normalised with (obs_mean, obs_std),
    or raw ones when they are None. The scripts' evaluations act deterministically; the measured
    returns of a shipped snapshot (tools/datasets.py) sample, as the datasets do. Returns a dict
    with per-episode `returns`, `normalized` (our reference) and `d4rl_normalized` (D4RL's)."""
    envs = [make_env(env) for _ in range(episodes)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    alive = np.ones(episodes, bool)
    returns = np.zeros(episodes)
    mean = torch.as_tensor(0.0 if obs_mean is None else obs_mean, device=device)
    std = torch.as_tensor(1.0 if obs_std is None else obs_std, device=device)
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


# ---------------------------------------------------------------- the run around the algorithm
def train(
    script, args, run, modules, step, evaluate, flush=None, model=None, pretrain=None, dataset=None,
    phases=(),
):  # fmt: skip
    """Every script's main around its algorithm: a run started, or resumed from --resume (then
    `modules`, each a state_dict holder by name, RunningMeans "metrics" included, come from the
    checkpoint), `pretrain()` before a fresh run (its metrics are the first row), the run folder
    and its log; then for steps 1..--total-steps, `step(i)` (the algorithm's iteration), every
    --log-every steps `flush(i)` (default: the means' flush, the one host sync of the period),
    every --eval-every steps `evaluate(episodes, i)`, every --checkpoint-every steps (default:
    each evaluation) the checkpoint; the final evaluation over --final-eval-episodes, and with
    --save-model the dict `model()` as model.pt. Evaluation and checkpoints stay out of
    updates/s. Returns the final row. With --benchmark N: updates/s of `step` and `phases`
    (benchmark), nothing written."""
    if args.benchmark:
        return benchmark(script, run, args, step, phases)
    means = modules["metrics"]
    flush = flush or means.flush
    start_step, first_row = 0, None
    if args.resume:
        start_step = load_training_state(args.resume, modules, run.generator, args)
    elif pretrain is not None:
        first_row = pretrain()
    run_dir = run_dir_for(args, script, dataset)  # named after --dataset unless `dataset` is given
    logger = Logger(run_dir, args, args.track, start_step)
    if first_row:
        logger.log(first_row, 0)
    checkpoint_every = args.checkpoint_every or args.eval_every
    saved = {"obs_mean": run.obs_mean, "obs_std": run.obs_std, "args": vars(args)}
    bar, logged = (
        progress(args.total_steps, start_step, f"{script} {args.env}", args.no_progress),
        {},
    )
    means.start(start_step)
    for i in range(start_step + 1, args.total_steps + 1):
        step(i)
        if i % args.log_every == 0 or i == args.total_steps:
            logged = flush(i)
            logger.log(logged, i)
        if i % args.eval_every == 0 and i != args.total_steps:
            with means.paused():
                result = evaluate(args.eval_episodes, i)
                logger.log(result, i)
                bar.set_postfix(score=f"{result['eval/normalized_score']:.1f}", refresh=False)
        if i % checkpoint_every == 0 or i == args.total_steps:
            with means.paused():
                path = os.path.join(run_dir, "checkpoint.pt")
                save_training_state(path, i, modules, run.generator, **saved)
        bar.update(1)
    bar.close()
    # the final evaluation: the IQM over --final-eval-episodes (paper: 30)
    final = logged | evaluate(args.final_eval_episodes, args.total_steps)
    logger.log(final, args.total_steps)
    logger.close()
    if args.save_model and model is not None:
        save_checkpoint(os.path.join(run_dir, "model.pt"), {**model(), **saved})
    print(
        f"{script} {args.env}: final normalized score (IQM of {args.final_eval_episodes} "
        f"episodes) {final['eval/normalized_score']:.1f}, mean return "
        f"{final['eval/return']:.1f}, run folder {run_dir}"
    )
    return final


def pretraining_metrics(info):
    """The first row of a model-based run: its pretraining's epochs and the elites' held-out
    error (what pretrain_dynamics returned)."""
    elites_mse = np.array(info["holdout_mse"])[info["elites"]].mean()
    return {"dynamics/pretrain_epochs": info["epochs"], "dynamics/holdout_mse_elites": elites_mse}


# ---------------------------------------------------------------- speed: --benchmark, --compile
def benchmark(script, run, args, step, phases=()):
    """--benchmark N of every script: updates/s of N calls of `step(i)`, i = 1..N (the training
    step main runs, its periodic phases included at their periods), after a 50-step warm-up; then
    each of `phases`, (name, key, period, fn), run once alone and amortised over its period; the
    rest of a step is the update. The networks are untrained (throughput does not depend on what
    they have learnt), so a script skips its pretraining. Nothing is written."""

    def timed(fn):
        start = time.perf_counter()
        fn()
        if run.device.type == "cuda":
            torch.cuda.synchronize()  # the clock stops when the queued device work is done
        return time.perf_counter() - start

    def steps(n):
        for i in range(1, n + 1):
            step(i)

    timed(lambda: steps(50))  # warm-up: first rollout, allocator, thread pool
    ups = args.benchmark / timed(lambda: steps(args.benchmark))
    alone = [(name, key, period, timed(fn)) for name, key, period, fn in phases]
    update = 1 / ups - sum(t / period for _, _, period, t in alone)
    every = "".join(f"; {name} every {period}" for name, _, period, _ in alone)
    print(
        f"{script} benchmark {args.env}: {ups:.1f} updates/s over {args.benchmark} steps "
        f"({args.threads} threads, {run.device}{every})"
    )
    if alone:
        print(
            f"  update {1000 * update:.1f} ms; "
            + "; ".join(f"{n} {t:.2f} s = {1000 * t / p:.1f} ms/step" for n, _, p, t in alone)
        )
    return (
        {"charts/updates_per_second": ups}
        | ({"benchmark/update_ms": 1000 * update} if alone else {})
        | {f"benchmark/{key}_ms_per_step": 1000 * t / p for _, key, p, t in alone}
    )


def optimizer_step(optimizer, loss, params, max_grad_norm=0.0):
    """zero_grad, backward into `params` only, gradient-norm clip (0 = off), step. Returns the
    norm before the clip, for logging: clip_grad_norm_ computes it in one foreach pass, and
    with the clip off (max norm inf) it scales by exactly 1."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward(inputs=params)
    norm = torch.nn.utils.clip_grad_norm_(params, max_grad_norm or math.inf, foreach=True)
    optimizer.step()
    return norm


def critic_with_input_grad(critic, obs, act, rows):
    """(Q [heads, batch], dQ/d(s,a) [heads, rows, obs+act dims] of each head at the first
    `rows` rows): backpropagation written forward through the critic's SiLU layers, with
    silu'(h) = s (1 + h (1 - s)), s = sigmoid(h). It equals autograd.grad(create_graph=True)
    (tests), but its graph is first-order, which torch.compile can trace and fuse (--compile);
    a double backward it refuses."""
    x = torch.cat([obs, act], -1)
    slopes = []
    for layer in critic.layers[:-1]:
        h = layer(x)
        x = F.silu(h)
        s = torch.sigmoid(h[..., :rows, :])
        slopes.append(s * (1 + h[..., :rows, :] * (1 - s)))
    last = critic.layers[-1]
    grad = last.weight.transpose(1, 2) * slopes[-1]  # dQ/dh of the last hidden layer
    for layer, slope in zip(critic.layers[-2:0:-1], slopes[-2::-1]):
        grad = torch.bmm(grad, layer.weight.transpose(1, 2)) * slope
    return last(x).squeeze(-1), torch.bmm(grad, critic.layers[0].weight.transpose(1, 2))


def penalty_is_backpropagated(norm, target, compiling):
    """Whether the hinge penalty's double backward runs this step. The hinge and its gradient
    are exactly zero until some row's ||dQ/d(s,a)||_inf passes the target (the gradient norms
    stay below it in most steps of the hopper, halfcheetah and walker2d runs of results/), so
    leaving it out of the loss then changes no parameter gradient by a single bit, and saves
    the double backward (~40% of the critic step's matmul work, docs/irmirl.md). Deciding needs
    the norm on the host: free on a CPU, a stall of the queue on an accelerator and a graph break
    under torch.compile, which therefore always backpropagate it."""
    if compiling or norm.device.type != "cpu":
        return True
    return bool((norm.detach() > target).any())


COMPILE_MODES = ("off", "default", "reduce-overhead", "max-autotune")
_COMPILED = {}


def compiled(fn, mode="off"):
    """`fn` itself (mode "off", --compile's default), or its torch.compile'd form in `mode`,
    built once per function and mode. Looked up at every call, so a test that replaces `fn` sees
    its replacement run. Static shapes: a training run's batches never change size, and dynamic
    ones break randn."""
    if mode == "off":
        return fn
    if (fn, mode) not in _COMPILED:
        _COMPILED[fn, mode] = torch.compile(
            fn, mode=None if mode == "default" else mode, dynamic=False
        )
    return _COMPILED[fn, mode]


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


# ======================================== the dynamics ensemble (irmirl.py, rmirl.py)

# penalty on the learned log-variance bounds: the authors' release uses 0.001 (MBPO's code 0.01)
LOGVAR_BOUND_WEIGHT = 1e-3

# MBPO's per-layer L2 on the weights, input layer to output layer, as the authors' release sets it
# (its output layer 7.5e-5, not MBPO's 1e-4) and applies it: a loss term, inside the gradient clip
DYNAMICS_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5)

# initial learned log-variance bounds: the release's log(0.04^2) and log(1.6^2). Its targets are
# normalised-unit deltas, ours standardised ones (unit variance per dimension): the bounds start
# looser than they need, and are learned either way
LOGVAR_BOUNDS_INIT = (math.log(0.04**2), math.log(1.6**2))

# the saved model's format, part of its cache key: v2 (2026-12-18) is the release's decay and
# bounds, so a model pretrained under the old loss is not loaded as if it were one of these; v3
# (2026-12-24) draws the model's weights and pretraining from the seed alone (pretrain_dynamics):
# a v2 file's weights depend on which script pretrained it
DYNAMICS_FORMAT = "offline-irl-dynamics-v3"


class DynamicsEnsemble(nn.Module):
    """Each member predicts a diagonal Gaussian over the standardised change of the
    normalised observation: z = (s' - s - delta_mean) / delta_std."""

    def __init__(self, obs_dim, act_dim, members=7, elites=5, hidden=200, layers=3):
        super().__init__()
        if not 0 < elites <= members:
            raise UserError(f"--num-elites must be in [1, --num-members={members}], got {elites}")
        dims = [obs_dim + act_dim] + [hidden] * layers + [2 * obs_dim]
        if len(dims) - 1 != len(DYNAMICS_WEIGHT_DECAYS):
            raise ValueError(
                "MBPO's weight decays are given for "
                f"{len(DYNAMICS_WEIGHT_DECAYS) - 1} hidden layers"
            )
        self.layers = nn.ModuleList(
            EnsembleLinear(members, i, o) for i, o in zip(dims[:-1], dims[1:])
        )
        self.min_logvar = nn.Parameter(torch.full((obs_dim,), LOGVAR_BOUNDS_INIT[0]))
        self.max_logvar = nn.Parameter(torch.full((obs_dim,), LOGVAR_BOUNDS_INIT[1]))
        self.register_buffer("delta_mean", torch.zeros(obs_dim))
        self.register_buffer("delta_std", torch.ones(obs_dim))
        self.register_buffer("elites", torch.arange(elites))

    @torch.no_grad()
    def reset_parameters(self):
        """The weights and bounds a fresh ensemble has (EnsembleLinear's init, nn.Linear's
        default per member), drawn from the current torch RNG."""
        for layer in self.layers:
            bound = 1 / math.sqrt(layer.weight.shape[1])
            layer.weight.uniform_(-bound, bound)
            layer.bias.uniform_(-bound, bound)
        self.min_logvar.fill_(LOGVAR_BOUNDS_INIT[0])
        self.max_logvar.fill_(LOGVAR_BOUNDS_INIT[1])
        self.delta_mean.zero_()
        self.delta_std.fill_(1.0)
        self.elites.copy_(torch.arange(self.elites.numel()))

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
        return sum(
            c * layer.weight.pow(2).sum() / 2
            for layer, c in zip(self.layers, DYNAMICS_WEIGHT_DECAYS)
        )

    @torch.no_grad()
    def fit_delta(self, delta):
        """delta_mean and delta_std, the standardisation of the model's targets, from the
        observed changes `delta` [rows, obs_dim]."""
        self.delta_mean.copy_(delta.mean(0))
        self.delta_std.copy_(delta.std(0).clamp_min(1e-6))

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
        # pad by repeating rows; their results are dropped
        rows = torch.cat([perm, perm[: per * k - n]])
        # the short last share lands on a random elite
        members = self.elites[torch.randperm(k, device=obs.device)]
        mean, logvar = self(obs[rows].view(k, per, -1), act[rows].view(k, per, -1), members)
        z = (mean + torch.randn_like(mean) * (0.5 * logvar).exp()).reshape(k * per, -1)[:n]
        out = torch.empty_like(obs)
        out[perm] = z
        return self.next_obs(obs, out)


def dynamics_nll(
    mean, logvar, target, max_logvar, min_logvar, reduce="sum", bound_weight=LOGVAR_BOUND_WEIGHT
):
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
    log_density = -0.5 * (
        (target - mean).pow(2) * torch.exp(-logvar) + logvar + math.log(2 * math.pi)
    ).sum(-1)
    return torch.logsumexp(log_density, 0) - math.log(elites.numel())


def batches_of_shuffles(rows, members, batch_size):
    """Endless minibatches of `rows` indices, [members, <= batch_size]: every member walks through
    its own shuffle of the rows (independent orders), and a fresh shuffle
    starts when one is used up."""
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
        raise UserError(
            f"only {n} transitions for the dynamics model; need more than {batch_size + n_hold}"
        )
    perm = torch.randperm(n, device=obs.device)
    hold, train = perm[:n_hold], perm[n_hold:]
    model.fit_delta((next_obs - obs)[train])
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
                group["lr"] = final_lr + 0.5 * (lr - final_lr) * (
                    1 + math.cos(math.pi * epoch / max_epochs)
                )
        for _ in range(steps):
            idx = next(passes)
            mean, logvar = model(obs[idx], act[idx])
            # the release's per-member mean: with Adam the NLL's scale cancels, but not its ratio
            # to the decay term (a sum over members would weaken the decay 7-fold)
            loss = dynamics_nll(
                mean, logvar, target[idx], model.max_logvar, model.min_logvar, "mean"
            )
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
        seconds, elite_mse = (
            time.perf_counter() - start,
            best_mse.sort().values[:elites].mean().item(),
        )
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
def model_rollout(
    model, policy, start_states, batch_size, horizon, obs_limit=30.0, terminal_fn=None
):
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


def mixed_start_states(expert_obs, subopt_obs, n, expert_ratio, mode="paper"):
    """n draws from D^ES_kappa (Appendix B.3). Paper: each one an expert state with
    probability kappa (--expert-ratio), otherwise a suboptimal state. Release: floor(n kappa)
    expert states, the rest uniform over D^E U D^S, so that even kappa = 0 starts a share
    |D^E| / (|D^E| + |D^S|) of the rollouts from expert states. Uniform within each set."""
    device, n_e, n_s = expert_obs.device, expert_obs.shape[0], subopt_obs.shape[0]
    if mode == "paper":
        from_expert = torch.rand(n, device=device) < expert_ratio
    else:
        forced = torch.arange(n, device=device) < int(n * expert_ratio)
        from_expert = forced | (torch.randint(0, n_e + n_s, (n,), device=device) < n_e)
    e = expert_obs[torch.randint(0, n_e, (n,), device=device)]
    s = subopt_obs[torch.randint(0, n_s, (n,), device=device)]
    return torch.where(from_expert[:, None], e, s)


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
        idx = torch.randint(
            0,
            self.size,
            (batch_size,),
            device=self.data["observations"].device,
            generator=generator,
        )
        return {k: v[idx] for k, v in self.data.items()}

    def state_dict(self):
        return {
            "size": self.size,
            "ptr": self.ptr,
            **{k: v[: self.size].clone() for k, v in self.data.items()},
        }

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
                f"--dynamics-path {path}: cannot read dynamics model ({str(e).splitlines()[0]}); "
                "delete it to retrain"
            )
        if not isinstance(saved, dict) or saved.get("format") != DYNAMICS_FORMAT:
            theirs = saved.get("format") if isinstance(saved, dict) else type(saved).__name__
            raise UserError(
                f"--dynamics-path {path} is no dynamics model of this format ({theirs!r}, not "
                f"{DYNAMICS_FORMAT}); delete it to retrain (the release's model.p: convert it "
                "with tools/bench/release_model.py)"
            )
        if saved.get("fingerprint") != fingerprint:
            raise UserError(
                f"{path} holds a dynamics model trained on other data or settings "
                f"({saved.get('config')}); delete it or give another --dynamics-path"
            )
        model.load_state_dict(saved["state_dict"])
        return {"loaded": path, **saved["info"]}
    info = train_dynamics(model, obs, act, next_obs, **train_kwargs)
    save_dynamics(path, model, config, fingerprint, info)
    return {"saved": path, **info}


def save_dynamics(path, model, config, fingerprint, info):
    """The cache file of a pretrained model (atomic): what _load_or_pretrain loads for a run whose
    key is `fingerprint`, and `info`, its pretraining's diagnostics."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    save_checkpoint(path, {"format": DYNAMICS_FORMAT, "fingerprint": fingerprint, "config": config,
                           "state_dict": model.state_dict(), "info": info})  # fmt: skip


def add_dynamics_args(parser):
    """Flags of the dynamics ensemble shared by irmirl.py and rmirl.py: one vocabulary, one set
    of defaults, and so one pretraining cache key, so that both scripts load the same model;
    and their checks (the cache folder before a run, --num-elites against --num-members)."""
    g = parser.add_argument_group(
        "dynamics ensemble: pretraining (Appendix C; shared with rmirl.py/irmirl.py)"
    )
    # fmt: off
    g.add_argument("--num-members", type=POSITIVE_INT, default=7, help="ensemble members")
    g.add_argument("--num-elites", type=POSITIVE_INT, default=5,
                   help="members kept by held-out error")
    g.add_argument("--dynamics-path", default=None,
                   help="load the pretrained ensemble from this file, "
                   "or pretrain and save it there")
    g.add_argument("--dynamics-pretrain-lr", type=POSITIVE_FLOAT, default=6e-3,
                   help="Adam learning rate of supervised pretraining "
                   "(docs/irmirl.md: measured choice)")
    g.add_argument("--dynamics-final-lr", type=POSITIVE_FLOAT, default=None,
                   help="cosine-anneal the pretraining learning rate to this over "
                   "--dynamics-max-epochs (default: constant; measured worse at 60 "
                   "epochs, docs/irmirl.md)")
    g.add_argument("--dynamics-batch-size", type=POSITIVE_INT, default=256,
                   help="pretraining minibatch per member")
    g.add_argument("--dynamics-patience", type=POSITIVE_INT, default=5,
                   help="stop pretraining after N epochs without a >1%% held-out gain")
    # a budget of gradient steps, not of passes: the same cost for 100k rows or 2M (docs/irmirl.md)
    g.add_argument("--dynamics-epoch-steps", type=NON_NEGATIVE_INT, default=1000,
                   help="gradient steps per pretraining epoch, between held-out checks (0 = one "
                   "pass over the rows, MBPO's epoch)")
    g.add_argument("--dynamics-max-epochs", type=POSITIVE_INT, default=20,
                   help="cap on pretraining epochs, the length of the annealing "
                   "(release: 500 passes)")
    g.add_argument("--dynamics-time-budget", type=POSITIVE_FLOAT, default=None,
                   help="stop pretraining after this many seconds, keeping the best members so far")
    g.add_argument("--no-dynamics-expert-data", dest="dynamics_expert_data", action="store_false",
                   help="train the model on suboptimal data only (Appendix C adds the "
                   "expert trajectories)")
    g.add_argument("--max-suboptimal", type=POSITIVE_INT, default=1_000_000,
                   help="at most this many suboptimal transitions (random subset)")
    # fmt: on
    parser.run_checks.append(check_dynamics_cache)
    parser.checks.append(check_dynamics_args)
    return g


def add_model_args(parser, rollout_length, adv_steps):
    """The flags of model rollouts and of the adversarial model update that irmirl.py and
    rmirl.py share (one vocabulary; the two scripts' defaults differ in `rollout_length` and
    `adv_steps`). Returns the two groups, for each script's own flags."""
    # fmt: off
    rollouts = parser.add_argument_group("model rollouts (Table 2, Appendix C)")
    rollouts.add_argument("--rollout-batch-size", type=POSITIVE_INT, default=5000,
                          help="start states per rollout refresh")
    rollouts.add_argument("--rollout-length", type=POSITIVE_INT, default=rollout_length,
                          help="model steps per rollout")
    rollouts.add_argument("--rollout-every", type=POSITIVE_INT, default=250,
                          help="refresh the rollout buffer every N steps")
    rollouts.add_argument("--rollout-buffer-size", type=POSITIVE_INT, default=1_000_000,
                          help="rollout transitions kept, first in first out (release: 1M)")
    rollouts.add_argument("--obs-limit", type=POSITIVE_FLOAT, default=30.0,
                          help="stop a rollout once any normalised |obs| > this, restart the row")
    adversarial = parser.add_argument_group("dynamics ensemble: adversarial training (eq. 14-15)")
    adversarial.add_argument("--adv-every", type=POSITIVE_INT, default=1000,
                             help="adversarial model update every N steps")
    adversarial.add_argument("--adv-steps", type=NON_NEGATIVE_INT, default=adv_steps,
                             help="gradient steps per adversarial update")
    adversarial.add_argument("--adv-batch-size", type=POSITIVE_INT, default=256,
                             help="adversarial rollout rows and model-NLL rows per step")
    adversarial.add_argument("--adv-weight", type=NON_NEGATIVE_FLOAT, default=0.05,
                             help="1/lambda: weight of the adversarial REINFORCE term")
    adversarial.add_argument("--adv-clip", type=POSITIVE_FLOAT, default=10.0,
                             help="normalised advantages are clipped to [-adv-clip, adv-clip]")
    adversarial.add_argument("--dynamics-lr", type=POSITIVE_FLOAT, default=1e-4,
                             help="Adam learning rate of the adversarial update")
    # fmt: on
    return rollouts, adversarial


def load_irl_data(args, device):
    """The data of a model-based IRL run, on `device`: --num-expert-trajs random full expert
    trajectories D^E (+ held-out ones), the suboptimal data D^S (at most --max-suboptimal rows,
    a random subset), both normalised with the statistics of D^E and D^S combined, and D^ES,
    the rows the dynamics model is fitted to. irmirl.py and rmirl.py load here, so that they
    fit, and share, one dynamics model."""
    expert_all = load_dataset(
        args.env, args.expert_dataset, args.data_dir, progress=not args.no_progress
    )
    expert, heldout = sample_expert_trajectories(
        expert_all,
        args.num_expert_trajs,
        args.seed,
        source=args.expert_dataset,
        allow_terminated=args.allow_terminated_demos,
    )
    subopt = load_dataset(args.env, args.dataset, args.data_dir, progress=not args.no_progress)
    record_data(args, expert=expert_all, suboptimal=subopt)
    if len(subopt["observations"]) > args.max_suboptimal:
        rng = np.random.default_rng(args.seed)
        subopt = select(
            subopt, np.sort(rng.choice(len(subopt["observations"]), args.max_suboptimal, False))
        )
    obs_mean, obs_std = obs_stats(expert, subopt)
    data = SimpleNamespace(obs_mean=obs_mean, obs_std=obs_std)
    data.expert = to_tensors(expert, device, obs_mean, obs_std)
    data.subopt = to_tensors(subopt, device, obs_mean, obs_std)
    data.heldout = (
        to_tensors(heldout, device, obs_mean, obs_std) if len(heldout["observations"]) else None
    )
    # D^ES (Appendix C adds the expert trajectories to the model's data)
    sources = (data.expert, data.subopt) if args.dynamics_expert_data else (data.subopt,)
    data.model_data = {
        k: torch.cat([s[k] for s in sources])
        for k in ("observations", "actions", "next_observations")
    }
    return data


def model_based_run(args):
    """The start of irmirl.py's and rmirl.py's setup: threads, device and seed, then
    load_irl_data's data on the device, and with --use-terminals the env's termination rule."""
    torch.set_num_threads(args.threads)
    device = get_device(args.device)
    set_seed(args.seed)
    run = load_irl_data(args, device)
    run.device = device
    run.terminal_fn = (
        termination_fn(args.env, run.obs_mean, run.obs_std) if args.use_terminals else None
    )
    return run


def check_dynamics_cache(parser, args):
    """A run check (add_dynamics_args): the pretrained dynamics model is loaded or saved at
    --dynamics-path, or in the data dir: that folder must be writable (a lock file is taken there
    even to load), or pretraining is lost. A --benchmark writes nothing; a --resume loads its
    model from the checkpoint."""
    if args.benchmark or args.resume:
        return
    if args.dynamics_path and os.path.isdir(args.dynamics_path):
        raise UserError(
            f"--dynamics-path {args.dynamics_path} is a folder; give a file name "
            "(say model.pt) in it"
        )
    if args.dynamics_path:
        problem = folder_problem(os.path.dirname(os.path.abspath(args.dynamics_path)))
        where = f"--dynamics-path {args.dynamics_path}"
    else:
        problem = folder_problem(os.path.join(data_dir(args.data_dir), "dynamics"))
        where = f"the dynamics model cache in --data-dir {data_dir(args.data_dir)}"
    if problem:
        raise UserError(f"{where}: {problem}; give a writable --dynamics-path (or --data-dir)")


def check_dynamics_args(parser, args):
    if args.num_elites > args.num_members:
        parser.error(
            f"--num-elites must be at most --num-members ({args.num_members}), "
            f"got {args.num_elites}"
        )


def dynamics_config(args):
    """The settings a pretrained model depends on beside its training rows: pretrain_dynamics's
    cache key hashes it with the rows themselves; tools/sweep.py adds DYNAMICS_SOURCE_FLAGS to
    name the model two runs share (and wait for) without loading the data."""
    return {
        "format": DYNAMICS_FORMAT,
        "env": args.env, "dataset": args.dataset, "expert_dataset": args.expert_dataset,
        "seed": args.seed,
        "num_expert_trajs": args.num_expert_trajs,
        "members": args.num_members, "elites": args.num_elites,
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


def pretraining_seed(seed):
    """The torch seed of a run's dynamics pretraining: its own stream, apart from the one the
    script seeds with --seed (its networks' initial weights)."""
    return int(np.random.SeedSequence([seed, 0xD1A]).generate_state(1)[0])


def dynamics_cache(args, data):
    """(path, config, fingerprint) of the model a run loads or pretrains: its cache key is the
    settings (dynamics_config), the fingerprints of the dataset files (load_irl_data's
    record_data) and the exact rows `data` the model is fitted to; its file is --dynamics-path or
    one per key under the data dir."""
    config = dynamics_config(args) | {"data_sha256": getattr(args, "data_sha256", None)}
    obs, act, next_obs = data["observations"], data["actions"], data["next_observations"]
    fingerprint = dynamics_fingerprint(config, obs, act, next_obs)
    name = f"{args.env}-{dataset_tag(args.dataset)}-s{args.seed}-{fingerprint}.pt"
    path = args.dynamics_path or os.path.join(data_dir(args.data_dir), "dynamics", name)
    return path, config, fingerprint


def pretrain_dynamics(args, model, data, device):
    """Supervised MBPO pretraining of `model` on D^ES (`data`: normalised observations,
    actions, next observations), cached per (env, dataset, seed, exact data, settings) under
    the data dir or at --dynamics-path: a second run with the same data and flags, of
    irmirl.py or rmirl.py, loads the model at once. Returns the training diagnostics."""
    path, config, fingerprint = dynamics_cache(args, data)
    train_kwargs = {
        "batch_size": args.dynamics_batch_size, "lr": args.dynamics_pretrain_lr,
        "patience": args.dynamics_patience, "max_epochs": args.dynamics_max_epochs,
        "disable_progress": args.no_progress,
        "final_lr": args.dynamics_final_lr, "time_budget": args.dynamics_time_budget,
        "epoch_steps": args.dynamics_epoch_steps or None,
    }  # fmt: skip
    # a forked RNG: training draws the same random numbers whether the model was
    # pretrained now or loaded. Inside it, the model's initial weights and every draw of its
    # pretraining come from the seed alone, not from the RNG state the script left: the cache
    # key names data, seed and flags, and irmirl.py and rmirl.py build different networks
    # before this (measured: the same key gave different elites, whichever script ran first)
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(pretraining_seed(args.seed))
        model.reset_parameters()
        info = pretrained_dynamics(
            path, model, data["observations"], data["actions"], data["next_observations"],
            config, train_kwargs, fingerprint,
        )  # fmt: skip
    how = (
        f"loaded {info['loaded']}" if "loaded" in info else f"pretrained, saved to {info['saved']}"
    )
    print(f"dynamics: {how} (elites {info['elites']}, {info['epochs']} epochs)")
    return info
