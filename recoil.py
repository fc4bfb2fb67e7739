"""RECOIL: model-free offline IRL with a chi^2 dual critic and an AWR policy
(Sikchi et al. 2023, "Dual RL").

The model-free baseline i-RMIRL sets out to beat. Paper: "Implicit vs. Explicit Offline
Inverse Reinforcement Learning: A Credit Assignment Perspective", eq. 3 (line 119: the
critic objective "has the same form as the RECOIL algorithm"), eq. 17 and Appendix C;
RECOIL itself: https://arxiv.org/abs/2302.08560. One double-Q critic is pushed up on 20
expert trajectories and down on the policy's actions at suboptimal states, and
TD-regularised towards gamma V(s') with no reward (the reward is implicit in Q); the
policy follows it by advantage-weighted regression. Every term, weight and schedule the
paper leaves open comes from the authors' release (../shared/BASELINES.md section 2).
Docs: docs/recoil.md. Read `train_step` top to bottom: it is one iteration of the loop.

    python recoil.py --env hopper
    python recoil.py --env hopper --total-steps 5000 --eval-episodes 2
    python recoil.py --env hopper --benchmark 2000  # updates/s of the training loop,
                                                    # nothing written
"""

import copy
import math
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common

# gradient-penalty weight per env of the authors' release: on for halfcheetah only
# (Appendix C: where a gradient-norm target hurts, "we remove the gradient penalty")
GP_WEIGHTS = {"hopper": 0.0, "halfcheetah": 10.0, "walker2d": 0.0}


def build_parser():
    """The command line, flags and checks; parse_args runs it (tools/sweep.py reads
    its flags and defaults)."""
    # fmt: off
    p = common.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_common_args(p, total_steps=500_000, num_expert_trajs=20)
    positive, non_negative = common.POSITIVE_FLOAT, common.NON_NEGATIVE_FLOAT
    g = p.add_argument_group("RECOIL (paper Appendix C, eq. 17)")
    g.add_argument("--alpha", type=positive, default=0.1,
                   help="fixed: AWR temperature and entropy coefficient of V(s')")
    g.add_argument("--action-noise", type=non_negative, default=0.1,
                   help="std of the Gaussian noise on suboptimal actions in the AWR loss")
    g.add_argument("--expert-target", type=float, default=200.0,
                   help="value the l2 term regresses expert Q onto (the paper: 'a target "
                   "value'; release: 200)")
    g.add_argument("--expert-target-weight", type=non_negative, default=1.0,
                   help="weight of the l2 term (release: 1; 0 = off)")
    g.add_argument("--num-q", type=int, default=2, choices=[1, 2],
                   help="Q heads: 2 = double Q (min for targets and AWR), 1 = single Q")
    g.add_argument("--gamma", type=common.OPEN_UNIT_FLOAT, default=0.99, help="discount factor")
    g.add_argument("--actor-lr", type=positive, default=3e-4,
                   help="Adam learning rate of the policy")
    g.add_argument("--critic-lr", type=positive, default=3e-4,
                   help="Adam learning rate of the critic")
    g.add_argument("--max-suboptimal", type=common.POSITIVE_INT, default=1_000_000,
                   help="at most this many suboptimal transitions (random subset; "
                   "Section 5: at most 1M)")
    g = p.add_argument_group("authors' release, not in the paper text (see docs/recoil.md)")
    g.add_argument("--batch-size", type=common.POSITIVE_INT, default=128,
                   help="expert rows and suboptimal rows per step (each); critic "
                   "and actor share them")
    g.add_argument("--td-weight", type=common.UNIT_FLOAT, default=0.8,
                   help="beta: critic = (1 - beta) contrast + beta TD (release td_penalty)")
    g.add_argument("--tau", type=common.OPEN_UNIT_FLOAT, default=5e-3,
                   help="Polyak rate of the target critic")
    g.add_argument("--awr-weight-cap", type=positive, default=100.0,
                   help="AWR weights are clipped at this value")
    g.add_argument("--noise-fraction", type=common.UNIT_FLOAT, default=0.5,
                   help="share of the suboptimal rows whose action gets the AWR noise")
    g.add_argument("--q-floor", type=non_negative, default=200.0,
                   help="lower hinge: Q of policy actions at suboptimal states is "
                   "pushed up below -q-floor")
    g.add_argument("--q-floor-weight", type=non_negative, default=1.0,
                   help="weight of the lower hinge (0 = off)")
    g.add_argument("--gp-weight", type=non_negative, default=None,
                   help="weight of the hinge gradient penalty (default: 10 "
                   "halfcheetah, 0 hopper/walker2d)")
    g.add_argument("--gp-target", type=positive, default=100.0,
                   help="hinge target of ||grad_(s,d,a) Q||_inf")
    g.add_argument("--no-absorbing", dest="absorbing", action="store_false",
                   help="no absorbing state: critic input s, TD target gamma V(s') "
                   "everywhere, terminals unused")
    g.add_argument("--no-expert-in-offline", dest="expert_in_offline", action="store_false",
                   help="the suboptimal batch comes from the offline data only "
                   "(release: offline + expert)")
    g.add_argument("--grad-clip", type=non_negative, default=1000.0,
                   help="gradient-norm clip of every critic and actor update (0 = off)")
    g.add_argument("--q-clip", type=positive, default=None,
                   help="clip the target values Q_targ(s',a') to [-q-clip, q-clip] (release: "
                   "off); never the online Q")
    # fmt: on
    p.checks.append(default_gp_weight)
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def default_gp_weight(parser, args):
    """--gp-weight left out is the env's (after the resume check, which leaves
    a None to the script)."""
    if args.gp_weight is None:
        args.gp_weight = GP_WEIGHTS[args.env]


# ---------------------------------------------------------------- losses (eq. 3's form, eq. 17)
# Shapes: Q values [heads, batch]; per-row values (V, targets, flags) [batch]. Each critic
# term is a per-head mean, averaged over the heads: every head gets the whole objective.
def contrastive_loss(q_expert, q_policy):
    """The chi^2 dual's linear part (eq. 3's preference learning, negated): -(E_E[Q(s,a)] -
    E_{s~D, a~pi}[Q(s,a)]); the learner's pairs are policy actions at suboptimal states."""
    return (q_policy.mean(-1) - q_expert.mean(-1)).mean()


def soft_value(q_next, logp_next, alpha):
    """One-sample soft value V(s') = Q(s',a') - alpha log pi(a'|s'), a' ~ pi(.|s'), where Q is
    the target critic (min over its heads; Appendix C: values from policy samples, no value net)."""
    return q_next - alpha * logp_next


def td_target(v_next, absorbing, gamma):
    """y = gamma (1 - d) V(s'): no reward term, the reward is implicit in Q. d = 1 marks an
    absorbing row, whose target is 0 (release)."""
    return gamma * (1 - absorbing) * v_next


def td_loss(q, target):
    """E_{E u D}[(Q(s,a) - y)^2] on dataset actions (eq. 3's credit assignment). Semi-gradient:
    the caller computes the target without grad."""
    return (q - target).pow(2).mean(-1).mean()


def expert_target_loss(q_expert, target):
    """Appendix C's 'l2 loss to regress expert state-action pairs onto a target value':
    E_E[(Q(s,a) - target)^2]. It pins the scale the contrast alone leaves free."""
    return (q_expert - target).pow(2).mean(-1).mean()


def q_floor_loss(q_policy, floor):
    """The release's lower hinge E_{s~D,a~pi}[max(0, -floor - Q(s,a))]: pushes values up,
    linearly, where they fall below -floor. The release writes -E[min(Q, -floor)]: the
    same gradient, this value shifted by the constant `floor`, so it reads 0 while inactive."""
    return F.relu(-floor - q_policy).mean(-1).mean()


def hinge_gradient_penalty(grad_inf_norm, target):
    """IBC's one-sided gradient penalty (Florence et al. 2022), as the authors' release applies
    it: E[max(0, ||grad_x f(x)||_inf - target)^2] over the rows of `grad_inf_norm`."""
    return F.relu(grad_inf_norm - target).pow(2).mean()


def awr_weights(q, v, alpha, cap):
    """Eq. 17's weights exp((Q(s,a) - V(s)) / alpha), clipped at `cap` (release: 100). The
    exponent may overflow to inf; the clip then returns exactly `cap`."""
    return torch.exp((q - v) / alpha).clamp(max=cap)


def awr_loss(weights, logp, keep):
    """Eq. 17 negated: -E[w log pi(a|s)], the weights constants. `keep` (0/1 per row) drops
    the absorbing rows, which have no state or action to imitate."""
    return -(weights.detach() * logp * keep).sum() / keep.sum().clamp_min(1)


def noisy_actions(actions, std, fraction, generator=None):
    """Appendix C's 'small action noise of 0.1 to the AWR loss', as the release adds it:
    N(0, std^2) on each dimension of a random `fraction` of the rows, those rows clipped to
    the batch's scalar action min and max. Returns (actions, 0/1 row mask of the noisy rows)."""
    n = actions.shape[0]
    rows = torch.randperm(n, generator=generator, device=actions.device)[: int(fraction * n)]
    noise = torch.randn(
        rows.shape[0],
        actions.shape[1],
        generator=generator,
        device=actions.device,
        dtype=actions.dtype,
    )
    noisy = (actions[rows] + std * noise).clamp(actions.min(), actions.max())
    mask = torch.zeros(n, dtype=actions.dtype, device=actions.device).index_fill_(0, rows, 1)
    return actions.index_copy(0, rows, noisy), mask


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


class Critic(nn.Module):
    """`heads` independent Q(s, a) networks, 3x256 SiLU, evaluated together: one batched
    matmul per layer (EnsembleLinear, one member per head). Output [heads, batch]."""

    def __init__(self, obs_dim, act_dim, heads=2, hidden=256, layers=3, zero_init_last=False):
        super().__init__()
        dims = [obs_dim + act_dim] + [hidden] * layers + [1]
        self.layers = nn.ModuleList(
            common.EnsembleLinear(heads, i, o) for i, o in zip(dims[:-1], dims[1:])
        )
        if zero_init_last:  # every head starts at Q = 0 exactly
            nn.init.zeros_(self.layers[-1].weight)
            nn.init.zeros_(self.layers[-1].bias)

    def forward(self, obs, act):
        """obs, act: [batch, d] shared by the heads, or [heads, batch, d] one slice per head."""
        x = torch.cat([obs, act], -1)
        for layer in self.layers[:-1]:
            x = F.silu(layer(x))
        return self.layers[-1](x).squeeze(-1)


def critic_obs(obs, absorbing, args):
    """The critic's state input. With the absorbing state (release; Kostrikov et al. 2018):
    [s (1 - d), d], so every absorbing row is the one point [0, 1], whatever its s."""
    if not args.absorbing:
        return obs
    return torch.cat([obs * (1 - absorbing[:, None]), absorbing[:, None]], -1)


def critic_grad_inf_norm(critic, obs, act):
    """||grad_(s,a) Q(s,a)||_inf per head and row, [heads, batch], differentiable (double
    backward) so the gradient penalty can be minimised. Each head gets its own copy of the
    inputs, otherwise autograd would return the sum of the heads' gradients."""
    heads = critic.layers[0].weight.shape[0]
    obs = obs.detach().expand(heads, -1, -1).clone().requires_grad_(True)
    act = act.detach().expand(heads, -1, -1).clone().requires_grad_(True)
    grad_obs, grad_act = torch.autograd.grad(critic(obs, act).sum(), (obs, act), create_graph=True)
    return torch.maximum(grad_obs.abs().amax(-1), grad_act.abs().amax(-1))


# ---------------------------------------------------------------- objectives on batches
def critic_loss_terms(critic, critic_target, actor, expert, offline, args):
    """The critic objective, every term separately: (1 - beta) contrast + beta TD + l2 to the
    expert target + lower hinge (+ gradient penalty), from ONE critic forward over the rows
    [expert pairs | offline pairs | offline states with policy actions]. Batches are dicts of
    normalised tensors with `absorbing` (d: the row's state is absorbing) and `terminals`
    (d': its next state is). Returns (terms, diagnostics)."""
    n_expert, n_offline = expert["observations"].shape[0], offline["observations"].shape[0]
    next_obs = torch.cat([expert["next_observations"], offline["next_observations"]])
    next_absorbing = torch.cat([expert["terminals"], offline["terminals"]])
    absorbing = torch.cat([expert["absorbing"], offline["absorbing"]])
    with torch.no_grad():
        # V(s') from one a' ~ pi(.|s') and the target critic (an env termination leads
        # to the absorbing state)
        next_act, next_logp = actor.sample(next_obs)
        q_next = critic_target(critic_obs(next_obs, next_absorbing, args), next_act)
        if args.q_clip is not None:
            q_next = q_next.clamp(-args.q_clip, args.q_clip)
        v_next = soft_value(q_next.min(0).values, next_logp, args.alpha)
        target = td_target(v_next, absorbing, args.gamma)
        # the contrast's learner pairs: policy actions at the suboptimal states
        policy_act = actor.sample(offline["observations"])[0]
    obs_expert = critic_obs(expert["observations"], expert["absorbing"], args)
    obs_offline = critic_obs(offline["observations"], offline["absorbing"], args)
    obs = torch.cat([obs_expert, obs_offline, obs_offline])
    q = critic(obs, torch.cat([expert["actions"], offline["actions"], policy_act]))
    q_expert, q_offline, q_policy = q.split([n_expert, n_offline, n_offline], dim=1)

    terms = {
        "contrastive": contrastive_loss(q_expert, q_policy),
        "td": td_loss(torch.cat([q_expert, q_offline], 1), target),
        "expert_target": expert_target_loss(q_expert, args.expert_target),
        "q_floor": q_floor_loss(q_policy, args.q_floor),
    }
    beta = args.td_weight
    total = (1 - beta) * terms["contrastive"] + beta * terms["td"]
    total = (
        total
        + args.expert_target_weight * terms["expert_target"]
        + args.q_floor_weight * terms["q_floor"]
    )
    diagnostics = {}
    if args.gp_weight > 0:
        # at random interpolates of expert pairs and the contrast's learner pairs, one u per row
        u = torch.rand(n_expert, 1, device=q.device, dtype=q.dtype)
        norm = critic_grad_inf_norm(
            critic,
            u * obs_expert + (1 - u) * obs_offline,
            u * expert["actions"] + (1 - u) * policy_act,
        )
        terms["gradient_penalty"] = hinge_gradient_penalty(norm, args.gp_target)
        total = total + args.gp_weight * terms["gradient_penalty"]
        diagnostics["values/grad_inf_norm"] = norm.detach().mean()
    terms["critic_total"] = total
    with torch.no_grad():
        # the implicit reward Q - gamma (1-d) V(s')
        reward = torch.cat([q_expert, q_offline], 1).mean(0) - target
        diagnostics.update({
            "values/q_expert": q_expert.mean(),
            "values/q_offline": q_offline.mean(),
            "values/q_policy": q_policy.mean(),
            "values/v_next": v_next.mean(),
            "values/implicit_reward_expert": reward[:n_expert].mean(),
            "values/implicit_reward_offline": reward[n_expert:].mean(),
        })  # fmt: skip
    return terms, diagnostics


def policy_loss_terms(actor, critic, expert, offline, args, generator=None):
    """AWR (eq. 17) on the step's rows [expert pairs | offline pairs, half of them with noisy
    actions], weights from the (updated) online critic, V(s) = min_heads Q(s, a~pi) from one
    sample with no entropy. The critic sees flag 0 (release). Returns (loss, statistics)."""
    n = expert["observations"].shape[0] + offline["observations"].shape[0]
    obs = torch.cat([expert["observations"], offline["observations"]])
    noisy, _ = noisy_actions(offline["actions"], args.action_noise, args.noise_fraction, generator)
    act = torch.cat([expert["actions"], noisy])
    keep = 1 - torch.cat([expert["absorbing"], offline["absorbing"]])
    with torch.no_grad():
        pi_act, pi_logp = actor.sample(obs)
        wide = critic_obs(obs, torch.zeros_like(keep), args)
        q_data, v = critic(torch.cat([wide, wide]), torch.cat([act, pi_act])).min(0).values.split(n)
        weights = awr_weights(q_data, v, args.alpha, args.awr_weight_cap)
    loss = awr_loss(weights, actor.log_prob(obs, act), keep)
    with torch.no_grad():
        kept = keep.sum().clamp_min(1)
        stats = {
            "awr/weight_mean": (weights * keep).sum() / kept,
            "awr/clipped_fraction": ((weights >= args.awr_weight_cap).to(keep.dtype) * keep).sum()
            / kept,
            "awr/advantage_mean": ((q_data - v) * keep).sum() / kept,
            "charts/entropy": -pi_logp.mean(),
        }
    return loss, stats


# ---------------------------------------------------------------- data
BATCH_KEYS = ("observations", "actions", "next_observations", "terminals", "absorbing")


def with_absorbing_flag(data):
    """The batch keys of a dataset's tensors, with the absorbing flag d = 0 on every real row:
    our loader reads s' from the file, so a row's own state is never terminal (d' = `terminals`)."""
    out = {
        k: data[k] for k in ("observations", "actions", "next_observations", "terminals", "rewards")
    }
    return out | {"absorbing": torch.zeros_like(out["terminals"])}


def add_absorbing_rows(data):
    """One absorbing transition per env termination (Kostrikov et al. 2018): state 0, action 0,
    d = d' = 1, reward 0 (never trained on). The release's loader made such rows by accident
    (BASELINES.md section 4, problem 3: flags shifted by one step turned the first state after
    each terminal into the critic input [0, 1]); here they are made on
    purpose, in the same number."""
    n = int(data["terminals"].sum().item())
    rows = {
        k: torch.zeros((n, *v.shape[1:]), dtype=v.dtype, device=v.device) for k, v in data.items()
    }
    rows["terminals"].fill_(1)
    rows["absorbing"].fill_(1)
    return {k: torch.cat([v, rows[k]]) for k, v in data.items()}


def setup(args):
    """Data, networks and optimisers of a run (shared by main and benchmark)."""
    torch.set_num_threads(args.threads)
    device = common.get_device(args.device)
    common.set_seed(args.seed)
    # 20 random complete expert trajectories (+ held-out ones), the suboptimal data (<= 1M rows)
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
    subopt = common.load_dataset(
        args.env, args.dataset, args.data_dir, progress=not args.no_progress
    )
    common.record_data(args, expert=expert_all, suboptimal=subopt)
    if len(subopt["observations"]) > args.max_suboptimal:
        rng = np.random.default_rng(args.seed)
        subopt = common.select(
            subopt, np.sort(rng.choice(len(subopt["observations"]), args.max_suboptimal, False))
        )
    # the release: statistics of offline + expert rows
    obs_mean, obs_std = common.obs_stats(expert, subopt)
    run = SimpleNamespace(device=device, obs_mean=obs_mean, obs_std=obs_std)
    run.expert = with_absorbing_flag(common.to_tensors(expert, device, obs_mean, obs_std))
    run.subopt = with_absorbing_flag(common.to_tensors(subopt, device, obs_mean, obs_std))
    run.heldout = (
        common.to_tensors(heldout, device, obs_mean, obs_std)
        if len(heldout["observations"])
        else None
    )
    # D, the suboptimal batch's source: the offline data plus the expert trajectories (release)
    sources = (run.subopt, run.expert) if args.expert_in_offline else (run.subopt,)
    run.offline = {k: torch.cat([s[k] for s in sources]) for k in run.expert}
    if args.absorbing:
        run.offline = add_absorbing_rows(run.offline)
    obs_dim, act_dim = expert["observations"].shape[1], expert["actions"].shape[1]

    run.actor = Actor(obs_dim, act_dim).to(device)
    # its input: the state + the absorbing flag
    run.critic = Critic(obs_dim + int(args.absorbing), act_dim, args.num_q).to(device)
    run.critic_target = copy.deepcopy(run.critic).requires_grad_(False)
    adam = common.adam_kwargs(device)
    run.actor_opt = torch.optim.Adam(run.actor.parameters(), lr=args.actor_lr, **adam)
    run.critic_opt = torch.optim.Adam(run.critic.parameters(), lr=args.critic_lr, **adam)
    run.critic_params, run.target_params = (
        list(run.critic.parameters()),
        list(run.critic_target.parameters()),
    )
    run.actor_params = list(run.actor.parameters())
    run.generator = torch.Generator(device=device).manual_seed(args.seed)
    return run


def train_step(run, args, means):
    """One iteration: a shared batch, one critic step, one AWR step against the updated
    critic, the Polyak update. Per-step metrics go to `means` without a host sync."""
    # 128 expert rows from E and 128 rows from D = offline + expert data (release)
    expert = common.sample_batch(run.expert, args.batch_size, run.generator, BATCH_KEYS)
    offline = common.sample_batch(run.offline, args.batch_size, run.generator, BATCH_KEYS)
    # critic: (1 - beta) contrast + beta TD + l2 to the expert target + lower hinge (+ GP)
    terms, diagnostics = critic_loss_terms(
        run.critic, run.critic_target, run.actor, expert, offline, args
    )
    common.optimizer_step(run.critic_opt, terms["critic_total"], run.critic_params, args.grad_clip)
    # actor: AWR on the same rows, with the critic just updated (eq. 17)
    loss_actor, awr_stats = policy_loss_terms(
        run.actor, run.critic, expert, offline, args, run.generator
    )
    # no gradient into the critic
    common.optimizer_step(run.actor_opt, loss_actor, run.actor_params, args.grad_clip)
    # target critic: Polyak averaging with rate tau
    with torch.no_grad():
        torch._foreach_lerp_(run.target_params, run.critic_params, args.tau)
    losses = {f"losses/{k}": v for k, v in terms.items()} | {"losses/actor": loss_actor}
    means.add(losses | diagnostics | awr_stats)


# ---------------------------------------------------------------- evaluation
@torch.no_grad()
def reward_diagnostics(run, args):
    """Diagnostics only (rewards are never trained on): the Pearson correlation of the implicit
    reward min_h Q - gamma V(s') with the dataset reward, and the policy's NLL of the expert
    actions, on held-out expert trajectories plus up to 10k suboptimal transitions (no
    absorbing rows: those have no dataset reward)."""
    parts = ([run.heldout] if run.heldout is not None else []) + [
        {k: v[:10_000] for k, v in run.subopt.items()}
    ]
    keys = ("observations", "actions", "next_observations", "rewards", "terminals")
    data = {k: torch.cat([p[k] for p in parts]) for k in keys}
    zeros = torch.zeros_like(data["rewards"])
    next_act, logp = run.actor.sample(data["next_observations"])
    q_next = run.critic_target(
        critic_obs(data["next_observations"], data["terminals"], args), next_act
    )
    v_next = soft_value(q_next.min(0).values, logp, args.alpha)
    q = run.critic(critic_obs(data["observations"], zeros, args), data["actions"]).min(0).values
    reward = q - td_target(v_next, zeros, args.gamma)
    correlation = np.corrcoef(reward.cpu().numpy(), data["rewards"].cpu().numpy())[0, 1]
    out = {"diagnostics/reward_correlation": float(correlation)}
    if run.heldout is not None:
        nll = -run.actor.log_prob(run.heldout["observations"], run.heldout["actions"]).mean()
        out["diagnostics/heldout_expert_nll"] = nll.item()
    return out


def evaluate(run, args, episodes, step):
    metrics = common.evaluate_policy(
        run.actor.act, args, episodes, step, run.obs_mean, run.obs_std, run.device
    )
    return metrics | reward_diagnostics(run, args)


# ---------------------------------------------------------------- training
def main(args):
    """Setup, then train_step for --total-steps in the run every script shares (common.train:
    logging, evaluation, checkpoints, resume)."""
    run = setup(args)
    means = common.RunningMeans()  # the open log period travels with the checkpoint
    modules = {
        "actor": run.actor, "critic": run.critic, "critic_target": run.critic_target,
        "actor_opt": run.actor_opt, "critic_opt": run.critic_opt, "metrics": means,
    }  # fmt: skip

    def model():  # tools/transfer.py reads the implicit reward, Q - gamma V(s'), from here
        names = ("actor", "critic", "critic_target")
        return {"script": "recoil"} | {k: modules[k].state_dict() for k in names}

    return common.train(
        "recoil", args, run, modules,
        step=lambda step: train_step(run, args, means),
        evaluate=lambda episodes, step: evaluate(run, args, episodes, step),
        model=model,
    )  # fmt: skip


if __name__ == "__main__":
    common.run_cli(main, parse_args)
