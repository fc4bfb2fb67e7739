"""The built-in datasets' builder: D4RL-style datasets rolled out from the snapshots in data/.

On the first load of `expert`, `medium`, `medium-replay`, `medium-expert` or `random`,
common.load_dataset imports this module; it loads the SAC actor snapshots shipped in data/<env>/,
rolls them out in 16 vectorised envs and caches the result in D4RL's layout (recipes and choices:
docs/data.md). tools/collect.py (training and shipping the experts) writes what
common.read_manifest and load_snapshot read.
"""

import contextlib
import hashlib
import json
import os
import sys
import zlib

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common  # noqa: E402
from common import (  # noqa: E402
    BUILTIN_DATASETS,
    D4RL_KEYS,
    D4RL_REF,
    ENV_IDS,
    UserError,
    array_fingerprint,
    atomic_write,
    builtin_path,
    file_lock,
    make_env,
    normalized_score,
    read_d4rl_hdf5,
    read_manifest,
    shipped_reference_returns,
    snapshot_dir,
    split_trajectories,
)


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


def episode_returns(data):
    return np.array([data["rewards"][s:e].sum() for s, e, ok in split_trajectories(data) if ok])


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


def _shipped_snapshot(env, file):
    return load_snapshot(os.path.join(snapshot_dir(env), file))[0]


def seed_stream(seed, name):
    """Independent, reproducible random stream per (seed, purpose): the medium and
    expert datasets of one seed do not share start states or noise."""
    return np.random.SeedSequence([seed, zlib.crc32(name.encode())])


# The policy a snapshot holds; tools/collect.py trains it (SAC) and writes it in this format.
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
            f"snapshot {path} does not exist; re-run `tools/collect.py ship` or restore data/ "
            "from git"
        )
    except Exception as e:  # a truncated zip raises RuntimeError, a foreign pickle UnpicklingError
        raise UserError(
            f"snapshot {path} is unreadable ({str(e).splitlines()[0]}); restore it from git"
        )
    if not isinstance(payload, dict) or payload.get("format") != SNAPSHOT_FORMAT:
        raise UserError(f"{path} is not an actor snapshot written by tools/collect.py train")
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
    bar = common.progress(rows if rows is not None else episodes, 0, desc, disable=not progress)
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


def evaluate_returns(env, policy, episodes, seed, deterministic=False):
    """Returns of `episodes` episodes of a snapshot `policy` (None = uniform random actions) on
    raw observations, by common.evaluate (the scripts' engine too). Env seeds, uniform actions
    and the actor's noise come from `seed`."""
    rng = np.random.default_rng(seed)
    noise = torch.Generator().manual_seed(int(rng.integers(2**62)))
    probe = make_env(env)
    low, high = (
        probe.action_space.low.astype(np.float32),
        probe.action_space.high.astype(np.float32),
    )
    probe.close()

    def act(obs):
        if policy is None:
            return torch.as_tensor(rng.uniform(low, high, size=(obs.shape[0], low.size)))
        return policy.act(obs, True) if deterministic else policy.sample(obs, generator=noise)[0]

    first_seed = int(rng.integers(2**31))
    cpu = torch.device("cpu")
    return common.evaluate(act, env, episodes, first_seed, None, None, cpu)["returns"]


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
            f"snapshot {path} does not exist; re-run `tools/collect.py ship` or restore data/ "
            "from git"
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


def simulator():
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
        "simulator": simulator(),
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
            f"no policy snapshots for {env} ship in {common.DATA_ROOT} (only `random` can be "
            "built); "
            f"ship a trained run with `tools/collect.py ship --env {env} --run-dir ...`"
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
