"""Train SAC experts and build D4RL-style datasets from their policy snapshots.

D4RL's MuJoCo datasets (and Minari's) are downloaded at run time, which is
impossible offline. This script rebuilds datasets of the same kind from small
policy snapshots that the repository ships (see README, "Data").

    python collect.py train --env hopper            # hours; checkpoints and resumes
    python collect.py build --env hopper --dataset medium-replay
    python collect.py build --all

SAC follows CleanRL's `sac_continuous_action.py` (Haarnoja et al. 2018,
https://arxiv.org/abs/1812.05905): 2x256 ReLU MLPs, batch 256, auto-tuned
entropy, policy updated every 2 steps (twice, to keep one actor step per env
step), both Q heads in one batched matmul, fused Adam.
"""

import argparse
import json
import os
import random
import sys
import time

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ENV_IDS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def parse_train_args(argv):
    p = argparse.ArgumentParser(prog="collect.py train", description="Train a SAC expert and save actor snapshots.")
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
    p.add_argument("--snapshot-eval-episodes", type=int, default=5, help="deterministic episodes per snapshot evaluation")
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


class EnsembleLinear(nn.Module):
    """`members` independent linear layers evaluated as one batched matmul."""

    def __init__(self, members, in_features, out_features):
        super().__init__()
        bound = 1 / np.sqrt(in_features)  # nn.Linear's default init, per member
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x):  # x: [members, batch, in] or [batch, in] (broadcast to all members)
        if x.dim() == 2:
            x = x.expand(self.weight.shape[0], *x.shape)
        return torch.baddbmm(self.bias, x, self.weight)


class DoubleQ(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden=256):
        super().__init__()
        self.layers = nn.ModuleList(
            [EnsembleLinear(2, obs_dim + act_dim, hidden), EnsembleLinear(2, hidden, hidden), EnsembleLinear(2, hidden, 1)]
        )

    def forward(self, obs, act):  # -> [2, batch]
        x = torch.cat([obs, act], -1)
        x = F.relu(self.layers[0](x))
        x = F.relu(self.layers[1](x))
        return self.layers[2](x).squeeze(-1)


def make_env(env, seed=None):
    e = gym.make(ENV_IDS[env])
    if seed is not None:
        e.reset(seed=seed)
        e.action_space.seed(seed)
    return e


def save_atomic(obj, path):
    tmp = f"{path}.tmp.{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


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
    """Load a shipped actor snapshot -> (Actor in eval mode, metadata dict)."""
    payload = torch.load(path, map_location="cpu", weights_only=True)
    sd = payload["state_dict"]
    actor = Actor(payload["obs_dim"], payload["act_dim"], -np.ones(1), np.ones(1), payload["hidden"])
    actor.load_state_dict(sd)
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
    bar = tqdm(total=args.total_steps, initial=start_step, disable=args.no_progress, desc=f"SAC {args.env}", smoothing=0.05)
    ep_return, ep_len = 0.0, 0
    t0, t0_step = time.time(), start_step
    actor_params, q_params, q_target_params = list(actor.parameters()), list(qf.parameters()), list(qf_target.parameters())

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
            save_atomic(snapshot_payload(actor, args.env, done_steps, returns), os.path.join(args.run_dir, "snapshots", name))
            manifest.append({"step": done_steps, "file": name, "eval_return_mean": float(np.mean(returns)), "eval_return_std": float(np.std(returns))})
            tmp = manifest_path + ".tmp"
            with open(tmp, "w") as f:
                json.dump({"env": args.env, "seed": args.seed, "snapshot_every": args.snapshot_every, "learning_starts": args.learning_starts, "snapshots": manifest}, f, indent=1)
            os.replace(tmp, manifest_path)
            writer.add_scalar("eval/return", float(np.mean(returns)), done_steps)
            print(f"step {done_steps}: eval return {np.mean(returns):.1f} +- {np.std(returns):.1f} "
                  f"({(done_steps - t0_step) / (time.time() - t0):.0f} steps/s)", flush=True)
        if done_steps % args.checkpoint_every == 0 or done_steps == args.total_steps:
            n = min(done_steps, cap)
            save_atomic(
                {
                    "actor": actor.state_dict(), "qf": qf.state_dict(), "qf_target": qf_target.state_dict(),
                    "q_opt": q_opt.state_dict(), "actor_opt": actor_opt.state_dict(), "alpha_opt": alpha_opt.state_dict(),
                    "log_alpha": log_alpha.detach().clone(), "buffer": {k: v[:n].clone() for k, v in buf.items()},
                    "size": n, "step": done_steps, "episode": episode, "manifest": manifest,
                    "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state(), "python_rng": random.getstate(),
                },
                ckpt_path,
            )
        bar.update(1)
    bar.close()
    writer.close()
    return manifest


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in ("train", "build"):
        print("usage: python collect.py {train,build} ...  (see --help of each)", file=sys.stderr)
        return 2
    if argv[0] == "train":
        train(parse_train_args(argv[1:]))
        return 0
    raise SystemExit("collect.py build: not implemented yet")


if __name__ == "__main__":
    sys.exit(main())
