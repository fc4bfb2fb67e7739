"""Train SAC experts, ship their policy snapshots, and build the datasets ahead of time.

D4RL's MuJoCo datasets (and Minari's) are downloaded at run time, which is
impossible offline. The repository instead ships small policy snapshots from
which tools/datasets.py builds datasets of the same kind on first use (see README,
"Data"). This script is the maintainers' side: `train` runs SAC and saves actor
snapshots, `ship` picks expert and medium from a run and writes data/<env>/, and
`build` runs tools/datasets.py's builder from the command line.

    python tools/collect.py train --env hopper            # hours; checkpoints and resumes
    python tools/collect.py ship --env hopper --run-dir runs/collect/hopper-s1   # -> data/hopper/
    python tools/collect.py build --env hopper --dataset medium-replay
    python tools/collect.py build --all             # all 15 into the cache (~5 min per 1M steps)

Recipes and choices: docs/data.md.

SAC follows CleanRL's `sac_continuous_action.py` (Haarnoja et al. 2018,
https://arxiv.org/abs/1812.05905): 2x256 ReLU MLPs, batch 256, auto-tuned
entropy, policy updated every 2 steps (twice, to keep one actor step per env
step), both Q heads in one batched matmul, fused Adam.
"""

import json
import os
import random
import shutil
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# a tool of the repository: the scripts and common.py are one folder up
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import common  # noqa: E402
from common import ENV_IDS, UserError, make_env  # noqa: E402
from tools import datasets  # noqa: E402
from tools.datasets import Actor  # noqa: E402


def parse_train_args(argv):
    p = common.ArgumentParser(
        prog="tools/collect.py train", description="Train a SAC expert and save actor snapshots."
    )
    p.add_argument("--env", choices=sorted(ENV_IDS), required=True, help="environment short name")
    p.add_argument("--seed", type=common.SEED, default=1, help="seed of the SAC run")
    p.add_argument(
        "--total-steps",
        type=int,
        default=1_000_000,
        help="environment steps (one update every --update-every)",
    )
    p.add_argument(
        "--learning-starts",
        type=int,
        default=5000,
        help="uniform-random steps before updates begin",
    )
    p.add_argument("--buffer-size", type=int, default=1_000_000, help="replay buffer capacity")
    p.add_argument("--batch-size", type=int, default=256, help="SAC minibatch size")
    p.add_argument("--gamma", type=float, default=0.99, help="discount factor")
    p.add_argument("--tau", type=float, default=0.005, help="target network Polyak rate")
    p.add_argument(
        "--policy-lr", type=float, default=3e-4, help="actor and temperature learning rate"
    )
    p.add_argument("--q-lr", type=float, default=1e-3, help="critic learning rate")
    p.add_argument(
        "--policy-frequency", type=int, default=2, help="actor update period (delayed, TD3-style)"
    )
    p.add_argument(
        "--update-every",
        type=int,
        default=1,
        help="one SAC update per N env steps: N > 1 learns N times slower per env step, the run "
        "whose replay buffer becomes a D4RL-sized medium-replay (docs/data.md)",
    )
    p.add_argument(
        "--snapshot-every",
        type=int,
        default=10_000,
        help="save + evaluate an actor snapshot every N steps",
    )
    p.add_argument(
        "--snapshot-eval-episodes",
        type=int,
        default=5,
        help="deterministic episodes per snapshot evaluation",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=50_000,
        help="write the resumable checkpoint every N steps",
    )
    p.add_argument(
        "--run-dir",
        default=None,
        help="where snapshots/checkpoint go (default runs/collect/<env>-s<seed>)",
    )
    p.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (1 = best for 2x256 nets)"
    )
    p.add_argument(
        "--no-progress", action="store_true", help="disable the tqdm bar (for log files)"
    )
    args = p.parse_args(argv)
    for name in (
        "total_steps",
        "batch_size",
        "snapshot_every",
        "checkpoint_every",
        "buffer_size",
        "update_every",
    ):
        if getattr(args, name) <= 0:
            p.error(f"--{name.replace('_', '-')} must be > 0")
    if args.run_dir is None:
        args.run_dir = os.path.join("runs", "collect", f"{args.env}-s{args.seed}")
    return args


# ---------------------------------------------------------------- networks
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
        "format": datasets.SNAPSHOT_FORMAT,
        "env": env,
        "env_id": ENV_IDS[env],
        "step": step,
        "eval_returns": [float(r) for r in returns],
        "obs_dim": actor.net[0].in_features,
        "act_dim": actor.mean.out_features,
        "hidden": actor.net[0].out_features,
        "state_dict": {k: v.detach().clone() for k, v in actor.state_dict().items()},
    }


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
def _reason(e):
    """First line of an exception's message, for a one-line UserError."""
    lines = str(e).splitlines()
    return lines[0] if lines else type(e).__name__


def _restore(ck, actor, qf, qf_target, q_opt, actor_opt, alpha_opt, log_alpha, buf):
    """Load a training checkpoint's networks, optimisers, temperature, replay buffer and
    random states -> (step, episode, snapshot manifest)."""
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
    torch.set_rng_state(ck["torch_rng"])
    np.random.set_state(ck["numpy_rng"])
    random.setstate(ck["python_rng"])
    return ck["step"], ck["episode"], ck["manifest"]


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
        try:
            ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        # truncated zip: RuntimeError, foreign bytes: UnpicklingError, empty: EOFError
        except Exception as e:
            raise UserError(
                f"{ckpt_path}: cannot read checkpoint ({_reason(e)}); delete it "
                "to start the run over"
            )
        try:
            start_step, episode, manifest = _restore(
                ck, actor, qf, qf_target, q_opt, actor_opt, alpha_opt, log_alpha, buf
            )
        except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as e:
            raise UserError(
                f"{ckpt_path}: the checkpoint does not fit this run ({_reason(e)}); "
                "resume with the flags of the run that wrote it, or delete it to start over"
            )
        if ck.get("update_every", 1) != args.update_every:
            raise UserError(
                f"{ckpt_path} was trained with --update-every {ck.get('update_every', 1)}, not "
                f"{args.update_every}; resume with the flags of the run that wrote it"
            )
        print(f"resumed {ckpt_path} at step {start_step}", flush=True)
    # An env's internal state cannot be checkpointed; a resumed run starts a new
    # episode (the interrupted episode's transitions are already in the buffer).
    obs, _ = env.reset(seed=args.seed + 1000 * episode)

    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(os.path.join(args.run_dir, "tb"))
    bar = tqdm(
        total=args.total_steps,
        initial=start_step,
        disable=args.no_progress,
        desc=f"SAC {args.env}",
        smoothing=0.05,
    )
    ep_return, ep_len = 0.0, 0
    t0, t0_step = time.time(), start_step
    q_params, q_target_params = list(qf.parameters()), list(qf_target.parameters())

    for step in range(start_step, args.total_steps):
        if step < args.learning_starts:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                action = actor.act(torch.as_tensor(obs, dtype=torch.float32)[None], False)[
                    0
                ].numpy()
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

        # `update` counts SAC updates from learning_starts on; with --update-every 1 it is the
        # env step itself, so the schedule (delayed actor, logging) is the usual one
        update = args.learning_starts + (step - args.learning_starts) // args.update_every
        if step >= args.learning_starts and (step - args.learning_starts) % args.update_every == 0:
            idx = torch.randint(0, min(step + 1, cap), (args.batch_size,))
            b_obs, b_next, b_act = buf["obs"][idx], buf["next_obs"][idx], buf["actions"][idx]
            b_rew, b_term = buf["rewards"][idx], buf["terminals"][idx]
            alpha = log_alpha.detach().exp()
            with torch.no_grad():
                next_a, next_logp = actor.sample(b_next)
                next_q = qf_target(b_next, next_a).min(0).values - alpha * next_logp
                target = b_rew + args.gamma * (1 - b_term) * next_q
            q_loss = (
                F.mse_loss(qf(b_obs, b_act), target.expand(2, -1), reduction="none").mean(1).sum()
            )  # fmt: skip
            q_opt.zero_grad(set_to_none=True)
            q_loss.backward()
            q_opt.step()

            if update % args.policy_frequency == 0:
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

            if update % 1000 == 0:
                sps = (step + 1 - t0_step) / (time.time() - t0)
                writer.add_scalar("losses/qf_loss", q_loss.item(), step)
                writer.add_scalar("losses/actor_loss", actor_loss.item(), step)
                writer.add_scalar("losses/alpha", alpha.item(), step)
                writer.add_scalar("charts/updates_per_second", sps / args.update_every, step)

        done_steps = step + 1
        if done_steps % args.snapshot_every == 0:
            returns = evaluate_actor(
                actor, args.env, args.snapshot_eval_episodes, seed=10_000 + done_steps
            )
            name = f"step{done_steps:07d}.pt"
            common.save_checkpoint(
                os.path.join(args.run_dir, "snapshots", name),
                snapshot_payload(actor, args.env, done_steps, returns),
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
                        "update_every": args.update_every,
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
                    "update_every": args.update_every,
                    "torch_rng": torch.get_rng_state(),
                    "numpy_rng": np.random.get_state(),
                    "python_rng": random.getstate(),
                },
            )
        bar.update(1)
    bar.close()
    writer.close()
    return manifest


# ---------------------------------------------------------------- build command
def parse_build_args(argv):
    p = common.ArgumentParser(
        prog="tools/collect.py build",
        description="Build built-in datasets from the shipped snapshots.",
    )
    p.add_argument("--env", default=None, help=f"one of {', '.join(ENV_IDS)}")
    p.add_argument(
        "--dataset",
        default="all",
        help=f"one of {', '.join(common.BUILTIN_DATASETS)}, or all",
    )
    p.add_argument(
        "--all",
        action="store_true",
        help="every env and dataset (envs without shipped snapshots: random only)",
    )
    p.add_argument(
        "--data-dir",
        default=None,
        help=f"cache folder (default ${common.DATA_DIR_ENV} or ~/.cache/offline-irl)",
    )
    p.add_argument(
        "--seed", type=common.SEED, default=datasets.DEFAULT_SEED, help="seed of the rollouts"
    )
    p.add_argument(
        "--size",
        type=int,
        default=None,
        help="transitions per recipe instead of the recipe's own (quick looks)",
    )
    p.add_argument("--num-envs", type=int, default=datasets.NUM_ENVS, help="envs stepped together")
    p.add_argument("--force", action="store_true", help="rebuild even when the cached file matches")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (for log files)")
    p.add_argument(
        "--table",
        action="store_true",
        help="end with the README's markdown table of what was built",
    )
    args = p.parse_args(argv)
    if args.all == (args.env is not None):
        raise UserError("give either --env NAME (with --dataset) or --all")
    if args.env is not None and args.env not in ENV_IDS:
        raise UserError(f"unknown env {args.env!r}; choose one of: {', '.join(ENV_IDS)}")
    if args.dataset != "all" and args.dataset not in common.BUILTIN_DATASETS:
        raise UserError(
            f"unknown dataset {args.dataset!r}; choose one of: "
            f"{', '.join(common.BUILTIN_DATASETS)}, all"
        )
    if args.num_envs <= 0 or (args.size is not None and args.size <= 0):
        raise UserError("--num-envs and --size must be > 0")
    if args.data_dir is None and (args.seed != datasets.DEFAULT_SEED or args.size is not None):
        # the default cache is what load_dataset reads as *the* built-in dataset
        raise UserError(
            "--seed/--size other than the defaults need an explicit --data-dir, "
            "so they do not replace the built-in datasets in the cache"
        )
    return args


def build_command(args):
    torch.set_num_threads(1)
    envs = list(ENV_IDS) if args.all else [args.env]
    names = common.BUILTIN_DATASETS if args.dataset == "all" else (args.dataset,)
    if not args.all and not common.has_snapshots(args.env) and names != ("random",):
        raise UserError(
            f"no policy snapshots for {args.env} ship in {common.DATA_ROOT}; only "
            "`--dataset random` can be built"
        )
    # medium-expert last: it reads the medium and expert files just built
    names = sorted(names, key=lambda d: d == "medium-expert")
    rows = []
    for env in envs:
        for dataset in names:
            if dataset != "random" and not common.has_snapshots(env):
                print(f"{env}-{dataset}: skipped, no policy snapshots ship for {env}", flush=True)
                continue
            path = common.builtin_path(env, dataset, args.data_dir)
            t0 = time.time()
            if not args.force and datasets.cached_matches(
                path,
                datasets.dataset_metadata(
                    env, dataset, common.read_manifest(env), args.seed, args.size
                ),
            ):
                how = "cached"
            else:
                datasets.build_dataset(
                    env,
                    dataset,
                    path,
                    seed=args.seed,
                    size=args.size,
                    progress=not args.no_progress,
                    num_envs=args.num_envs,
                )
                how = f"built in {time.time() - t0:.0f} s"
            s = datasets.dataset_summary(env, path)
            score = "n/a" if s["normalized"] is None else f"{s['normalized']:.1f}"
            print(
                f"{env}-{dataset}: {s['transitions']} transitions, {s['episodes']} episodes "
                f"({100 * s['full_length_share']:.0f}% full length), return mean "
                f"{s['return_mean']:.1f} min {s['return_min']:.1f} max {s['return_max']:.1f}, "
                f"normalized {score} (D4RL ref {s['d4rl_normalized']:.1f}), {path} [{how}]",
                flush=True,
            )
            rows.append((env, dataset, s, score))
    if args.table:
        print(
            "\n| env | dataset | transitions | episodes | full length | mean return | normalized "
            "| D4RL-normalized | random / expert ref |"
        )
        print("|---|---|---:|---:|---:|---:|---:|---:|---|")
        for env, dataset, s, score in rows:
            ref = common.shipped_reference_returns(env)
            refs = "n/a" if ref is None else f"{ref[0]:.1f} / {ref[1]:.1f}"
            print(
                f"| {env} | {dataset} | {s['transitions']} | {s['episodes']} | "
                f"{100 * s['full_length_share']:.0f}% | {s['return_mean']:.1f} | {score} | "
                f"{s['d4rl_normalized']:.1f} | {refs} |"
            )


# ---------------------------------------------------------------- ship command
def parse_ship_args(argv):
    p = common.ArgumentParser(
        prog="tools/collect.py ship",
        description="Pick the expert and medium snapshots of a training run, measure the "
        "reference returns and copy what the datasets need into data/<env>/.",
    )
    p.add_argument("--env", required=True, help=f"one of {', '.join(ENV_IDS)}")
    p.add_argument(
        "--run-dir",
        required=True,
        help="folder of a `tools/collect.py train` run (snapshots.json, snapshots/)",
    )
    p.add_argument(
        "--data-root",
        default=None,
        help="where <env>/manifest.json goes (default: the repository's data/)",
    )
    p.add_argument(
        "--expert-candidates",
        type=int,
        default=5,
        help="the expert is the best of the run's last N snapshots",
    )
    p.add_argument(
        "--expert-step",
        type=int,
        default=None,
        help="pin the expert to the snapshot of this training step (recorded in "
        "the manifest's command)",
    )
    p.add_argument(
        "--reference-actions",
        choices=["deterministic", "stochastic"],
        default="deterministic",
        help="how the expert acts for the normalised score's 100 (SAC experts are "
        "rated deterministically)",
    )
    p.add_argument(
        "--select-episodes",
        type=int,
        default=10,
        help="episodes per snapshot when choosing expert and medium",
    )
    p.add_argument(
        "--expert-select-episodes",
        type=int,
        default=None,
        help="episodes per expert candidate (default: --select-episodes); many, to pick a steady "
        "expert out of an oscillating run by its sampled return without changing the medium scan",
    )
    p.add_argument(
        "--reference-episodes",
        type=int,
        default=100,
        help="episodes of the random and expert references",
    )
    p.add_argument(
        "--medium-fraction",
        type=common.OPEN_UNIT_FLOAT,
        default=1 / 3,
        help="medium = first snapshot at this normalised return",
    )
    p.add_argument(
        "--max-replay-snapshots",
        type=int,
        default=20,
        help="at most this many snapshots for medium-replay",
    )
    p.add_argument(
        "--replay-run-dir",
        default=None,
        help="take medium and medium-replay from this slower-learning run "
        "(`train --update-every N`), the expert and the references from --run-dir (docs/data.md)",
    )
    p.add_argument(
        "--seed",
        type=common.SEED,
        default=datasets.DEFAULT_SEED,
        help="seed of the evaluations",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.env not in ENV_IDS:
        raise UserError(f"unknown env {args.env!r}; choose one of: {', '.join(ENV_IDS)}")
    if args.expert_select_episodes is None:
        args.expert_select_episodes = args.select_episodes
    for name in (
        "expert_candidates",
        "select_episodes",
        "expert_select_episodes",
        "reference_episodes",
        "max_replay_snapshots",
    ):
        if getattr(args, name) <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    return args


def _copy_atomic(src, dst):
    with common.atomic_write(dst) as tmp:
        shutil.copyfile(src, tmp)


def _read_run(run_dir, flag, env, prefix=""):
    """A `tools/collect.py train` run folder: its snapshots.json and its snapshots sorted by step,
    each with its path; `prefix` renames the files (`replay-` for --replay-run-dir, so that they
    cannot collide with the expert run's snapshot of the same step)."""
    path = os.path.join(run_dir, "snapshots.json")
    if not os.path.isfile(path):
        raise UserError(
            f"{path} does not exist; {flag} must be a `tools/collect.py train` run folder"
        )
    with open(path) as f:
        run = json.load(f)
    if run["env"] != env:
        raise UserError(f"{flag} {run_dir} trained {run['env']}, not {env}")
    snaps = sorted(run["snapshots"], key=lambda s: s["step"])
    if not snaps:
        raise UserError(f"{flag} {run_dir} has no snapshots yet; wait for the first evaluation")
    for s in snaps:
        s["path"] = os.path.join(run_dir, "snapshots", s["file"])
        s["file"] = prefix + s["file"]
    return run, snaps


def ship(args):
    torch.set_num_threads(1)
    run, snaps = _read_run(args.run_dir, "--run-dir", args.env)
    replay_run, replay_snaps = run, snaps
    if args.replay_run_dir is not None:
        replay_run, replay_snaps = _read_run(
            args.replay_run_dir, "--replay-run-dir", args.env, "replay-"
        )
    snap_path = lambda s: s["path"]  # noqa: E731
    policies, measured = {}, {}

    def measure(snap, episodes, purpose, deterministic=False):
        key = (snap and snap["file"], episodes, purpose, deterministic)
        if key in measured:  # the medium scan re-visits expert candidates
            return measured[key]
        policy = None
        if snap is not None:
            policy = policies.setdefault(snap["file"], datasets.load_snapshot(snap_path(snap))[0])
        returns = datasets.evaluate_returns(
            args.env, policy, episodes, datasets.seed_stream(args.seed, purpose), deterministic
        )
        measured[key] = {
            "return_mean": float(returns.mean()),
            "return_std": float(returns.std()),
            "episodes": episodes,
        }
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
                f"--expert-step {args.expert_step}: {args.run_dir} has no snapshot of that step "
                f"(it has steps {snaps[0]['step']}..{snaps[-1]['step']} every "
                f"{run['snapshot_every']})"
            )
    candidates = []
    for s in candidate_snaps:
        candidates.append(
            {
                "step": s["step"],
                "file": s["file"],
                **measure(s, args.expert_select_episodes, f"ship/select/{s['step']}"),
            }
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
    expert_det = measure(
        expert_snap, args.reference_episodes, "ship/expert-deterministic", deterministic=True
    )
    say(
        f"expert step {expert['step']}: stochastic {expert_ref['return_mean']:.1f} +- "
        f"{expert_ref['return_std']:.1f}, deterministic {expert_det['return_mean']:.1f} +- "
        f"{expert_det['return_std']:.1f}"
    )
    reference = expert_det if args.reference_actions == "deterministic" else expert_ref
    low, high = random_ref["return_mean"], reference["return_mean"]
    if high <= low:
        raise UserError(
            f"{args.run_dir}: the best snapshot ({high:.1f}) is no better than random "
            f"({low:.1f}); train longer"
        )
    target = low + args.medium_fraction * (high - low)
    scan = []
    for s in replay_snaps:
        if replay_snaps is snaps and s["step"] > expert["step"]:
            break
        scan.append(
            {
                "step": s["step"],
                "file": s["file"],
                **measure(s, args.select_episodes, f"ship/select/{s['step']}"),
            }
        )
        say(f"medium scan step {s['step']}: {scan[-1]['return_mean']:.1f} (target {target:.1f})")
        if scan[-1]["return_mean"] >= target:
            break
    medium = scan[-1]
    if replay_snaps is not snaps and medium["return_mean"] < target:
        raise UserError(
            f"--replay-run-dir {args.replay_run_dir}: no snapshot reaches the medium target "
            f"{target:.1f} (best {max(m['return_mean'] for m in scan):.1f}); train that run longer"
        )
    # "about 1/3": SAC's returns jump (hopper: 856 at 50k, 2173 at 60k against a target
    # of 1053), so the snapshot just before the first to reach the target wins when closer
    if len(scan) > 1 and abs(scan[-2]["return_mean"] - target) < abs(
        medium["return_mean"] - target
    ):
        medium = scan[-2]

    up_to_medium = [s for s in replay_snaps if s["step"] <= medium["step"]]
    stride = -(-len(up_to_medium) // args.max_replay_snapshots)
    replay = up_to_medium[stride - 1 :: stride]
    if not replay or replay[-1]["step"] != medium["step"]:
        replay.append(up_to_medium[-1])
    random_until = min(replay_run["learning_starts"], medium["step"])
    schedule = [{"until_step": random_until, "file": None, "step": 0}]
    schedule += [
        {"until_step": s["step"], "file": s["file"], "step": s["step"]}
        for s in replay
        if s["step"] > random_until
    ]

    out_dir = os.path.join(args.data_root or common.DATA_ROOT, args.env)
    os.makedirs(out_dir, exist_ok=True)
    shipped = sorted({expert["file"], medium["file"], *(e["file"] for e in schedule if e["file"])})
    by_file = {s["file"]: s for s in snaps + (replay_snaps if replay_snaps is not snaps else [])}
    for file in shipped:
        _copy_atomic(snap_path(by_file[file]), os.path.join(out_dir, file))
    manifest = {
        "format": common.MANIFEST_FORMAT,
        "env": args.env,
        "env_id": ENV_IDS[args.env],
        "command": args.command,
        "source": {
            "run": os.path.basename(os.path.normpath(args.run_dir)),
            "seed": run["seed"],
            "learning_starts": run["learning_starts"],
            "snapshot_every": run["snapshot_every"],
            "last_step": snaps[-1]["step"],
            **(
                {}
                if replay_snaps is snaps
                else {
                    "replay_run": os.path.basename(os.path.normpath(args.replay_run_dir)),
                    "replay_seed": replay_run["seed"],
                    "replay_update_every": replay_run.get("update_every", 1),
                    "replay_learning_starts": replay_run["learning_starts"],
                    "replay_last_step": replay_snaps[-1]["step"],
                }
            ),
        },
        "selection": {
            "seed": args.seed,
            "select_episodes": args.select_episodes,
            "expert_select_episodes": args.expert_select_episodes,
            "medium_fraction": args.medium_fraction,
            "expert_candidates": candidates,
            "medium_target_return": target,
            "medium_scan": scan,
            "replay_stride_steps": stride * replay_run["snapshot_every"],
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
                "sha256": datasets.file_sha256(os.path.join(out_dir, f)),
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


# ---------------------------------------------------------------- verify command
def parse_verify_args(argv):
    p = common.ArgumentParser(
        prog="tools/collect.py verify",
        description="Rebuild a cached built-in dataset on this machine and tell whether its "
        "arrays come out the same bytes.",
    )
    p.add_argument("--env", required=True, help=f"one of {', '.join(ENV_IDS)}")
    p.add_argument("--dataset", required=True, help=f"one of {', '.join(common.BUILTIN_DATASETS)}")
    p.add_argument("--data-dir", default=None, help="the cache holding the file to compare with")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (for log files)")
    args = p.parse_args(argv)
    if args.env not in ENV_IDS:
        raise UserError(f"unknown env {args.env!r}; choose one of: {', '.join(ENV_IDS)}")
    if args.dataset not in common.BUILTIN_DATASETS:
        raise UserError(
            f"unknown dataset {args.dataset!r}; choose one of: {', '.join(common.BUILTIN_DATASETS)}"
        )
    return args


def verify_command(args):
    """Rebuild the recipe of the cached file (its seed and size) into a temporary folder and
    compare array by array: 0 when every array has the same bytes, 1 when one differs (then
    each differing array's first row and largest difference, and both builds' machines)."""
    import tempfile

    import h5py

    path = common.builtin_path(args.env, args.dataset, args.data_dir)
    if not os.path.isfile(path):
        raise UserError(
            f"no cached {path} to compare with; build it first (python tools/collect.py build "
            f"--env {args.env} --dataset {args.dataset}) or copy it from the machine that built it"
        )
    with h5py.File(path, "r") as f:
        try:
            seed, size = int(f["metadata/seed"][()]), int(f["metadata/size_arg"][()])
        except KeyError:
            raise UserError(f"{path} was not written by this builder; nothing to rebuild")
        theirs = f["metadata/built_with"][()] if "metadata/built_with" in f else None
    cached = common.read_d4rl_hdf5(path)
    start = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        rebuilt_path = common.builtin_path(args.env, args.dataset, tmp)
        datasets.build_dataset(
            args.env, args.dataset, rebuilt_path, seed=seed, size=size or None,
            progress=not args.no_progress,
        )  # fmt: skip
        rebuilt = common.read_d4rl_hdf5(rebuilt_path)
    differ = []
    for key in common.D4RL_KEYS:
        a, b = np.asarray(cached[key]), np.asarray(rebuilt[key])
        if a.shape != b.shape:
            differ.append(f"{key}: shape {a.shape} here {b.shape}")
        elif a.tobytes() != b.tobytes():
            rows = np.flatnonzero((a != b).reshape(len(a), -1).any(-1))
            gap = float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max())
            differ.append(f"{key}: {len(rows)} rows differ from row {rows[0]}, largest {gap:.3g}")
    print(
        f"{args.env}-{args.dataset} (seed {seed}): rebuilt in {time.time() - start:.0f} s; "
        f"sha256 cached {common.array_fingerprint(cached)[:16]}, "
        f"here {common.array_fingerprint(rebuilt)[:16]}",
        flush=True,
    )
    if not differ:
        print("same bytes: this machine rebuilds the shipped recipe exactly")
        return 0
    print("different bytes:\n  " + "\n  ".join(differ))
    here = json.dumps(datasets.build_environment(), sort_keys=True)
    mine = theirs.decode() if isinstance(theirs, bytes) else theirs
    print(f"  the cached file was built with: {mine or 'not recorded (an older build)'}")
    print(f"  this machine: {here}")
    return 1


COMMANDS = {
    "train": (parse_train_args, train),
    "ship": (parse_ship_args, ship),
    "build": (parse_build_args, build_command),
    "verify": (parse_verify_args, verify_command),
}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in COMMANDS:
        print(
            f"usage: python tools/collect.py {{{','.join(COMMANDS)}}} ...  (see --help of each)",
            file=sys.stderr,
        )
        return 2
    parse, command = COMMANDS[argv[0]]
    try:
        args = parse(argv[1:])
        args.command = "python tools/collect.py " + " ".join(argv)
        rc = command(args)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "interrupted; checkpoints and datasets are written atomically, nothing "
            "half-written is left",
            file=sys.stderr,
        )
        return 130
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":
    sys.exit(main())
