"""Train SAC experts and build D4RL-style datasets from their policy snapshots.

D4RL's MuJoCo datasets (and Minari's) are downloaded at run time, which is
impossible offline. This script rebuilds datasets of the same kind from small
policy snapshots that the repository ships (see README, "Data").

    python collect.py train --env hopper            # hours; checkpoints and resumes
    python collect.py ship --env hopper --run-dir runs/collect/hopper-s1   # -> data/hopper/
    python collect.py build --env hopper --dataset medium-replay
    python collect.py build --all                   # all 15 into the cache (~5 min per 1M steps)

Recipes and choices: docs/data.md.

SAC follows CleanRL's `sac_continuous_action.py` (Haarnoja et al. 2018,
https://arxiv.org/abs/1812.05905): 2x256 ReLU MLPs, batch 256, auto-tuned
entropy, policy updated every 2 steps (twice, to keep one actor step per env
step), both Q heads in one batched matmul, fused Adam.
"""

import hashlib
import json
import os
import random
import shutil
import sys
import time
import zlib

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common
from common import ENV_IDS, UserError, make_env

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def parse_train_args(argv):
    p = common.ArgumentParser(prog="collect.py train", description="Train a SAC expert and save actor snapshots.")
    p.add_argument("--env", choices=sorted(ENV_IDS), required=True, help="environment short name")
    p.add_argument("--seed", type=int, default=1, help="seed of the SAC run")
    p.add_argument("--total-steps", type=int, default=1_000_000, help="environment steps (one update each)")
    p.add_argument("--learning-starts", type=int, default=5000, help="uniform-random steps before updates begin")
    p.add_argument("--buffer-size", type=int, default=1_000_000, help="replay buffer capacity")
    p.add_argument("--batch-size", type=int, default=256, help="SAC minibatch size")
    p.add_argument("--gamma", type=float, default=0.99, help="discount factor")
    p.add_argument("--tau", type=float, default=0.005, help="target network Polyak rate")
    p.add_argument("--policy-lr", type=float, default=3e-4, help="actor and temperature learning rate")
    p.add_argument("--q-lr", type=float, default=1e-3, help="critic learning rate")
    p.add_argument("--policy-frequency", type=int, default=2, help="actor update period (delayed, TD3-style)")
    p.add_argument("--snapshot-every", type=int, default=10_000, help="save + evaluate an actor snapshot every N steps")
    p.add_argument(
        "--snapshot-eval-episodes", type=int, default=5, help="deterministic episodes per snapshot evaluation"
    )
    p.add_argument("--checkpoint-every", type=int, default=50_000, help="write the resumable checkpoint every N steps")
    p.add_argument("--run-dir", default=None, help="where snapshots/checkpoint go (default runs/collect/<env>-s<seed>)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (1 = best for 2x256 nets)")
    p.add_argument("--no-progress", action="store_true", help="disable the tqdm bar (for log files)")
    args = p.parse_args(argv)
    for name in ("total_steps", "batch_size", "snapshot_every", "checkpoint_every", "buffer_size"):
        if getattr(args, name) <= 0:
            p.error(f"--{name.replace('_', '-')} must be > 0")
    if args.run_dir is None:
        args.run_dir = os.path.join("runs", "collect", f"{args.env}-s{args.seed}")
    return args


# ---------------------------------------------------------------- networks
class Actor(nn.Module):
    """Tanh-squashed Gaussian policy; also what a shipped snapshot holds."""

    def __init__(self, obs_dim, act_dim, action_low, action_high, hidden=256):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mean = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        low, high = torch.as_tensor(action_low, dtype=torch.float32), torch.as_tensor(action_high, dtype=torch.float32)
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


class DoubleQ(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden=256):
        super().__init__()
        self.layers = nn.ModuleList(
            [
                common.EnsembleLinear(2, obs_dim + act_dim, hidden),
                common.EnsembleLinear(2, hidden, hidden),
                common.EnsembleLinear(2, hidden, 1),
            ]
        )

    def forward(self, obs, act):  # -> [2, batch]
        x = torch.cat([obs, act], -1)
        x = F.relu(self.layers[0](x))
        x = F.relu(self.layers[1](x))
        return self.layers[2](x).squeeze(-1)


def snapshot_payload(actor, env, step, returns):
    return {
        "format": "irl-sac-actor-v1",
        "env": env,
        "env_id": ENV_IDS[env],
        "step": step,
        "eval_returns": [float(r) for r in returns],
        "obs_dim": actor.net[0].in_features,
        "act_dim": actor.mean.out_features,
        "hidden": actor.net[0].out_features,
        "state_dict": {k: v.detach().clone() for k, v in actor.state_dict().items()},
    }


def load_snapshot(path):
    """Load an actor snapshot -> (Actor in eval mode, metadata dict)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UserError(f"snapshot {path} does not exist; re-run `collect.py ship` or restore data/ from git")
    except Exception as e:  # a truncated zip raises RuntimeError, a foreign pickle UnpicklingError
        raise UserError(f"snapshot {path} is unreadable ({str(e).splitlines()[0]}); restore it from git")
    if not isinstance(payload, dict) or payload.get("format") != "irl-sac-actor-v1":
        raise UserError(f"{path} is not an actor snapshot written by collect.py train")
    # action_scale/bias are buffers in the state dict; the bounds given here only fix their shape
    ones = np.ones(payload["act_dim"])
    actor = Actor(payload["obs_dim"], payload["act_dim"], -ones, ones, payload["hidden"])
    actor.load_state_dict(payload["state_dict"])
    actor.eval()
    return actor, {k: v for k, v in payload.items() if k != "state_dict"}


@torch.no_grad()
def evaluate_actor(actor, env, episodes, seed, deterministic=True):
    """Plain sequential evaluation (used while training; cheap next to SAC updates)."""
    e = make_env(env)
    returns = []
    for ep in range(episodes):
        obs, _ = e.reset(seed=seed + ep)
        done, total = False, 0.0
        while not done:
            a = actor.act(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic)[0].numpy()
            obs, r, term, trunc, _ = e.step(a)
            total += r
            done = term or trunc
        returns.append(total)
    e.close()
    return returns


# ---------------------------------------------------------------- SAC training
def train(args):
    torch.set_num_threads(args.threads)
    os.makedirs(os.path.join(args.run_dir, "snapshots"), exist_ok=True)
    ckpt_path = os.path.join(args.run_dir, "checkpoint.pt")
    manifest_path = os.path.join(args.run_dir, "snapshots.json")

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    env = make_env(args.env, seed=args.seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high

    actor = Actor(obs_dim, act_dim, low, high)
    qf = DoubleQ(obs_dim, act_dim)
    qf_target = DoubleQ(obs_dim, act_dim)
    qf_target.load_state_dict(qf.state_dict())
    q_opt = torch.optim.Adam(qf.parameters(), lr=args.q_lr, fused=True)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.policy_lr, fused=True)
    target_entropy = -float(act_dim)
    log_alpha = torch.zeros(1, requires_grad=True)
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.policy_lr)

    cap = min(args.buffer_size, args.total_steps)
    buf = {
        "obs": torch.zeros(cap, obs_dim),
        "next_obs": torch.zeros(cap, obs_dim),
        "actions": torch.zeros(cap, act_dim),
        "rewards": torch.zeros(cap),
        "terminals": torch.zeros(cap),
    }
    manifest = []
    start_step, episode = 0, 0
    if os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        actor.load_state_dict(ck["actor"])
        qf.load_state_dict(ck["qf"])
        qf_target.load_state_dict(ck["qf_target"])
        q_opt.load_state_dict(ck["q_opt"])
        actor_opt.load_state_dict(ck["actor_opt"])
        alpha_opt.load_state_dict(ck["alpha_opt"])
        with torch.no_grad():
            log_alpha.copy_(ck["log_alpha"])
        n = ck["size"]
        for k in buf:
            buf[k][:n] = ck["buffer"][k]
        start_step, episode = ck["step"], ck["episode"]
        torch.set_rng_state(ck["torch_rng"])
        np.random.set_state(ck["numpy_rng"])
        random.setstate(ck["python_rng"])
        manifest = ck["manifest"]
        print(f"resumed {ckpt_path} at step {start_step}", flush=True)
    # An env's internal state cannot be checkpointed; a resumed run starts a new
    # episode (the interrupted episode's transitions are already in the buffer).
    obs, _ = env.reset(seed=args.seed + 1000 * episode)

    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(os.path.join(args.run_dir, "tb"))
    bar = tqdm(
        total=args.total_steps, initial=start_step, disable=args.no_progress, desc=f"SAC {args.env}", smoothing=0.05
    )
    ep_return, ep_len = 0.0, 0
    t0, t0_step = time.time(), start_step
    q_params, q_target_params = list(qf.parameters()), list(qf_target.parameters())

    for step in range(start_step, args.total_steps):
        if step < args.learning_starts:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                action = actor.act(torch.as_tensor(obs, dtype=torch.float32)[None], False)[0].numpy()
        next_obs, reward, term, trunc, _ = env.step(action)
        i = step % cap
        buf["obs"][i] = torch.as_tensor(obs)
        buf["next_obs"][i] = torch.as_tensor(next_obs)
        buf["actions"][i] = torch.as_tensor(action)
        buf["rewards"][i] = float(reward)
        buf["terminals"][i] = float(term)
        ep_return += reward
        ep_len += 1
        obs = next_obs
        if term or trunc:
            writer.add_scalar("charts/episodic_return", ep_return, step)
            writer.add_scalar("charts/episodic_length", ep_len, step)
            bar.set_postfix(ret=f"{ep_return:.0f}", refresh=False)
            episode += 1
            ep_return, ep_len = 0.0, 0
            obs, _ = env.reset()

        if step >= args.learning_starts:
            idx = torch.randint(0, min(step + 1, cap), (args.batch_size,))
            b_obs, b_next, b_act = buf["obs"][idx], buf["next_obs"][idx], buf["actions"][idx]
            b_rew, b_term = buf["rewards"][idx], buf["terminals"][idx]
            alpha = log_alpha.detach().exp()
            with torch.no_grad():
                next_a, next_logp = actor.sample(b_next)
                next_q = qf_target(b_next, next_a).min(0).values - alpha * next_logp
                target = b_rew + args.gamma * (1 - b_term) * next_q
            q_loss = F.mse_loss(qf(b_obs, b_act), target.expand(2, -1), reduction="none").mean(1).sum()
            q_opt.zero_grad(set_to_none=True)
            q_loss.backward()
            q_opt.step()

            if step % args.policy_frequency == 0:
                # The critic is a constant here: freezing its parameters skips their
                # weight gradients (~10% of the actor step measured on this CPU).
                for p_ in q_params:
                    p_.requires_grad_(False)
                for _ in range(args.policy_frequency):
                    a, logp = actor.sample(b_obs)
                    actor_loss = (alpha * logp - qf(b_obs, a).min(0).values).mean()
                    actor_opt.zero_grad(set_to_none=True)
                    actor_loss.backward()
                    actor_opt.step()
                    # Temperature loss reuses this step's log-probs (CleanRL draws a
                    # fresh sample; same expectation, one actor forward fewer).
                    alpha_loss = -(log_alpha.exp() * (logp.detach() + target_entropy)).mean()
                    alpha_opt.zero_grad(set_to_none=True)
                    alpha_loss.backward()
                    alpha_opt.step()
                    alpha = log_alpha.detach().exp()
                for p_ in q_params:
                    p_.requires_grad_(True)
            with torch.no_grad():
                torch._foreach_lerp_(q_target_params, q_params, args.tau)

            if step % 1000 == 0:
                sps = (step + 1 - t0_step) / (time.time() - t0)
                writer.add_scalar("losses/qf_loss", q_loss.item(), step)
                writer.add_scalar("losses/actor_loss", actor_loss.item(), step)
                writer.add_scalar("losses/alpha", alpha.item(), step)
                writer.add_scalar("charts/updates_per_second", sps, step)

        done_steps = step + 1
        if done_steps % args.snapshot_every == 0:
            returns = evaluate_actor(actor, args.env, args.snapshot_eval_episodes, seed=10_000 + done_steps)
            name = f"step{done_steps:07d}.pt"
            common.save_checkpoint(
                os.path.join(args.run_dir, "snapshots", name), snapshot_payload(actor, args.env, done_steps, returns)
            )
            manifest.append(
                {
                    "step": done_steps,
                    "file": name,
                    "eval_return_mean": float(np.mean(returns)),
                    "eval_return_std": float(np.std(returns)),
                }
            )
            with common.atomic_write(manifest_path) as tmp, open(tmp, "w") as f:
                json.dump(
                    {
                        "env": args.env,
                        "seed": args.seed,
                        "snapshot_every": args.snapshot_every,
                        "learning_starts": args.learning_starts,
                        "snapshots": manifest,
                    },
                    f,
                    indent=1,
                )
            writer.add_scalar("eval/return", float(np.mean(returns)), done_steps)
            print(
                f"step {done_steps}: eval return {np.mean(returns):.1f} +- {np.std(returns):.1f} "
                f"({(done_steps - t0_step) / (time.time() - t0):.0f} steps/s)",
                flush=True,
            )
        if done_steps % args.checkpoint_every == 0 or done_steps == args.total_steps:
            n = min(done_steps, cap)
            common.save_checkpoint(
                ckpt_path,
                {
                    "actor": actor.state_dict(),
                    "qf": qf.state_dict(),
                    "qf_target": qf_target.state_dict(),
                    "q_opt": q_opt.state_dict(),
                    "actor_opt": actor_opt.state_dict(),
                    "alpha_opt": alpha_opt.state_dict(),
                    "log_alpha": log_alpha.detach().clone(),
                    "buffer": {k: v[:n].clone() for k, v in buf.items()},
                    "size": n,
                    "step": done_steps,
                    "episode": episode,
                    "manifest": manifest,
                    "torch_rng": torch.get_rng_state(),
                    "numpy_rng": np.random.get_state(),
                    "python_rng": random.getstate(),
                },
            )
        bar.update(1)
    bar.close()
    writer.close()
    return manifest


# ---------------------------------------------------------------- shipped snapshots
# The repository ships, per env, data/<env>/manifest.json and the actor snapshots it
# names; an env var (or, in tests, this constant) points elsewhere.
DATA_ROOT = os.environ.get("OFFLINE_IRL_SNAPSHOTS") or os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")
MANIFEST_FORMAT = "irl-snapshots-v1"
DATASET_FORMAT = "irl-d4rl-v1"
DEFAULT_SEED = 0
DEFAULT_SIZE = 1_000_000
NUM_ENVS = 16
RECIPES = {
    "expert": "1M steps of the expert snapshot, actions sampled from its tanh-Gaussian",
    "medium": "1M steps of the medium snapshot (first to reach 1/3 of the expert's normalised return), sampled",
    "medium-replay": "uniform actions for the run's learning_starts steps, then each snapshot up to medium sampled "
    "for the env steps of its training interval",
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
        raise UserError(f"{path} is unreadable ({e}); restore it from git or re-run `collect.py ship`")
    if manifest.get("format") != MANIFEST_FORMAT:
        raise UserError(f"{path}: format {manifest.get('format')!r} is not {MANIFEST_FORMAT}; re-run `collect.py ship`")
    return manifest


def has_snapshots(env):
    return read_manifest(env) is not None


def reference_returns(env):
    """(random, expert) mean returns measured when the snapshots were shipped, or None."""
    manifest = read_manifest(env)
    if manifest is None:
        return None
    ref = manifest["reference"]
    return ref["random_return_mean"], ref["expert_return_mean"]


def _shipped_snapshot(env, file):
    return load_snapshot(os.path.join(snapshot_dir(env), file))[0]


def _seed_stream(seed, name):
    """Independent, reproducible random stream per (seed, purpose): the medium and
    expert datasets of one seed do not share start states or noise."""
    return np.random.SeedSequence([seed, zlib.crc32(name.encode())])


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
    env, schedule, seed, rows=None, episodes=None, num_envs=NUM_ENVS, deterministic=False, progress=False, desc=None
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
    buffers = [_EpisodeBuffer(envs[0].spec.max_episode_steps, obs_dim, act_dim, model.nq, model.nv) for _ in range(n)]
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
            which = np.minimum(np.searchsorted(ends, taken + np.arange(len(idx)), side="right"), len(policies) - 1)
            actions = np.empty((len(idx), act_dim), np.float32)
            for k in np.unique(which):
                sel = which == k
                if policies[k] is None:
                    actions[sel] = rng.uniform(low, high, size=(int(sel.sum()), act_dim))
                else:
                    o = torch.as_tensor(obs[idx[sel]], dtype=torch.float32)
                    a = policies[k].act(o, True) if deterministic else policies[k].sample(o, generator=noise)[0]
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
            if (rows is not None and out_rows >= rows) or (episodes is not None and len(out) == episodes):
                return out
    finally:
        bar.close()
        for e in envs:
            e.close()


def evaluate_returns(env, policy, episodes, seed, deterministic=False, num_envs=NUM_ENVS):
    """Returns of `episodes` episodes of `policy` (None = uniform random), vectorised."""
    eps = rollout(env, [(0, policy)], seed, episodes=episodes, num_envs=num_envs, deterministic=deterministic)
    return np.array([ep["rewards"].sum(dtype=np.float64) for ep in eps])


def _concat(episodes, rows):
    """Episodes -> one dict of exactly `rows` transitions. The last episode is cut at
    the budget; flags are only set at true episode ends, so the cut part carries
    neither and readers treat it as an incomplete trajectory."""
    return {k: np.concatenate([ep[k] for ep in episodes])[:rows] for k in episodes[0]}


# ---------------------------------------------------------------- dataset builder
def _sha256(path):
    try:
        with open(path, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()
    except FileNotFoundError:
        raise UserError(f"snapshot {path} does not exist; re-run `collect.py ship` or restore data/ from git")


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


def _metadata(env, dataset, manifest, seed, size):
    """metadata/* of a built file; equal metadata means equal arrays, so a cached file
    whose metadata matches need not be rebuilt."""
    if dataset == "medium-expert":
        medium, expert = (_metadata(env, part, manifest, seed, size) for part in ("medium", "expert"))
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
        "policy_files": ",".join(used) or "uniform",
        "policy_steps": np.array([steps[f] for f in used], np.int64),
        "policy_sha256": ",".join(_sha256(os.path.join(snapshot_dir(env), f))[:16] for f in used),
    }


def _roll_recipe(env, dataset, manifest, seed, size, progress, num_envs):
    files, rows = _plan(env, dataset, manifest, size)
    loaded = {f: _shipped_snapshot(env, f) for _, f in files if f is not None}
    schedule = [(until, loaded.get(f)) for until, f in files]
    episodes = rollout(
        env,
        schedule,
        _seed_stream(seed, dataset),
        rows=rows,
        num_envs=num_envs,
        progress=progress,
        desc=f"{env}-{dataset}",
    )
    return _concat(episodes, rows)


def _cached_matches(path, meta):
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
    that no longer ship (data/ was re-shipped), so that load_dataset rebuilds it
    instead of silently training on stale data. The file's own seed and size count
    as its identity: a cache built with `build --seed 5` is current, not stale."""
    import h5py

    manifest = read_manifest(env)
    if manifest is None and dataset != "random":
        return True  # no snapshots to compare with: the cached file is all there is
    try:
        with h5py.File(path, "r") as f:
            seed, size = int(f["metadata/seed"][()]), int(f["metadata/size_arg"][()])
    except (OSError, KeyError, ValueError):
        return True  # not one of ours: read_d4rl_hdf5 and check_dataset judge it
    return _cached_matches(path, _metadata(env, dataset, manifest, seed, size or None))


def _read_built(path):
    import h5py

    with h5py.File(path, "r") as f:
        data = {k: f[k][()] for k in common.D4RL_KEYS}
        data.update(qpos=f["infos/qpos"][()], qvel=f["infos/qvel"][()])
    return data


def build_dataset(env, dataset, path, seed=DEFAULT_SEED, size=None, progress=True, num_envs=NUM_ENVS):
    """Build a built-in dataset from the shipped snapshots and write it to `path`.

    Deterministic in `seed`; `size` (transitions per rollout recipe) overrides the
    recipe's length, for tests. Written atomically in D4RL's hdf5 layout."""
    if env not in ENV_IDS:
        raise UserError(f"unknown env {env!r}; choose one of: {', '.join(ENV_IDS)}")
    if dataset not in common.BUILTIN_DATASETS:
        raise UserError(f"unknown dataset {dataset!r}; built-in ones are: {', '.join(common.BUILTIN_DATASETS)}")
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
                # `build --all` has just made these two; reading them saves 2M env steps
                sibling = common.builtin_path(env, part, os.path.dirname(path))
                if _cached_matches(sibling, _metadata(env, part, manifest, seed, size)):
                    parts.append(_read_built(sibling))
                else:
                    parts.append(_roll_recipe(env, part, manifest, seed, size, progress, num_envs))
            # the medium half's budget-cut last episode must not run into the first
            # expert episode: it ends there, as a timeout (its successor is real)
            parts[0]["timeouts"][-1] |= ~parts[0]["terminals"][-1]
            data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        else:
            data = _roll_recipe(env, dataset, manifest, seed, size, progress, num_envs)
    finally:
        torch.set_num_threads(threads)
    infos = {"qpos": data.pop("qpos"), "qvel": data.pop("qvel")}
    metadata = _metadata(env, dataset, manifest, seed, size)
    ref = reference_returns(env)
    if ref is not None:
        # the normalisation travels with the file, as Minari's does; not part of the
        # file's identity (_metadata), since re-measured references leave the arrays alone
        metadata.update(ref_min_score=ref[0], ref_max_score=ref[1])
    common.write_d4rl_hdf5(path, {**data, "infos": infos, "metadata": metadata})
    return path


def dataset_summary(env, path):
    """The numbers of the README's table for one built file."""
    data = common.read_d4rl_hdf5(path)
    returns = common.episode_returns(data)
    ref = reference_returns(env)
    summary = {
        "transitions": len(data["rewards"]),
        "episodes": len(returns),
        "return_mean": float(returns.mean()) if len(returns) else float("nan"),
        "return_min": float(returns.min()) if len(returns) else float("nan"),
        "return_max": float(returns.max()) if len(returns) else float("nan"),
    }
    summary["normalized"] = float(common.normalized_score(env, summary["return_mean"], ref)) if ref else None
    summary["d4rl_normalized"] = float(common.normalized_score(env, summary["return_mean"], common.D4RL_REF[env]))
    return summary


# ---------------------------------------------------------------- build command
def parse_build_args(argv):
    p = common.ArgumentParser(
        prog="collect.py build", description="Build built-in datasets from the shipped snapshots."
    )
    p.add_argument("--env", default=None, help=f"one of {', '.join(ENV_IDS)}")
    p.add_argument("--dataset", default="all", help=f"one of {', '.join(common.BUILTIN_DATASETS)}, or all")
    p.add_argument(
        "--all", action="store_true", help="every env and dataset (envs without shipped snapshots: random only)"
    )
    p.add_argument(
        "--data-dir", default=None, help=f"cache folder (default ${common.DATA_DIR_ENV} or ~/.cache/offline-irl)"
    )
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the rollouts")
    p.add_argument(
        "--size", type=int, default=None, help="transitions per recipe instead of the recipe's own (quick looks)"
    )
    p.add_argument("--num-envs", type=int, default=NUM_ENVS, help="envs stepped together")
    p.add_argument("--force", action="store_true", help="rebuild even when the cached file matches")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (for log files)")
    p.add_argument("--table", action="store_true", help="end with the README's markdown table of what was built")
    args = p.parse_args(argv)
    if args.all == (args.env is not None):
        raise UserError("give either --env NAME (with --dataset) or --all")
    if args.env is not None and args.env not in ENV_IDS:
        raise UserError(f"unknown env {args.env!r}; choose one of: {', '.join(ENV_IDS)}")
    if args.dataset != "all" and args.dataset not in common.BUILTIN_DATASETS:
        raise UserError(f"unknown dataset {args.dataset!r}; choose one of: {', '.join(common.BUILTIN_DATASETS)}, all")
    if args.num_envs <= 0 or (args.size is not None and args.size <= 0):
        raise UserError("--num-envs and --size must be > 0")
    if args.data_dir is None and (args.seed != DEFAULT_SEED or args.size is not None):
        # the default cache is what load_dataset reads as *the* built-in dataset
        raise UserError(
            "--seed/--size other than the defaults need an explicit --data-dir, "
            "so they do not replace the built-in datasets in the cache"
        )
    return args


def build_command(args):
    torch.set_num_threads(1)
    envs = list(ENV_IDS) if args.all else [args.env]
    datasets = common.BUILTIN_DATASETS if args.dataset == "all" else (args.dataset,)
    if not args.all and not has_snapshots(args.env) and datasets != ("random",):
        raise UserError(f"no policy snapshots for {args.env} ship in {DATA_ROOT}; only `--dataset random` can be built")
    # medium-expert last: it reads the medium and expert files just built
    datasets = sorted(datasets, key=lambda d: d == "medium-expert")
    rows = []
    for env in envs:
        for dataset in datasets:
            if dataset != "random" and not has_snapshots(env):
                print(f"{env}-{dataset}: skipped, no policy snapshots ship for {env}", flush=True)
                continue
            path = common.builtin_path(env, dataset, args.data_dir)
            t0 = time.time()
            if not args.force and _cached_matches(
                path, _metadata(env, dataset, read_manifest(env), args.seed, args.size)
            ):
                how = "cached"
            else:
                build_dataset(
                    env,
                    dataset,
                    path,
                    seed=args.seed,
                    size=args.size,
                    progress=not args.no_progress,
                    num_envs=args.num_envs,
                )
                how = f"built in {time.time() - t0:.0f} s"
            s = dataset_summary(env, path)
            score = "n/a" if s["normalized"] is None else f"{s['normalized']:.1f}"
            print(
                f"{env}-{dataset}: {s['transitions']} transitions, {s['episodes']} episodes, return mean "
                f"{s['return_mean']:.1f} min {s['return_min']:.1f} max {s['return_max']:.1f}, normalized {score} "
                f"(D4RL ref {s['d4rl_normalized']:.1f}), {path} [{how}]",
                flush=True,
            )
            rows.append((env, dataset, s, score))
    if args.table:
        print(
            "\n| env | dataset | transitions | episodes | mean return | normalized | D4RL-normalized "
            "| random / expert ref |"
        )
        print("|---|---|---:|---:|---:|---:|---:|---|")
        for env, dataset, s, score in rows:
            ref = reference_returns(env)
            refs = "n/a" if ref is None else f"{ref[0]:.1f} / {ref[1]:.1f}"
            print(
                f"| {env} | {dataset} | {s['transitions']} | {s['episodes']} | {s['return_mean']:.1f} | {score} "
                f"| {s['d4rl_normalized']:.1f} | {refs} |"
            )


# ---------------------------------------------------------------- ship command
def parse_ship_args(argv):
    p = common.ArgumentParser(
        prog="collect.py ship",
        description="Pick the expert and medium snapshots of a training run, measure the "
        "reference returns and copy what the datasets need into data/<env>/.",
    )
    p.add_argument("--env", required=True, help=f"one of {', '.join(ENV_IDS)}")
    p.add_argument("--run-dir", required=True, help="folder of a `collect.py train` run (snapshots.json, snapshots/)")
    p.add_argument("--data-root", default=None, help="where <env>/manifest.json goes (default: the repository's data/)")
    p.add_argument(
        "--expert-candidates", type=int, default=5, help="the expert is the best of the run's last N snapshots"
    )
    p.add_argument(
        "--expert-step",
        type=int,
        default=None,
        help="pin the expert to the snapshot of this training step (recorded in the manifest's command)",
    )
    p.add_argument(
        "--reference-actions",
        choices=["deterministic", "stochastic"],
        default="deterministic",
        help="how the expert acts for the normalised score's 100 (SAC experts are rated deterministically)",
    )
    p.add_argument(
        "--select-episodes", type=int, default=10, help="episodes per snapshot when choosing expert and medium"
    )
    p.add_argument("--reference-episodes", type=int, default=100, help="episodes of the random and expert references")
    p.add_argument(
        "--medium-fraction", type=float, default=1 / 3, help="medium = first snapshot at this normalised return"
    )
    p.add_argument("--max-replay-snapshots", type=int, default=20, help="at most this many snapshots for medium-replay")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the evaluations")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.env not in ENV_IDS:
        raise UserError(f"unknown env {args.env!r}; choose one of: {', '.join(ENV_IDS)}")
    for name in ("expert_candidates", "select_episodes", "reference_episodes", "max_replay_snapshots"):
        if getattr(args, name) <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    common.check_range("medium-fraction", args.medium_fraction, 0, 1, low_open=True)
    return args


def _copy_atomic(src, dst):
    with common.atomic_write(dst) as tmp:
        shutil.copyfile(src, tmp)


def ship(args):
    torch.set_num_threads(1)
    run_manifest = os.path.join(args.run_dir, "snapshots.json")
    if not os.path.isfile(run_manifest):
        raise UserError(f"{run_manifest} does not exist; --run-dir must be a `collect.py train` run folder")
    with open(run_manifest) as f:
        run = json.load(f)
    if run["env"] != args.env:
        raise UserError(f"{args.run_dir} trained {run['env']}, not {args.env}")
    snaps = sorted(run["snapshots"], key=lambda s: s["step"])
    if not snaps:
        raise UserError(f"{args.run_dir} has no snapshots yet; wait for the first evaluation")
    snap_path = lambda s: os.path.join(args.run_dir, "snapshots", s["file"])  # noqa: E731
    policies, measured = {}, {}

    def measure(snap, episodes, purpose, deterministic=False):
        key = (snap and snap["file"], episodes, purpose, deterministic)
        if key in measured:  # the medium scan re-visits expert candidates
            return measured[key]
        policy = None
        if snap is not None:
            policy = policies.setdefault(snap["file"], load_snapshot(snap_path(snap))[0])
        returns = evaluate_returns(args.env, policy, episodes, _seed_stream(args.seed, purpose), deterministic)
        measured[key] = {"return_mean": float(returns.mean()), "return_std": float(returns.std()), "episodes": episodes}
        return measured[key]

    def say(msg):
        if not args.no_progress:
            print(msg, flush=True)

    random_ref = measure(None, args.reference_episodes, "ship/random")
    say(f"random: {random_ref['return_mean']:.1f} +- {random_ref['return_std']:.1f}")
    if args.expert_step is None:
        candidate_snaps = snaps[-args.expert_candidates :]
    else:
        candidate_snaps = [s for s in snaps if s["step"] == args.expert_step]
        if not candidate_snaps:
            raise UserError(
                f"--expert-step {args.expert_step}: {args.run_dir} has no snapshot of that step (it has "
                f"steps {snaps[0]['step']}..{snaps[-1]['step']} every {run['snapshot_every']})"
            )
    candidates = []
    for s in candidate_snaps:
        candidates.append(
            {"step": s["step"], "file": s["file"], **measure(s, args.select_episodes, f"ship/select/{s['step']}")}
        )
        say(
            f"expert candidate step {s['step']}: "
            f"{candidates[-1]['return_mean']:.1f} +- {candidates[-1]['return_std']:.1f}"
        )
    # the best of the last few, on fresh stochastic episodes: the final snapshot alone
    # can sit in one of SAC's temporary dips
    expert = max(candidates, key=lambda c: c["return_mean"])
    expert_snap = next(s for s in snaps if s["step"] == expert["step"])
    expert_ref = measure(expert_snap, args.reference_episodes, "ship/expert")
    expert_det = measure(expert_snap, args.reference_episodes, "ship/expert-deterministic", deterministic=True)
    say(
        f"expert step {expert['step']}: stochastic {expert_ref['return_mean']:.1f} +- {expert_ref['return_std']:.1f}, "
        f"deterministic {expert_det['return_mean']:.1f} +- {expert_det['return_std']:.1f}"
    )
    reference = expert_det if args.reference_actions == "deterministic" else expert_ref
    low, high = random_ref["return_mean"], reference["return_mean"]
    if high <= low:
        raise UserError(
            f"{args.run_dir}: the best snapshot ({high:.1f}) is no better than random ({low:.1f}); train longer"
        )
    target = low + args.medium_fraction * (high - low)
    scan = []
    for s in snaps:
        if s["step"] > expert["step"]:
            break
        scan.append(
            {"step": s["step"], "file": s["file"], **measure(s, args.select_episodes, f"ship/select/{s['step']}")}
        )
        say(f"medium scan step {s['step']}: {scan[-1]['return_mean']:.1f} (target {target:.1f})")
        if scan[-1]["return_mean"] >= target:
            break
    medium = scan[-1]
    # "about 1/3": SAC's returns jump (hopper: 856 at 50k, 2173 at 60k against a target
    # of 1053), so the snapshot just before the first to reach the target wins when closer
    if len(scan) > 1 and abs(scan[-2]["return_mean"] - target) < abs(medium["return_mean"] - target):
        medium = scan[-2]

    up_to_medium = [s for s in snaps if s["step"] <= medium["step"]]
    stride = -(-len(up_to_medium) // args.max_replay_snapshots)
    replay = up_to_medium[stride - 1 :: stride]
    if not replay or replay[-1]["step"] != medium["step"]:
        replay.append(up_to_medium[-1])
    random_until = min(run["learning_starts"], medium["step"])
    schedule = [{"until_step": random_until, "file": None, "step": 0}]
    schedule += [
        {"until_step": s["step"], "file": s["file"], "step": s["step"]} for s in replay if s["step"] > random_until
    ]

    out_dir = os.path.join(args.data_root or DATA_ROOT, args.env)
    os.makedirs(out_dir, exist_ok=True)
    shipped = sorted({expert["file"], medium["file"], *(e["file"] for e in schedule if e["file"])})
    by_file = {s["file"]: s for s in snaps}
    for file in shipped:
        _copy_atomic(snap_path(by_file[file]), os.path.join(out_dir, file))
    manifest = {
        "format": MANIFEST_FORMAT,
        "env": args.env,
        "env_id": ENV_IDS[args.env],
        "command": args.command,
        "source": {
            "run": os.path.basename(os.path.normpath(args.run_dir)),
            "seed": run["seed"],
            "learning_starts": run["learning_starts"],
            "snapshot_every": run["snapshot_every"],
            "last_step": snaps[-1]["step"],
        },
        "selection": {
            "seed": args.seed,
            "select_episodes": args.select_episodes,
            "medium_fraction": args.medium_fraction,
            "expert_candidates": candidates,
            "medium_target_return": target,
            "medium_scan": scan,
            "replay_stride_steps": stride * run["snapshot_every"],
        },
        "expert": {"file": expert["file"], "step": expert["step"]},
        "medium": {"file": medium["file"], "step": medium["step"]},
        "replay_schedule": schedule,
        # By default our normalisation's 100 is the expert acting deterministically, as
        # SAC experts (and D4RL's REF_MAX) are rated; the datasets sample its actions,
        # so the expert dataset itself scores below 100 when noise makes it fall.
        "reference": {
            "random_return_mean": low,
            "random_return_std": random_ref["return_std"],
            "random_episodes": args.reference_episodes,
            "expert_return_mean": high,
            "expert_return_std": reference["return_std"],
            "expert_episodes": args.reference_episodes,
            "expert_actions": args.reference_actions,
            "expert_deterministic_return_mean": expert_det["return_mean"],
            "expert_deterministic_return_std": expert_det["return_std"],
            "expert_stochastic_return_mean": expert_ref["return_mean"],
            "expert_stochastic_return_std": expert_ref["return_std"],
        },
        "snapshots": [
            {
                "file": f,
                "step": by_file[f]["step"],
                "sha256": _sha256(os.path.join(out_dir, f)),
                "train_eval_return_mean": by_file[f]["eval_return_mean"],
            }
            for f in shipped
        ],
    }
    path = os.path.join(out_dir, "manifest.json")
    with common.atomic_write(path) as tmp, open(tmp, "w") as f:
        json.dump(manifest, f, indent=1)
    for stale in os.listdir(out_dir):
        if stale.endswith(".pt") and stale not in shipped:
            os.remove(os.path.join(out_dir, stale))
    size_mb = sum(os.path.getsize(os.path.join(out_dir, f)) for f in shipped) / 1e6
    print(
        f"{args.env}: expert step {expert['step']} ({high:.1f}), medium step {medium['step']} "
        f"({medium['return_mean']:.1f}, target {target:.1f}), random {low:.1f}, "
        f"{len(shipped)} snapshots ({size_mb:.1f} MB) -> {out_dir}",
        flush=True,
    )
    return manifest


COMMANDS = {
    "train": (parse_train_args, train),
    "ship": (parse_ship_args, ship),
    "build": (parse_build_args, build_command),
}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in COMMANDS:
        print(f"usage: python collect.py {{{','.join(COMMANDS)}}} ...  (see --help of each)", file=sys.stderr)
        return 2
    parse, command = COMMANDS[argv[0]]
    try:
        args = parse(argv[1:])
        args.command = "python collect.py " + " ".join(argv)
        command(args)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "interrupted; checkpoints and datasets are written atomically, nothing half-written is left",
            file=sys.stderr,
        )
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
