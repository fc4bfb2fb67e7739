"""Behaviour cloning: the bottom-line baseline of the paper (Table 1, column BC).

Maximum likelihood of expert actions under a tanh-Normal policy; no reward,
no suboptimal data. Paper: "Implicit vs. Explicit Offline Inverse Reinforcement
Learning: A Credit Assignment Perspective", Appendix C and D: BC is trained for
200k steps on 20 expert trajectories. Docs: docs/bc.md.

    python bc.py --env hopper
    python bc.py --env hopper --expert-dataset path/to/hopper_expert.hdf5 --total-steps 2000 --eval-episodes 2
"""

import math
import os
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

import common


def parse_args(argv=None):
    p = common.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(p, total_steps=200_000, num_expert_trajs=20, eval_every=10_000, dataset="medium-replay")
    g = p.add_argument_group("bc")
    g.add_argument("--batch-size", type=int, default=256, help="expert (s, a) pairs per step")
    g.add_argument("--actor-lr", type=float, default=3e-4, help="Adam learning rate of the policy")
    g.add_argument("--log-every", type=int, default=1000, help="log losses every N steps (the only host sync)")
    args = p.parse_args(argv)
    common.check_common_args(args)
    common.check_range("batch-size", args.batch_size, 0, low_open=True)
    common.check_range("actor-lr", args.actor_lr, 0, low_open=True)
    common.check_range("log-every", args.log_every, 0, low_open=True)
    return args


# ---------------------------------------------------------------- loss
def bc_loss(actor, obs, actions):
    """Negative log-likelihood of expert actions, -E_E[log pi(a|s)]."""
    return -actor.log_prob(obs, actions).mean()


# ---------------------------------------------------------------- networks
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
ACTION_EPS = 1e-6  # keeps atanh finite for dataset actions on the bound


class Actor(nn.Module):
    """Tanh-Normal policy, 3x256 SiLU, log-std squashed into [LOG_STD_MIN, LOG_STD_MAX].

    Actions live in [-1, 1]^d (true of all three MuJoCo tasks)."""

    def __init__(self, obs_dim, act_dim, hidden=256, layers=3):
        super().__init__()
        dims = [obs_dim] + [hidden] * layers
        body = []
        for i, o in zip(dims[:-1], dims[1:]):
            body += [nn.Linear(i, o), nn.SiLU()]
        self.body = nn.Sequential(*body)
        self.head = nn.Linear(hidden, 2 * act_dim)

    def forward(self, obs):
        mean, log_std = self.head(self.body(obs)).chunk(2, -1)
        # soft bound (not a hard clamp) so the gradient never dies at the edge
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        return mean, log_std

    @staticmethod
    def _log_prob_pre_tanh(mean, log_std, pre_tanh):
        gauss = (-0.5 * ((pre_tanh - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        # log|d tanh(u)/du| = log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|
        return gauss - (2 * (math.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1)

    def sample(self, obs, generator=None):
        """Reparameterised sample and its log-density: (action, log_prob)."""
        mean, log_std = self(obs)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        pre_tanh = mean + log_std.exp() * noise
        return torch.tanh(pre_tanh), self._log_prob_pre_tanh(mean, log_std, pre_tanh)

    def log_prob(self, obs, action):
        mean, log_std = self(obs)
        pre_tanh = torch.atanh(action.clamp(-1 + ACTION_EPS, 1 - ACTION_EPS))
        return self._log_prob_pre_tanh(mean, log_std, pre_tanh)

    def act(self, obs):
        """Deterministic action (the mode of the pre-tanh Gaussian), for evaluation."""
        return torch.tanh(self(obs)[0])


# ---------------------------------------------------------------- training
def main(args):
    torch.set_num_threads(args.threads)
    device = common.get_device(args.device)
    common.set_seed(args.seed)

    # ---- data: N random complete expert trajectories + held-out ones for validation
    expert_all = common.load_dataset(args.env, args.expert_dataset, args.data_dir)
    expert, heldout = common.sample_expert_trajectories(
        expert_all, args.num_expert_trajs, args.seed, source=args.expert_dataset
    )
    obs_mean, obs_std = common.obs_stats(expert)
    expert_t = common.to_tensors(expert, device, obs_mean, obs_std)
    heldout_t = common.to_tensors(heldout, device, obs_mean, obs_std) if len(heldout["observations"]) else None
    obs_dim, act_dim = expert["observations"].shape[1], expert["actions"].shape[1]

    actor = Actor(obs_dim, act_dim).to(device)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr, **common.adam_kwargs(device))
    generator = torch.Generator(device=device).manual_seed(args.seed)

    start_step = 0
    if args.resume:
        ckpt = common.load_checkpoint(args.resume)
        actor.load_state_dict(ckpt["actor"])
        actor_opt.load_state_dict(ckpt["actor_opt"])
        generator.set_state(ckpt["generator"])
        common.set_rng_state(ckpt["rng"])
        start_step = ckpt["step"]
    run_dir = common.run_dir_for(args, "bc", dataset=args.expert_dataset)
    logger = common.Logger(run_dir, args, args.track)
    checkpoint_every = args.checkpoint_every or args.eval_every

    def checkpoint(step):
        common.save_checkpoint(
            os.path.join(run_dir, "checkpoint.pt"),
            {
                "actor": actor.state_dict(),
                "actor_opt": actor_opt.state_dict(),
                "generator": generator.get_state(),
                "rng": common.rng_state(),
                "step": step,
                "obs_mean": obs_mean,
                "obs_std": obs_std,
                "args": vars(args),
            },
        )

    def evaluate(episodes, step):
        actor.eval()
        result = common.evaluate(actor.act, args.env, episodes, args.seed * 1000 + step, obs_mean, obs_std, device)
        actor.train()
        return result

    # ---- training loop: losses stay on the device; the host syncs once per log period
    bar = common.progress(args.total_steps, start_step, f"bc {args.env}", args.no_progress)
    loss_sum = torch.zeros((), device=device)
    t0, t0_step = time.time(), start_step
    metrics = {}
    for step in range(start_step + 1, args.total_steps + 1):
        batch = common.sample_batch(expert_t, args.batch_size, generator, keys=("observations", "actions"))
        loss = bc_loss(actor, batch["observations"], batch["actions"])
        actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        actor_opt.step()
        loss_sum += loss.detach()

        if step % args.log_every == 0 or step == args.total_steps:
            period = args.log_every if step % args.log_every == 0 else step % args.log_every
            train_loss = loss_sum / period
            common.check_finite({"losses/bc_nll": train_loss}, step)
            metrics = {
                "losses/bc_nll": train_loss.item(),
                "charts/updates_per_second": (step - t0_step) / (time.time() - t0),
            }
            if heldout_t is not None:
                with torch.no_grad():
                    metrics["losses/heldout_bc_nll"] = bc_loss(
                        actor, heldout_t["observations"], heldout_t["actions"]
                    ).item()
            logger.log(metrics, step)
            loss_sum.zero_()
        if step % args.eval_every == 0 and step != args.total_steps:
            result = evaluate(args.eval_episodes, step)
            logger.log(
                {
                    "eval/return": result["returns"].mean(),
                    "eval/normalized_score": common.iqm(result["normalized"]),
                    "eval/d4rl_normalized_score": common.iqm(result["d4rl_normalized"]),
                },
                step,
            )
            bar.set_postfix(score=f"{common.iqm(result['normalized']):.1f}", refresh=False)
        if step % checkpoint_every == 0 or step == args.total_steps:
            checkpoint(step)
        bar.update(1)
    bar.close()

    # ---- final evaluation: IQM over --final-eval-episodes (paper: 30)
    result = evaluate(args.final_eval_episodes, args.total_steps)
    final = {
        **metrics,
        "eval/return": float(result["returns"].mean()),
        "eval/normalized_score": common.iqm(result["normalized"]),
        "eval/d4rl_normalized_score": common.iqm(result["d4rl_normalized"]),
    }
    logger.log(final, args.total_steps)
    logger.close()
    if args.save_model:
        common.save_checkpoint(
            os.path.join(run_dir, "model.pt"),
            {"actor": actor.state_dict(), "obs_mean": obs_mean, "obs_std": obs_std, "args": vars(args)},
        )
    print(
        f"bc {args.env}: final normalized score (IQM of {args.final_eval_episodes} episodes) "
        f"{final['eval/normalized_score']:.1f}, mean return {final['eval/return']:.1f}, run folder {run_dir}"
    )
    return final


if __name__ == "__main__":
    common.run_cli(main, parse_args)
