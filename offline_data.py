"""The data layer: where every dataset a script trains on comes from, and nothing else.

Readers for D4RL-layout hdf5 files and Minari datasets on disk, the checks every
dataset passes (dimensions, NaNs, episode flags), the normalised score, and the
builder of the built-in datasets: on the first `load_dataset` of `expert`,
`medium`, `medium-replay`, `medium-expert` or `random` it loads the SAC actor
snapshots shipped in data/<env>/, rolls them out in 16 vectorised envs and caches
the result in D4RL's layout (recipes and choices: docs/data.md). This module
imports nothing from the project: common.py re-exports what the scripts use, and
collect.py (training and shipping the experts) writes what `read_manifest` and
`load_snapshot` read.
"""

import contextlib
import hashlib
import json
import os
import socket
import sys
import time
import zlib

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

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


def progress_bar(total, initial, desc, disable=False):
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
        if os.path.isfile(path) and not built_is_current(env, dataset, path):
            note = (
                f"{path} was built from snapshots that no longer ship or under another simulator "
                f"than {_simulator()}; rebuilding it"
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
        build_dataset(env, dataset, path, progress=progress)
        return read_d4rl_hdf5(path)


def _check_buildable(env, dataset):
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
    """The env id our builder (or collect.py) recorded in the file's metadata, or None."""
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


def build_environment():
    """What a built file records of the machine that built it (not part of its identity): the
    versions of the packages that compute its arrays and the CPU (its model and the vector
    instruction sets the float kernels may use), so that two builds that came out different
    bytes can be told apart."""
    import platform

    versions = {"python": platform.python_version(), "numpy": np.__version__,
                "torch": torch.__version__}  # fmt: skip
    for name in ("mujoco", "gymnasium"):
        try:
            versions[name] = __import__(name).__version__
        except ImportError:
            versions[name] = None
    cpu = {"machine": platform.machine(), "model": platform.processor() or None, "flags": []}
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and not cpu["model"]:
                    cpu["model"] = value.strip()
                if key.strip() in ("flags", "Features"):
                    wanted = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "amx",
                              "neon", "asimd", "sve")  # fmt: skip
                    cpu["flags"] = sorted(set(value.split()) & set(wanted))
                    break
    cpu["torch_capability"] = torch.backends.cpu.get_cpu_capability()
    return {"versions": versions, "cpu": cpu}


def write_d4rl_hdf5(path, data, attrs=None):
    """Write a dict of arrays in D4RL's layout, atomically (temp file, then rename)."""
    import h5py

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with atomic_write(path) as tmp, h5py.File(tmp, "w") as f:
        for k, v in data.items():
            if isinstance(v, dict):
                for kk, vv in v.items():
                    f.create_dataset(f"{k}/{kk}", data=vv)
            else:
                f.create_dataset(
                    k, data=v, compression="gzip" if np.asarray(v).size > 10_000 else None
                )
        for k, v in (attrs or {}).items():
            f.attrs[k] = v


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


def episode_returns(data):
    return np.array([data["rewards"][s:e].sum() for s, e, ok in split_trajectories(data) if ok])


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
DATASET_FORMAT = "irl-d4rl-v1"
DEFAULT_SEED = 0
DEFAULT_SIZE = 1_000_000
NUM_ENVS = 16
RECIPES = {
    "expert": "1M steps of the expert snapshot, actions sampled from its tanh-Gaussian",
    "medium": "1M steps of the medium snapshot (first to reach 1/3 of the expert's "
    "normalised return), sampled",
    "medium-replay": "uniform actions for the run's learning_starts steps, then each snapshot up "
    "to medium sampled for the env steps of its training interval",
    "medium-expert": "the medium dataset followed by the expert dataset",
    "random": "1M steps of uniform random actions",
}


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
            f"{path} is unreadable ({e}); restore it from git or re-run `collect.py ship`"
        )
    if manifest.get("format") != MANIFEST_FORMAT:
        raise UserError(
            f"{path}: format {manifest.get('format')!r} is not {MANIFEST_FORMAT}; "
            "re-run `collect.py ship`"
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


def _shipped_snapshot(env, file):
    return load_snapshot(os.path.join(snapshot_dir(env), file))[0]


def seed_stream(seed, name):
    """Independent, reproducible random stream per (seed, purpose): the medium and
    expert datasets of one seed do not share start states or noise."""
    return np.random.SeedSequence([seed, zlib.crc32(name.encode())])


# The policy a snapshot holds; collect.py trains it (SAC) and writes it in this format.
SNAPSHOT_FORMAT = "irl-sac-actor-v1"
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy; also what a shipped snapshot holds."""

    def __init__(self, obs_dim, act_dim, action_low, action_high, hidden=256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.mean = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        low, high = (
            torch.as_tensor(action_low, dtype=torch.float32),
            torch.as_tensor(action_high, dtype=torch.float32),
        )
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)

    def forward(self, obs):
        h = self.net(obs)
        log_std = torch.tanh(self.log_std(h))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.mean(h), log_std

    def sample(self, obs, generator=None):
        mean, log_std = self(obs)
        std = log_std.exp()
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        pre_tanh = mean + std * noise
        squashed = torch.tanh(pre_tanh)
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        # tanh change of variables, in the numerically stable softplus form
        log_prob = log_prob - (2 * (np.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1)
        log_prob = log_prob - torch.log(self.action_scale).sum()
        return squashed * self.action_scale + self.action_bias, log_prob

    def act(self, obs, deterministic):
        if deterministic:
            return torch.tanh(self(obs)[0]) * self.action_scale + self.action_bias
        return self.sample(obs)[0]


def load_snapshot(path):
    """Load an actor snapshot -> (Actor in eval mode, metadata dict)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UserError(
            f"snapshot {path} does not exist; re-run `collect.py ship` or restore data/ from git"
        )
    except Exception as e:  # a truncated zip raises RuntimeError, a foreign pickle UnpicklingError
        raise UserError(
            f"snapshot {path} is unreadable ({str(e).splitlines()[0]}); restore it from git"
        )
    if not isinstance(payload, dict) or payload.get("format") != SNAPSHOT_FORMAT:
        raise UserError(f"{path} is not an actor snapshot written by collect.py train")
    # action_scale/bias are buffers in the state dict; the bounds given here only fix their shape
    ones = np.ones(payload["act_dim"])
    actor = Actor(payload["obs_dim"], payload["act_dim"], -ones, ones, payload["hidden"])
    actor.load_state_dict(payload["state_dict"])
    actor.eval()
    return actor, {k: v for k, v in payload.items() if k != "state_dict"}


# ---------------------------------------------------------------- vectorised rollouts
class _EpisodeBuffer:
    """One env's episode in progress, preallocated to the env's time limit."""

    def __init__(self, max_len, obs_dim, act_dim, nq, nv):
        self.arrays = {
            "observations": np.zeros((max_len, obs_dim), np.float32),
            "actions": np.zeros((max_len, act_dim), np.float32),
            "rewards": np.zeros(max_len, np.float32),
            "next_observations": np.zeros((max_len, obs_dim), np.float32),
            "terminals": np.zeros(max_len, bool),
            "timeouts": np.zeros(max_len, bool),
            "qpos": np.zeros((max_len, nq), np.float32),
            "qvel": np.zeros((max_len, nv), np.float32),
        }
        self.length = 0

    def take(self):
        episode = {k: v[: self.length].copy() for k, v in self.arrays.items()}
        self.length = 0
        return episode


@torch.no_grad()
def rollout(
    env,
    schedule,
    seed,
    rows=None,
    episodes=None,
    num_envs=NUM_ENVS,
    deterministic=False,
    progress=False,
    desc=None,
):
    """Step `num_envs` envs together (one batched actor call per step); return whole episodes.

    `schedule` is [(until_step, policy), ...], until_step increasing, policy an Actor or
    None for uniform random actions. Env step t, counted over all envs together as in
    one training run, is taken by the first entry with t < until_step, and by the last
    entry past its end. Stops once the earliest-started episodes cover `rows`
    transitions, or after exactly `episodes` episodes. Episodes are returned in the
    order they started, not finished, so that short episodes are not favoured.
    Env seeds, uniform actions and the actor's noise all come from `seed`."""
    rng = np.random.default_rng(seed)
    noise = torch.Generator().manual_seed(int(rng.integers(2**62)))
    n = num_envs if episodes is None else min(num_envs, episodes)
    envs = [make_env(env) for _ in range(n)]
    space, model = envs[0].action_space, envs[0].unwrapped.model
    low, high = space.low.astype(np.float32), space.high.astype(np.float32)
    obs_dim, act_dim = envs[0].observation_space.shape[0], space.shape[0]
    buffers = [
        _EpisodeBuffer(envs[0].spec.max_episode_steps, obs_dim, act_dim, model.nq, model.nv)
        for _ in range(n)
    ]
    ends = np.array([until for until, _ in schedule])
    policies = [policy for _, policy in schedule]
    obs = np.zeros((n, obs_dim))
    episode_of = [0] * n
    started, taken = 0, 0
    finished, out, out_rows = {}, [], 0
    active = list(range(n))

    def begin(i):
        nonlocal started
        obs[i] = envs[i].reset(seed=int(rng.integers(2**31)))[0]
        episode_of[i] = started
        started += 1

    for i in range(n):
        begin(i)
    bar = progress_bar(rows if rows is not None else episodes, 0, desc, disable=not progress)
    try:
        while True:
            idx = np.array(active)
            which = np.minimum(
                np.searchsorted(ends, taken + np.arange(len(idx)), side="right"), len(policies) - 1
            )
            actions = np.empty((len(idx), act_dim), np.float32)
            for k in np.unique(which):
                sel = which == k
                if policies[k] is None:
                    actions[sel] = rng.uniform(low, high, size=(int(sel.sum()), act_dim))
                else:
                    o = torch.as_tensor(obs[idx[sel]], dtype=torch.float32)
                    a = (
                        policies[k].act(o, True)
                        if deterministic
                        else policies[k].sample(o, generator=noise)[0]
                    )
                    actions[sel] = a.numpy()
            taken += len(idx)
            for j, i in enumerate(idx):
                buf, t = buffers[i], buffers[i].length
                arr = buf.arrays
                # D4RL's infos/qpos, infos/qvel describe the state of `observations`,
                # i.e. before the step changes it
                arr["qpos"][t] = envs[i].unwrapped.data.qpos
                arr["qvel"][t] = envs[i].unwrapped.data.qvel
                next_obs, reward, term, trunc, _ = envs[i].step(actions[j])
                arr["observations"][t] = obs[i]
                arr["actions"][t] = actions[j]
                arr["rewards"][t] = reward
                arr["next_observations"][t] = next_obs
                arr["terminals"][t] = term
                # a step that is both is a real termination: nothing to bootstrap from
                arr["timeouts"][t] = trunc and not term
                buf.length += 1
                obs[i] = next_obs
                if term or trunc:
                    finished[episode_of[i]] = buf.take()
                    if episodes is None or started < episodes:
                        begin(i)
                    else:
                        active.remove(i)
            while len(out) in finished:
                out.append(finished.pop(len(out)))
                out_rows += len(out[-1]["rewards"])
                bar.update(min(out_rows, rows) - bar.n if rows is not None else 1)
            if (rows is not None and out_rows >= rows) or (
                episodes is not None and len(out) == episodes
            ):
                return out
    finally:
        bar.close()
        for e in envs:
            e.close()


def evaluate_returns(env, policy, episodes, seed, deterministic=False, num_envs=NUM_ENVS):
    """Returns of `episodes` episodes of `policy` (None = uniform random), vectorised."""
    eps = rollout(
        env, [(0, policy)], seed, episodes=episodes, num_envs=num_envs, deterministic=deterministic
    )
    return np.array([ep["rewards"].sum(dtype=np.float64) for ep in eps])


def _concat(episodes, rows):
    """Episodes -> one dict of exactly `rows` transitions. The last episode is cut at
    the budget; flags are only set at true episode ends, so the cut part carries
    neither and readers treat it as an incomplete trajectory."""
    return {k: np.concatenate([ep[k] for ep in episodes])[:rows] for k in episodes[0]}


# ---------------------------------------------------------------- dataset builder
def file_sha256(path):
    try:
        with open(path, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()
    except FileNotFoundError:
        raise UserError(
            f"snapshot {path} does not exist; re-run `collect.py ship` or restore data/ from git"
        )


def _plan(env, dataset, manifest, size):
    """(schedule of snapshot files, transitions) of a rollout recipe (all but medium-expert)."""
    if dataset == "random":
        return [(0, None)], size or DEFAULT_SIZE
    if dataset in ("expert", "medium"):
        return [(0, manifest[dataset]["file"])], size or DEFAULT_SIZE
    # medium-replay: as long as the training run was up to the medium snapshot
    sched = manifest["replay_schedule"]
    total = sched[-1]["until_step"]
    rows = size or total
    # a smaller `size` shrinks every interval alike, so that all snapshots still appear
    return [(round(entry["until_step"] * rows / total), entry["file"]) for entry in sched], rows


def _simulator():
    """The simulator the arrays also depend on: the same snapshots and seeds need not roll out
    the same episodes under another MuJoCo release, so a cache made under another version is
    stale like one made from other snapshots."""
    import mujoco

    return f"mujoco {mujoco.__version__}"


def dataset_metadata(env, dataset, manifest, seed, size):
    """metadata/* of a built file; equal metadata means equal arrays, so a cached file
    whose metadata matches need not be rebuilt."""
    if dataset == "medium-expert":
        medium, expert = (
            dataset_metadata(env, part, manifest, seed, size) for part in ("medium", "expert")
        )
        return dict(
            medium,
            dataset=dataset,
            recipe=RECIPES[dataset],
            size=medium["size"] + expert["size"],
            policy_files=f"{medium['policy_files']},{expert['policy_files']}",
            policy_sha256=f"{medium['policy_sha256']},{expert['policy_sha256']}",
            policy_steps=np.concatenate([medium["policy_steps"], expert["policy_steps"]]),
        )
    files, rows = _plan(env, dataset, manifest, size)
    used = [f for _, f in files if f is not None]
    steps = {e["file"]: e["step"] for e in manifest["snapshots"]} if manifest else {}
    return {
        "format": DATASET_FORMAT,
        "env_id": ENV_IDS[env],
        "dataset": dataset,
        "seed": seed,
        "size": rows,
        "size_arg": size or 0,
        "recipe": RECIPES[dataset],
        "simulator": _simulator(),
        "policy_files": ",".join(used) or "uniform",
        "policy_steps": np.array([steps[f] for f in used], np.int64),
        "policy_sha256": ",".join(
            file_sha256(os.path.join(snapshot_dir(env), f))[:16] for f in used
        ),
    }


def _roll_recipe(env, dataset, manifest, seed, size, progress, num_envs):
    files, rows = _plan(env, dataset, manifest, size)
    loaded = {f: _shipped_snapshot(env, f) for _, f in files if f is not None}
    schedule = [(until, loaded.get(f)) for until, f in files]
    episodes = rollout(
        env,
        schedule,
        seed_stream(seed, dataset),
        rows=rows,
        num_envs=num_envs,
        progress=progress,
        desc=f"{env}-{dataset}",
    )
    return _concat(episodes, rows)


def cached_matches(path, meta):
    """True when the file at `path` holds exactly the recipe `meta` describes."""
    import h5py

    if not os.path.isfile(path):
        return False
    try:
        with h5py.File(path, "r") as f:
            for k, v in meta.items():
                stored = f[f"metadata/{k}"][()]
                if not np.array_equal(stored.decode() if isinstance(stored, bytes) else stored, v):
                    return False
    except (OSError, KeyError, ValueError):
        return False  # unreadable or foreign: rebuild
    return True


def built_is_current(env, dataset, path):
    """False when the cached built file at `path` was made from snapshots or a recipe
    that no longer ship (data/ was re-shipped) or under another MuJoCo version, so that
    load_dataset rebuilds it instead of silently training on stale data. The file's own
    seed and size count as its identity: a cache built with `build --seed 5` is current,
    not stale."""
    import h5py

    manifest = read_manifest(env)
    if manifest is None and dataset != "random":
        return True  # no snapshots to compare with: the cached file is all there is
    try:
        with h5py.File(path, "r") as f:
            seed, size = int(f["metadata/seed"][()]), int(f["metadata/size_arg"][()])
    except (OSError, KeyError, ValueError):
        return True  # not one of ours: read_d4rl_hdf5 and check_dataset judge it
    return cached_matches(path, dataset_metadata(env, dataset, manifest, seed, size or None))


def _read_built(path):
    import h5py

    with h5py.File(path, "r") as f:
        data = {k: f[k][()] for k in D4RL_KEYS}
        data.update(qpos=f["infos/qpos"][()], qvel=f["infos/qvel"][()])
    return data


def build_dataset(
    env, dataset, path, seed=DEFAULT_SEED, size=None, progress=True, num_envs=NUM_ENVS
):
    """Build a built-in dataset from the shipped snapshots and write it to `path`.

    Deterministic in `seed`; `size` (transitions per rollout recipe) overrides the
    recipe's length, for tests. Written atomically in D4RL's hdf5 layout."""
    if env not in ENV_IDS:
        raise UserError(f"unknown env {env!r}; choose one of: {', '.join(ENV_IDS)}")
    if dataset not in BUILTIN_DATASETS:
        raise UserError(
            f"unknown dataset {dataset!r}; built-in ones are: {', '.join(BUILTIN_DATASETS)}"
        )
    if size is not None and size <= 0:
        raise UserError(f"--size must be > 0, got {size}")
    manifest = read_manifest(env)
    if manifest is None and dataset != "random":
        raise UserError(
            f"no policy snapshots for {env} ship in {DATA_ROOT} (only `random` can be built); "
            f"ship a trained run with `collect.py ship --env {env} --run-dir ...`"
        )
    threads = torch.get_num_threads()
    # one thread: 16x256 matmuls gain nothing from more, and a fixed thread count
    # keeps the float reductions (hence the arrays) identical from run to run
    torch.set_num_threads(1)
    try:
        if dataset == "medium-expert":
            parts = []
            for part in ("medium", "expert"):
                # the two halves are the cache's own `medium` and `expert`: read when built, else
                # built there first (the default seed and size only, so that a test-sized or
                # other-seed build never takes a default file's name), which saves 2M env steps
                # the next time either is asked for
                sibling = builtin_path(env, part, os.path.dirname(path))
                with file_lock(sibling, f"waiting for another run building {sibling}"):
                    if not cached_matches(
                        sibling, dataset_metadata(env, part, manifest, seed, size)
                    ):
                        if seed == DEFAULT_SEED and size is None:
                            build_dataset(env, part, sibling, seed, None, progress, num_envs)
                        else:
                            parts.append(
                                _roll_recipe(env, part, manifest, seed, size, progress, num_envs)
                            )
                            continue
                    parts.append(_read_built(sibling))
            # the medium half's budget-cut last episode must not run into the first
            # expert episode: it ends there, as a timeout (its successor is real)
            parts[0]["timeouts"][-1] |= ~parts[0]["terminals"][-1]
            data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        else:
            data = _roll_recipe(env, dataset, manifest, seed, size, progress, num_envs)
    finally:
        torch.set_num_threads(threads)
    infos = {"qpos": data.pop("qpos"), "qvel": data.pop("qvel")}
    metadata = dataset_metadata(env, dataset, manifest, seed, size)
    ref = shipped_reference_returns(env)
    if ref is not None:
        # the normalisation travels with the file, as Minari's does; not part of the
        # file's identity (dataset_metadata), since re-measured references leave the arrays alone
        metadata.update(ref_min_score=ref[0], ref_max_score=ref[1])
    # where and with what it was built: not its identity either (dataset_metadata)
    metadata["built_with"] = json.dumps(build_environment(), sort_keys=True)
    metadata["array_sha256"] = array_fingerprint(data)
    write_d4rl_hdf5(path, {**data, "infos": infos, "metadata": metadata})
    return path


def dataset_summary(env, path):
    """The numbers of the README's table for one built file."""
    data = read_d4rl_hdf5(path)
    returns = episode_returns(data)
    ref = shipped_reference_returns(env)
    # the episodes episode_returns counts
    complete = int((data["terminals"] | data["timeouts"]).sum())
    summary = {
        "transitions": len(data["rewards"]),
        "episodes": len(returns),
        # ended by the time limit, not a fall: what a demonstration must be (issue 14's target
        # for expert data: >= 90% on hopper and walker2d); medium-expert's budget-cut medium
        # episode is flagged as a time-out (docs/data.md), so it counts here
        "full_length_share": float(data["timeouts"].sum() / complete) if complete else float("nan"),
        "return_mean": float(returns.mean()) if len(returns) else float("nan"),
        "return_min": float(returns.min()) if len(returns) else float("nan"),
        "return_max": float(returns.max()) if len(returns) else float("nan"),
    }
    summary["normalized"] = (
        float(normalized_score(env, summary["return_mean"], ref)) if ref else None
    )
    summary["d4rl_normalized"] = float(normalized_score(env, summary["return_mean"], D4RL_REF[env]))
    return summary
