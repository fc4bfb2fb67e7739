"""Behaviour cloning: the bottom-line baseline of the paper (Table 1, column BC).

Maximum likelihood of expert actions under a tanh-Normal policy; no reward,
no suboptimal data. Paper: "Implicit vs. Explicit Offline Inverse Reinforcement
Learning: A Credit Assignment Perspective", Appendix C and D: BC is trained for
200k steps on 20 expert trajectories. Docs: docs/bc.md.

    python bc.py --env hopper
    python bc.py --env hopper --expert-dataset path/to/hopper_expert.hdf5 \\
        --total-steps 2000 --eval-episodes 2
    python bc.py --env hopper --benchmark 2000     # updates/s, nothing written
"""

import math
from types import SimpleNamespace

import torch
import torch.nn as nn
import torch.nn.functional as F

import common


def build_parser():
    """The command line, flags and checks; parse_args runs it (tools/sweep.py reads
    its flags and defaults)."""
    p = common.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_common_args(p, total_steps=200_000, num_expert_trajs=20)
    g = p.add_argument_group("bc (paper Appendix C)")
    g.add_argument(
        "--batch-size", type=common.POSITIVE_INT, default=256, help="expert (s, a) pairs per step"
    )
    g.add_argument(
        "--actor-lr",
        type=common.POSITIVE_FLOAT,
        default=3e-4,
        help="Adam learning rate of the policy",
    )
    g.add_argument(
        "--grad-clip",
        type=common.NON_NEGATIVE_FLOAT,
        default=1000.0,
        help="gradient-norm clip of the policy update (release: 1000; 0 = off)",
    )
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


# ---------------------------------------------------------------- loss
def bc_loss(actor, obs, actions):
    """Negative log-likelihood of expert actions, -E_E[log pi(a|s)]."""
    return -actor.log_prob(obs, actions).mean()


# ---------------------------------------------------------------- networks
# the authors' release: std in [1e-3, 3] (a fresh policy's std ~0.055), and the pre-tanh mean
# clipped at atanh(1 - ACTION_EPS), so the deterministic action stays inside the open box
LOG_STD_MIN, LOG_STD_MAX = math.log(1e-3), math.log(3.0)
ACTION_EPS = 1e-6  # keeps atanh finite for dataset actions on the bound
MEAN_BOUND = math.atanh(1 - ACTION_EPS)


class Actor(nn.Module):
    """Tanh-Normal policy, 3x256 SiLU, log-std squashed into [LOG_STD_MIN, LOG_STD_MAX], mean
    clipped to [-MEAN_BOUND, MEAN_BOUND].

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
        # log-std: a soft bound (not a hard clamp) so its gradient never dies at the edge
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        return mean.clamp(-MEAN_BOUND, MEAN_BOUND), log_std

    @staticmethod
    def _log_prob_pre_tanh(mean, log_std, pre_tanh):
        gauss = (
            -0.5 * ((pre_tanh - mean) / log_std.exp()).pow(2)
            - log_std
            - 0.5 * math.log(2 * math.pi)
        ).sum(-1)
        # log|d tanh(u)/du| = log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)),
        # stable for large |u|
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


def setup(args):
    """Data, policy and optimiser of a run; shared by main and benchmark."""
    torch.set_num_threads(args.threads)
    device = common.get_device(args.device)
    common.set_seed(args.seed)
    # N random full-length expert trajectories + held-out ones for validation
    expert_all = common.load_dataset(
        args.env, args.expert_dataset, args.data_dir, progress=not args.no_progress
    )
    expert, heldout = common.sample_expert_trajectories(
        expert_all,
        args.num_expert_trajs,
        args.seed,
        source=args.expert_dataset,
        allow_terminated=args.allow_terminated_demos,
    )
    common.record_data(args, expert=expert_all)
    obs_mean, obs_std = common.obs_stats(expert)
    actor = Actor(expert["observations"].shape[1], expert["actions"].shape[1]).to(device)
    return SimpleNamespace(
        device=device,
        obs_mean=obs_mean,
        obs_std=obs_std,
        expert=common.to_tensors(expert, device, obs_mean, obs_std),
        heldout=common.to_tensors(heldout, device, obs_mean, obs_std)
        if len(heldout["observations"])
        else None,
        actor=actor,
        actor_params=list(actor.parameters()),
        actor_opt=torch.optim.Adam(
            actor.parameters(), lr=args.actor_lr, **common.adam_kwargs(device)
        ),
        generator=torch.Generator(device=device).manual_seed(args.seed),
    )


def update(run, args):
    """One maximum-likelihood step on a batch of expert pairs."""
    batch = common.sample_batch(
        run.expert, args.batch_size, run.generator, keys=("observations", "actions")
    )
    loss = bc_loss(run.actor, batch["observations"], batch["actions"])
    common.optimizer_step(run.actor_opt, loss, run.actor_params, args.grad_clip)
    return {"losses/bc_nll": loss.detach()}


def main(args):
    """Setup, then the BC update for --total-steps in the run every script shares (common.train:
    logging, evaluation, checkpoints, resume)."""
    run = setup(args)
    means = common.RunningMeans()  # the open log period travels with the checkpoint
    modules = {"actor": run.actor, "actor_opt": run.actor_opt, "metrics": means}

    def flush(step):  # the period's means, and the NLL on held-out expert trajectories
        logged = means.flush(step)
        if run.heldout is not None:
            with torch.no_grad():
                heldout = bc_loss(run.actor, run.heldout["observations"], run.heldout["actions"])
            logged["losses/heldout_bc_nll"] = heldout.item()
        return logged

    def evaluate(episodes, step):
        return common.evaluate_policy(
            run.actor.act, args, episodes, step, run.obs_mean, run.obs_std, run.device
        )

    return common.train(
        "bc", args, run, modules, step=lambda step: means.add(update(run, args)),
        evaluate=evaluate, flush=flush, model=lambda: {"actor": run.actor.state_dict()},
        dataset=args.expert_dataset,
    )  # fmt: skip


if __name__ == "__main__":
    common.run_cli(main, parse_args)
