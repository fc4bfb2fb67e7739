"""Everything the algorithm scripts share that is *not* algorithm math.

Data loading (built-in datasets, D4RL hdf5 files, Minari datasets), expert
trajectory sampling, observation normalisation, a device-resident batch
sampler, evaluation in the real environment, seeding, logging, checkpoints,
the shared command-line flags and one-line error handling. The dynamics
ensemble shared by irmirl.py and rmirl.py lives at the end of this file.
"""

import argparse
import json
import os
import random
import sys
import time

import numpy as np
import torch

ENV_IDS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}
BUILTIN_DATASETS = ("expert", "medium", "medium-replay", "medium-expert", "random")
# D4RL's reference returns (REF_MIN_SCORE, REF_MAX_SCORE in d4rl/infos.py), reported
# beside our own normalisation so numbers can be compared with papers.
D4RL_REF = {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0), "walker2d": (1.629008, 4592.3)}
D4RL_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
DATA_DIR_ENV = "OFFLINE_IRL_DATA"


class UserError(Exception):
    """A mistake in the user's input: printed as one line, exit code 2, no traceback."""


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
    """argparse with a one-line error message (argparse prints usage + error)."""

    def error(self, message):
        print(f"error: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


def add_common_args(parser, total_steps, num_expert_trajs, eval_every, dataset="medium-replay"):
    """The shared flag vocabulary: same names and meanings in all five scripts."""
    g = parser.add_argument_group("shared")
    g.add_argument("--env", default="hopper", help=f"one of {', '.join(ENV_IDS)}")
    g.add_argument("--dataset", default=dataset,
                   help="suboptimal dataset: a built-in name (" + ", ".join(BUILTIN_DATASETS) + "), a D4RL-layout .hdf5 path, or minari:<id>")
    g.add_argument("--expert-dataset", default="expert", help="where expert trajectories come from (same forms as --dataset)")
    g.add_argument("--num-expert-trajs", type=int, default=num_expert_trajs, help="complete expert trajectories used for training, drawn at random with --seed")
    g.add_argument("--seed", type=int, default=1, help="seed of everything: data selection, networks, evaluation")
    g.add_argument("--total-steps", type=int, default=total_steps, help="gradient steps of the policy")
    g.add_argument("--eval-every", type=int, default=eval_every, help="evaluate in the real environment every N steps")
    g.add_argument("--eval-episodes", type=int, default=10, help="episodes per periodic evaluation")
    g.add_argument("--final-eval-episodes", type=int, default=30, help="episodes of the final evaluation (IQM is reported over them)")
    g.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="auto = cuda when available")
    g.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    g.add_argument("--data-dir", default=None, help=f"cache of built-in datasets (default ${DATA_DIR_ENV} or ~/.cache/offline-irl)")
    g.add_argument("--out", default="runs", help="runs are written to <out>/<script>-<env>-<dataset>-s<seed>-<time>")
    g.add_argument("--save-model", action="store_true", help="save the final model (+ observation stats) to the run folder")
    g.add_argument("--resume", default=None, help="path of a checkpoint.pt to continue from")
    g.add_argument("--checkpoint-every", type=int, default=None, help="write checkpoint.pt every N steps (default: every evaluation)")
    g.add_argument("--track", action="store_true", help="also log to Weights & Biases (needs `pip install wandb`)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar (for log files)")
    return parser


def check_common_args(args):
    """Range checks shared by all scripts; raises UserError naming the flag and the fix."""
    if args.env not in ENV_IDS:
        raise UserError(f"unknown env {args.env!r}; choose one of: {', '.join(ENV_IDS)}")
    for flag in ("total_steps", "eval_every", "eval_episodes", "final_eval_episodes", "num_expert_trajs", "threads"):
        if getattr(args, flag) <= 0:
            raise UserError(f"--{flag.replace('_', '-')} must be > 0, got {getattr(args, flag)}")
    if args.checkpoint_every is not None and args.checkpoint_every <= 0:
        raise UserError(f"--checkpoint-every must be > 0, got {args.checkpoint_every}")
    if args.resume is not None and not os.path.isfile(args.resume):
        raise UserError(f"--resume {args.resume}: no such checkpoint file")


def check_range(name, value, low=None, high=None, low_open=False):
    """UserError unless low <= value <= high (or low < value when low_open)."""
    bad = (low is not None and (value <= low if low_open else value < low)) or (high is not None and value > high)
    if bad:
        lo = "-inf" if low is None else low
        hi = "inf" if high is None else high
        bracket = "(" if low_open else "["
        raise UserError(f"--{name} must be in {bracket}{lo}, {hi}], got {value}")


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


# ---------------------------------------------------------------- data
def data_dir(path=None):
    if path:
        return path
    if os.environ.get(DATA_DIR_ENV):
        return os.environ[DATA_DIR_ENV]
    return os.path.join(os.path.expanduser("~"), ".cache", "offline-irl")


def builtin_path(env, dataset, directory=None):
    return os.path.join(data_dir(directory), f"{env}-{dataset}-v1.hdf5")


def load_dataset(env, dataset, data_dir=None):
    """Load `dataset` for `env` as a dict of numpy arrays with D4RL's keys.

    `dataset` is a built-in name (built from the shipped snapshots on first use
    and cached), a path to a D4RL-layout hdf5 file, or `minari:<dataset_id>`.
    """
    if env not in ENV_IDS:
        raise UserError(f"unknown env {env!r}; choose one of: {', '.join(ENV_IDS)}")
    if dataset.startswith("minari:"):
        data = _load_minari(dataset[len("minari:"):])
        source = dataset
    elif dataset in BUILTIN_DATASETS:
        path = builtin_path(env, dataset, data_dir)
        if not os.path.exists(path):
            _build_builtin(env, dataset, path)
        data = read_d4rl_hdf5(path)
        source = path
    elif dataset.endswith((".hdf5", ".h5")) or os.path.sep in dataset:
        if not os.path.isfile(dataset):
            raise UserError(f"dataset file {dataset} does not exist; give a D4RL-layout .hdf5 path or a built-in name ({', '.join(BUILTIN_DATASETS)})")
        data = read_d4rl_hdf5(dataset)
        source = dataset
    else:
        raise UserError(f"unknown dataset {dataset!r}; use a built-in name ({', '.join(BUILTIN_DATASETS)}), a .hdf5 path, or minari:<id>")
    check_dataset(data, env, source)
    return data


def _build_builtin(env, dataset, path):
    try:
        import collect
    except ImportError as e:  # pragma: no cover - collect.py ships with the repo
        raise UserError(f"built-in datasets need collect.py next to common.py ({e})")
    builder = getattr(collect, "build_dataset", None)
    if builder is None or not collect.has_snapshots(env):
        raise UserError(
            f"built-in dataset {env}-{dataset} is not built yet and no policy snapshots for {env} ship in data/; "
            f"pass a D4RL-layout file with --dataset/--expert-dataset PATH.hdf5 (see README, Data)")
    builder(env, dataset, path)


def read_d4rl_hdf5(path):
    """Read a D4RL-layout file. next_observations come from the file when present:
    D4RL's obs[i+1] shortcut is wrong at every episode end."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("observations", "actions", "rewards", "terminals") if k not in f]
            if missing:
                raise UserError(f"{path}: not a D4RL-layout file, missing key(s) {', '.join(missing)}")
            data = {k: f[k][()] for k in ("observations", "actions", "rewards", "terminals")}
            n = len(data["observations"])
            data["timeouts"] = f["timeouts"][()] if "timeouts" in f else np.zeros(n, dtype=bool)
            has_next = "next_observations" in f
            if has_next:
                data["next_observations"] = f["next_observations"][()]
    except UserError:
        raise
    except (OSError, KeyError, ValueError) as e:
        raise UserError(f"{path}: corrupt or truncated hdf5 file ({str(e).splitlines()[0]}); delete it and rebuild or re-download")
    if not has_next:
        data = _drop_unknown_successors(data)
    return _canonical(data)


def _drop_unknown_successors(data):
    """Files without next_observations: obs[i+1] is the successor inside an episode,
    but at an episode's last row it is the *next* episode's first state (D4RL's
    shortcut gets this wrong). Those rows are dropped; the row before each
    becomes the episode's end (a timeout, since its successor is a real state)."""
    obs = np.asarray(data["observations"])
    flagged = np.asarray(data["terminals"], bool).reshape(-1) | np.asarray(data["timeouts"], bool).reshape(-1)
    keep = ~flagged
    keep[-1] = False  # the last row has no successor at all; an unflagged tail stays incomplete
    timeouts = np.asarray(data["timeouts"], bool).reshape(-1).copy()
    prev = np.flatnonzero(flagged) - 1
    prev = prev[(prev >= 0) & keep[np.maximum(prev, 0)]]
    timeouts[prev] = True
    nxt = np.empty_like(obs)
    nxt[:-1] = obs[1:]
    nxt[-1] = obs[-1]
    out = {k: np.asarray(v)[keep] for k, v in data.items() if k in ("observations", "actions", "rewards")}
    out.update(next_observations=nxt[keep], terminals=np.zeros(int(keep.sum()), bool), timeouts=timeouts[keep])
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


def check_dataset(data, env, source):
    n = len(data["observations"])
    if n == 0:
        raise UserError(f"{source}: dataset is empty")
    for k in D4RL_KEYS:
        if len(data[k]) != n:
            raise UserError(f"{source}: key {k} has {len(data[k])} rows, observations has {n}")
    obs_dim, act_dim = _env_dims(env)
    if data["observations"].shape[1:] != (obs_dim,) or data["actions"].shape[1:] != (act_dim,):
        raise UserError(
            f"{source}: observation/action dims {data['observations'].shape[1:]}/{data['actions'].shape[1:]} "
            f"do not match {ENV_IDS[env]} ({obs_dim},)/({act_dim},); is --env right?")
    bad = ~(np.isfinite(data["observations"]).all(1) & np.isfinite(data["actions"]).all(1)
            & np.isfinite(data["next_observations"]).all(1) & np.isfinite(data["rewards"]))
    if bad.any():
        raise UserError(f"{source}: {int(bad.sum())} of {n} rows contain NaN or inf; clean the file (first bad row {int(np.flatnonzero(bad)[0])})")


_DIMS = {}


def _env_dims(env):
    if env not in _DIMS:
        e = make_env(env)
        _DIMS[env] = (e.observation_space.shape[0], e.action_space.shape[0])
        e.close()
    return _DIMS[env]


def write_d4rl_hdf5(path, data, attrs=None):
    """Write a dict of arrays in D4RL's layout, atomically (temp file, then rename)."""
    import h5py

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        with h5py.File(tmp, "w") as f:
            for k, v in data.items():
                if isinstance(v, dict):
                    for kk, vv in v.items():
                        f.create_dataset(f"{k}/{kk}", data=vv)
                else:
                    f.create_dataset(k, data=v, compression="gzip" if np.asarray(v).size > 10_000 else None)
            for k, v in (attrs or {}).items():
                f.attrs[k] = v
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _load_minari(dataset_id):
    """Read a Minari dataset from disk (never downloads) into D4RL's flat layout.

    Minari's on-disk format is plain hdf5 (one `episode_<i>` group per episode,
    T+1 observations for T steps), so h5py reads it; the `minari` package itself
    (the optional extra) is only needed to download datasets elsewhere."""
    root = os.environ.get("MINARI_DATASETS_PATH", os.path.join(os.path.expanduser("~"), ".minari", "datasets"))
    path = os.path.join(root, *dataset_id.split("/"), "data", "main_data.hdf5")
    if not os.path.isfile(path):
        raise UserError(f"minari dataset {dataset_id} is not on disk ({path}); download it where there is internet "
                        f"(pip install minari; minari download {dataset_id}) and copy it there, or set MINARI_DATASETS_PATH")
    import h5py

    parts = {k: [] for k in D4RL_KEYS}
    try:
        with h5py.File(path, "r") as f:
            names = sorted((k for k in f if k.startswith("episode_")), key=lambda s: int(s.split("_")[1]))
            for name in names:
                ep = f[name]
                obs = ep["observations"][()]  # T+1 observations for T steps
                T = len(ep["actions"])
                term = ep["terminations"][()].astype(bool)
                trunc = ep["truncations"][()].astype(bool)
                parts["observations"].append(obs[:T])
                parts["next_observations"].append(obs[1:T + 1])
                parts["actions"].append(ep["actions"][()])
                parts["rewards"].append(ep["rewards"][()])
                parts["terminals"].append(term)
                # an episode that stopped for neither reason still ends here
                trunc = trunc.copy()
                trunc[-1] = trunc[-1] or not term[-1]
                parts["timeouts"].append(trunc)
    except (OSError, KeyError) as e:
        raise UserError(f"{path}: corrupt or truncated minari file ({str(e).splitlines()[0]})")
    if not parts["observations"]:
        raise UserError(f"{path}: minari dataset has no episodes")
    return _canonical({k: np.concatenate(v) for k, v in parts.items()})


# ---------------------------------------------------------------- trajectories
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


def select(data, index):
    return {k: v[index] for k, v in data.items()}


def sample_expert_trajectories(data, num_trajs, seed, num_heldout=None, source="expert dataset"):
    """`num_trajs` complete trajectories drawn at random with `seed` (not the first N),
    and a disjoint held-out set (default: up to 10 of the remaining) for validation."""
    complete = [(s, e) for s, e, ok in split_trajectories(data) if ok]
    if len(complete) < num_trajs:
        raise UserError(f"{source} has {len(complete)} complete trajectories, fewer than --num-expert-trajs {num_trajs}")
    order = np.random.default_rng(seed).permutation(len(complete))
    chosen = [complete[i] for i in order[:num_trajs]]
    rest = [complete[i] for i in order[num_trajs:]]
    rest = rest[: (10 if num_heldout is None else num_heldout)]

    def gather(eps):
        if not eps:
            return select(data, np.zeros(0, int))
        return select(data, np.concatenate([np.arange(s, e) for s, e in eps]))

    return gather(chosen), gather(rest)


def episode_returns(data):
    return np.array([data["rewards"][s:e].sum() for s, e, ok in split_trajectories(data) if ok])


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


# ---------------------------------------------------------------- environment, evaluation
def make_env(env, seed=None):
    import gymnasium as gym

    if env not in ENV_IDS:
        raise UserError(f"unknown env {env!r}; choose one of: {', '.join(ENV_IDS)}")
    e = gym.make(ENV_IDS[env])
    if seed is not None:
        e.reset(seed=seed)
        e.action_space.seed(seed)
    return e


def reference_returns(env):
    """(random, expert) mean returns used for eval/normalized_score.

    The built-in datasets store their own measured references (as Minari does);
    without them we fall back to D4RL's published ones."""
    try:
        import collect

        ref = collect.reference_returns(env)
        if ref is not None:
            return ref
    except (ImportError, AttributeError):
        pass
    return D4RL_REF[env]


def normalized_score(env, returns, reference=None):
    low, high = reference_returns(env) if reference is None else reference
    return 100.0 * (np.asarray(returns, np.float64) - low) / (high - low)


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
    return float(x[cut:len(x) - cut].mean())


def bootstrap_iqm_ci(scores_per_seed, reps=2000, alpha=0.05, seed=0):
    """IQM across seeds (all episodes pooled) with a stratified bootstrap CI."""
    rng = np.random.default_rng(seed)
    runs = [np.asarray(s, np.float64) for s in scores_per_seed]
    point = iqm(np.concatenate(runs))
    stats = [iqm(np.concatenate([r[rng.integers(0, len(r), len(r))] for r in runs])) for _ in range(reps)]
    return point, float(np.quantile(stats, alpha / 2)), float(np.quantile(stats, 1 - alpha / 2))


# ---------------------------------------------------------------- logging, checkpoints
class Logger:
    """TensorBoard + metrics.jsonl in the run folder (+ W&B with --track)."""

    def __init__(self, run_dir, args, track=False):
        from torch.utils.tensorboard import SummaryWriter

        self.run_dir = run_dir
        os.makedirs(run_dir, exist_ok=True)
        with open(os.path.join(run_dir, "args.json"), "w") as f:
            json.dump(vars(args), f, indent=1, default=str)
        self.writer = SummaryWriter(run_dir)
        self.jsonl = open(os.path.join(run_dir, "metrics.jsonl"), "a")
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


def run_dir_for(args, script, dataset=None):
    """<out>/<script>-<env>-<dataset>-s<seed>-<time>; a resumed run keeps its folder."""
    if args.resume:
        return os.path.dirname(os.path.abspath(args.resume))
    tag = os.path.splitext(os.path.basename(dataset or args.dataset))[0].replace(":", "_").replace("/", "_")
    return os.path.join(args.out, f"{script}-{args.env}-{tag}-s{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}")


def progress(total, initial, desc, disable=False):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, disable=disable, smoothing=0.05, dynamic_ncols=True)


def save_checkpoint(path, state):
    """Atomic torch.save: a killed run never leaves a half-written checkpoint."""
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_checkpoint(path):
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # a truncated zip raises RuntimeError, a wrong file UnpicklingError
        raise UserError(f"--resume {path}: cannot read checkpoint ({str(e).splitlines()[0]})")


def rng_state():
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(state):
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def check_finite(losses, step):
    """Stop with a message naming the loss and the step; called every log period."""
    for name, value in losses.items():
        if not torch.isfinite(value).all():
            raise UserError(f"loss {name} became non-finite at step {step}; stopping, the last checkpoint is kept "
                            f"(try a lower learning rate or another seed)")


# ===== Dynamics ensemble (irmirl.py, rmirl.py) =====
