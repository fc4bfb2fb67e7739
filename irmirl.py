"""i-RMIRL: implicit-reward robust model-based offline IRL (the paper's method).

Paper: "Implicit vs. Explicit Offline Inverse Reinforcement Learning: A Credit
Assignment Perspective" (eq. 3 and
10-16, Algorithm 1, Appendix C, Table 2). One critic Q carries the reward
implicitly, R = Q - gamma V(s'): it is pushed up on 10 expert trajectories and
down on rollouts of the policy in a learned dynamics ensemble (preference
learning), and TD-regularised towards gamma V(s') (credit assignment). The
ensemble is trained adversarially against Q as in RMIRL (Wei et al. 2023).
Docs: docs/irmirl.md.

    python irmirl.py --env hopper --td-weight 0.5 --expert-ratio 0.5
    python irmirl.py --env hopper --total-steps 5000 --eval-episodes 2
    python irmirl.py --env hopper --benchmark 2000      # updates/s of the full loop
"""

import copy
import math
import os
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common

# gradient-penalty targets of the authors' release, per env (Appendix C: a target that is
# too small hurts; walker2d needs the tighter one)
GP_TARGETS = {"hopper": 600.0, "halfcheetah": 600.0, "walker2d": 100.0}


def parse_args(argv=None):
    p = common.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(p, total_steps=1_000_000, num_expert_trajs=10, eval_every=10_000, dataset="medium-replay")
    g = p.add_argument_group("i-RMIRL (defaults: paper Table 2)")
    g.add_argument(
        "--expert-ratio",
        type=float,
        default=0.5,
        help="kappa: fraction of model rollouts started from expert states (Fig. 2 ablation)",
    )
    g.add_argument(
        "--td-weight",
        type=float,
        default=0.5,
        help="beta: weight of the TD regulariser (Fig. 2 ablation; 0 = implicit BC)",
    )
    g.add_argument("--gamma", type=float, default=0.99, help="discount factor")
    g.add_argument("--tau", type=float, default=5e-3, help="Polyak rate of the target critic")
    g.add_argument("--alpha", type=float, default=0.1, help="fixed SAC temperature")
    g.add_argument("--batch-size", type=int, default=256, help="expert pairs and rollout pairs per critic step (each)")
    g.add_argument("--actor-lr", type=float, default=3e-4, help="Adam learning rate of the policy")
    g.add_argument("--critic-lr", type=float, default=3e-4, help="initial critic learning rate")
    g.add_argument(
        "--critic-lr-min", type=float, default=1e-5, help="critic learning rate at the end of the cosine annealing"
    )
    g.add_argument(
        "--critic-lr-anneal-epochs",
        type=int,
        default=300,
        help="epochs of cosine annealing (Table 2: critic warmup epochs)",
    )
    g.add_argument(
        "--steps-per-epoch", type=int, default=1000, help="gradient steps per epoch (1000 epochs x 1000 steps)"
    )
    g.add_argument(
        "--num-q", type=int, default=2, choices=[1, 2], help="Q heads: 2 = double Q (min for targets), 1 = single Q"
    )
    g.add_argument(
        "--q-clip", type=float, default=1000.0, help="critic values are clipped to [-q-clip, q-clip] (Appendix C)"
    )
    g.add_argument(
        "--gp-weight", type=float, default=10.0, help="weight of the hinge gradient penalty on the critic (0 = off)"
    )
    g.add_argument(
        "--gp-target",
        type=float,
        default=None,
        help="hinge target of ||grad_(s,a) Q||_inf (default: 600 hopper/halfcheetah, 100 walker2d)",
    )
    g.add_argument(
        "--gp-batch-size",
        type=int,
        default=64,
        help="rollout pairs on which the gradient penalty is evaluated each step",
    )
    g = p.add_argument_group("model rollouts (Table 2)")
    g.add_argument("--rollout-batch-size", type=int, default=5000, help="start states per rollout refresh")
    g.add_argument("--rollout-length", type=int, default=20, help="model steps per rollout")
    g.add_argument("--rollout-every", type=int, default=250, help="refresh the rollout buffer every N steps")
    g.add_argument("--model-retain-epochs", type=int, default=5, help="epochs of rollouts the buffer keeps")
    g.add_argument(
        "--obs-limit", type=float, default=30.0, help="stop a rollout once any normalised |obs| exceeds this"
    )
    g.add_argument(
        "--use-terminals",
        action="store_true",
        help="stop rollouts and cut V(s') at env terminations (paper: off, it hurts)",
    )
    g = p.add_argument_group("dynamics ensemble (Table 2, Appendix C)")
    g.add_argument("--num-members", type=int, default=7, help="ensemble members")
    g.add_argument("--num-elites", type=int, default=5, help="members kept by held-out error")
    g.add_argument("--adv-every", type=int, default=1000, help="adversarial model update every N steps")
    g.add_argument("--adv-steps", type=int, default=50, help="gradient steps per adversarial update (release: 100)")
    g.add_argument("--adv-batch-size", type=int, default=256, help="adversarial rollout batch (and model-NLL batch)")
    g.add_argument("--adv-weight", type=float, default=0.05, help="1/lambda: weight of the adversarial REINFORCE term")
    g.add_argument(
        "--adv-clip", type=float, default=10.0, help="normalised advantages are clipped to [-adv-clip, adv-clip]"
    )
    g.add_argument("--dynamics-lr", type=float, default=1e-4, help="Adam learning rate of the adversarial model update")
    g.add_argument(
        "--dynamics-path",
        default=None,
        help="load the pretrained ensemble from this file, or pretrain and save it there",
    )
    g.add_argument(
        "--dynamics-pretrain-lr", type=float, default=1e-3, help="Adam learning rate of supervised pretraining (MBPO)"
    )
    g.add_argument("--dynamics-batch-size", type=int, default=256, help="pretraining minibatch per member")
    g.add_argument(
        "--dynamics-patience", type=int, default=5, help="stop pretraining after N epochs without a >1%% held-out gain"
    )
    g.add_argument(
        "--dynamics-max-epochs",
        type=int,
        default=None,
        help="cap on pretraining epochs (default: until early stopping)",
    )
    g.add_argument(
        "--no-dynamics-expert-data",
        dest="dynamics_expert_data",
        action="store_false",
        help="train the model on suboptimal data only (Appendix C adds the expert trajectories)",
    )
    g.add_argument(
        "--max-suboptimal", type=int, default=1_000_000, help="at most this many suboptimal transitions (random subset)"
    )
    g = p.add_argument_group("authors' release, not in the paper text (see docs/irmirl.md)")
    g.add_argument(
        "--bc-weight",
        type=float,
        default=0.0,
        help="extra implicit-BC term -(E_E[Q(s,a_E)] - E_E[Q(s,pi(s))]) (release: 1)",
    )
    g.add_argument(
        "--separate-td-batch",
        action="store_true",
        help="TD term on its own batch of batch-size/2 expert + batch-size/2 rollout pairs (release)",
    )
    g.add_argument("--zero-init-critic", action="store_true", help="last critic layer initialised to zero (release)")
    g.add_argument("--critic-grad-clip", type=float, default=None, help="clip the critic gradient norm (release: 1000)")
    g = p.add_argument_group("run")
    g.add_argument("--log-every", type=int, default=1000, help="log losses every N steps (the only host sync)")
    g.add_argument(
        "--benchmark",
        type=int,
        default=0,
        help="time N full training steps (untrained model, no files written) and exit",
    )
    args = p.parse_args(argv)
    common.check_common_args(args)
    common.check_range("expert-ratio", args.expert_ratio, 0, 1)
    common.check_range("td-weight", args.td_weight, 0)
    common.check_range("gamma", args.gamma, 0, 1, low_open=True)
    common.check_range("tau", args.tau, 0, 1, low_open=True)
    for name in ("alpha", "gp-weight", "adv-weight", "bc-weight", "adv-steps", "benchmark"):
        common.check_range(name, getattr(args, name.replace("-", "_")), 0)
    for name in (
        "actor-lr",
        "critic-lr",
        "critic-lr-min",
        "dynamics-lr",
        "dynamics-pretrain-lr",
        "q-clip",
        "obs-limit",
        "adv-clip",
        "critic-lr-anneal-epochs",
        "steps-per-epoch",
        "rollout-batch-size",
        "rollout-length",
        "rollout-every",
        "model-retain-epochs",
        "num-members",
        "adv-every",
        "adv-batch-size",
        "dynamics-batch-size",
        "dynamics-patience",
        "max-suboptimal",
        "log-every",
    ):
        common.check_range(name, getattr(args, name.replace("-", "_")), 0, low_open=True)
    common.check_range("batch-size", args.batch_size, 2)
    common.check_range("gp-batch-size", args.gp_batch_size, 1, args.batch_size)
    common.check_range("num-elites", args.num_elites, 1, args.num_members)
    for name in ("gp-target", "critic-grad-clip", "dynamics-max-epochs"):
        if getattr(args, name.replace("-", "_")) is not None:
            common.check_range(name, getattr(args, name.replace("-", "_")), 0, low_open=True)
    if args.gp_target is None:
        args.gp_target = GP_TARGETS[args.env]
    return args


# ---------------------------------------------------------------- losses (eq. 3, 10-16)
def contrastive_loss(q_expert, q_learner):
    """Preference learning of eq. 3/13, negated for minimisation:
    -(E_{D^E}[Q(s,a)] - E_{d_M^pi}[Q(s,a)]). Inputs [heads, batch]; heads averaged."""
    return (q_learner.mean(-1) - q_expert.mean(-1)).mean()


def soft_value(q_next, logp_next, alpha):
    """One-sample V(s') = Q_targ(s',a') - alpha log pi(a'|s'), a' ~ pi(.|s') (eq. 3)."""
    return q_next - alpha * logp_next


def implicit_reward(q, v_next, gamma):
    """The implicit reward R(s,a) = Q(s,a) - gamma V(s') (eq. 10)."""
    return q - gamma * v_next


def td_regulariser(q, v_next, gamma, td_weight):
    """Credit assignment of eq. 3/11: beta E_{D^mix}[(Q(s,a) - gamma V(s'))^2]. Semi-gradient:
    the caller computes v_next without grad, so only Q(s,a) moves."""
    return td_weight * implicit_reward(q, v_next, gamma).pow(2).mean(-1).mean()


def hinge_gradient_penalty(grad_inf_norm, target):
    """IBC's gradient penalty (Florence et al. 2022), as the authors' release applies it:
    E[max(0, ||grad_(s,a) Q||_inf - target)^2]."""
    return F.relu(grad_inf_norm - target).pow(2).mean()


def actor_loss(q_pi, logp, alpha):
    """SAC's policy loss E_s[alpha log pi(a|s) - Q(s,a)], a ~ pi reparameterised."""
    return (alpha * logp - q_pi).mean()


def model_advantage(q_next, q, gamma):
    """Eq. 15's advantage gamma E_{a'~pi}[Q(s',a')] - b(s,a) with the baseline b = Q(s,a)."""
    return gamma * q_next - q


def normalise_advantage(advantage, clip):
    """Zero mean, unit variance over the batch, clipped: keeps the 1/lambda weighting of the
    adversarial term meaningful whatever the scale of Q."""
    return ((advantage - advantage.mean()) / (advantage.std() + 1e-6)).clamp(-clip, clip)


def reinforce_surrogate(log_prob, advantage):
    """Score-function surrogate of eq. 15: its gradient is E[A grad log M(s'|s,a)], an unbiased
    estimate of grad E_{s'~M}[gamma Q(s',a')] for any baseline inside A, since E[grad log M] = 0."""
    return (advantage.detach() * log_prob).mean()


def critic_lr(step, args):
    """Cosine annealing from --critic-lr to --critic-lr-min over --critic-lr-anneal-epochs
    epochs, then held at the minimum (Appendix C)."""
    frac = min(step / (args.critic_lr_anneal_epochs * args.steps_per_epoch), 1.0)
    return args.critic_lr_min + 0.5 * (args.critic_lr - args.critic_lr_min) * (1 + math.cos(math.pi * frac))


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


class Critic(nn.Module):
    """`heads` independent Q(s, a) networks, 3x256 SiLU, evaluated together: one batched
    matmul per layer (common.EnsembleLinear, one member per head). Output [heads, batch]."""

    def __init__(self, obs_dim, act_dim, heads=2, hidden=256, layers=3, zero_init_last=False):
        super().__init__()
        dims = [obs_dim + act_dim] + [hidden] * layers + [1]
        self.layers = nn.ModuleList(common.EnsembleLinear(heads, i, o) for i, o in zip(dims[:-1], dims[1:]))
        if zero_init_last:  # every head starts at Q = 0 exactly
            nn.init.zeros_(self.layers[-1].weight)
            nn.init.zeros_(self.layers[-1].bias)

    def forward(self, obs, act):
        """obs, act: [batch, d] shared by the heads, or [heads, batch, d] one slice per head."""
        x = torch.cat([obs, act], -1)
        for layer in self.layers[:-1]:
            x = F.silu(layer(x))
        return self.layers[-1](x).squeeze(-1)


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
def critic_loss_terms(critic, critic_target, actor, expert, rollout, args, td_batch=None):
    """Eq. 13 (negated), every term separately, from ONE critic forward over the rows
    [expert | rollout | separate TD batch | expert states with policy actions] and ONE
    actor + target-critic forward for V(s'). Batches are dicts of normalised tensors;
    `terminals` is read only with --use-terminals. Returns (terms, diagnostics)."""
    n_expert, n_rollout = expert["observations"].shape[0], rollout["observations"].shape[0]
    if td_batch is None:
        # a D^mix = D^E U rollouts minibatch of --batch-size rows: the first halves of the
        # contrastive batches, so the TD term needs no extra critic forward
        td_batch = (
            {k: v[: n_expert // 2] for k, v in expert.items()},
            {k: v[: n_rollout // 2] for k, v in rollout.items()},
        )
        separate = False
    else:
        separate = True  # the release: its own expert + rollout rows, one more slice of the forward
    n_td_expert = td_batch[0]["observations"].shape[0]
    td_next = torch.cat([b["next_observations"] for b in td_batch])
    n_td = td_next.shape[0]
    bc_obs = expert["observations"][: n_expert // 2] if args.bc_weight > 0 else expert["observations"][:0]
    with torch.no_grad():
        actions, logp = actor.sample(torch.cat([td_next, bc_obs]))
        q_next = critic_target(td_next, actions[:n_td]).clamp(-args.q_clip, args.q_clip).min(0).values
        v_next = soft_value(q_next, logp[:n_td], args.alpha)
        if args.use_terminals:
            v_next = v_next * (1 - torch.cat([b["terminals"] for b in td_batch]))
    obs = [expert["observations"], rollout["observations"]] + (
        [b["observations"] for b in td_batch] if separate else []
    )
    act = [expert["actions"], rollout["actions"]] + ([b["actions"] for b in td_batch] if separate else [])
    q = critic(torch.cat(obs + [bc_obs]), torch.cat(act + [actions[n_td:]])).clamp(-args.q_clip, args.q_clip)
    q_expert, q_rollout = q[:, :n_expert], q[:, n_expert : n_expert + n_rollout]
    if separate:
        q_td = q[:, n_expert + n_rollout : n_expert + n_rollout + n_td]
    else:
        q_td = torch.cat([q_expert[:, :n_td_expert], q_rollout[:, : n_td - n_td_expert]], 1)

    terms = {
        "contrastive": contrastive_loss(q_expert, q_rollout),
        "td": td_regulariser(q_td, v_next, args.gamma, args.td_weight),
    }
    total = terms["contrastive"] + terms["td"]
    if args.bc_weight > 0:
        terms["implicit_bc"] = contrastive_loss(q_expert, q[:, q.shape[1] - bc_obs.shape[0] :])
        total = total + args.bc_weight * terms["implicit_bc"]
    diagnostics = {}
    if args.gp_weight > 0:
        # double backward costs about six forward passes per row, so it runs on a slice of
        # the learner rows only: IBC penalises its counter-examples, here the rollout pairs
        norm = critic_grad_inf_norm(
            critic, rollout["observations"][: args.gp_batch_size], rollout["actions"][: args.gp_batch_size]
        )
        terms["gradient_penalty"] = hinge_gradient_penalty(norm, args.gp_target)
        total = total + args.gp_weight * terms["gradient_penalty"]
        diagnostics["values/grad_inf_norm"] = norm.detach().mean()
    terms["critic_total"] = total
    with torch.no_grad():
        reward = implicit_reward(q_td, v_next, args.gamma)
        diagnostics.update(
            {
                "values/q_expert": q_expert.mean(),
                "values/q_rollout": q_rollout.mean(),
                "values/implicit_reward_expert": reward[:, :n_td_expert].mean(),
                "values/implicit_reward_rollout": reward[:, n_td_expert:].mean(),
            }
        )
    return terms, diagnostics


def policy_loss_terms(actor, critic, obs, args):
    """SAC actor step on (expert and rollout) states; the critic is only read."""
    actions, logp = actor.sample(obs)
    q = critic(obs, actions).clamp(-args.q_clip, args.q_clip).min(0).values
    return actor_loss(q, logp, args.alpha), -logp.detach().mean()


def adversarial_loss_terms(dynamics, actor, critic, obs, data, args, terminal_fn=None):
    """Eq. 14: (1/lambda) E_{d_M^pi}[Q] by eq. 15's REINFORCE + the supervised NLL on a
    D^ES batch `data`. `obs` are the current states of the branched rollout (Rigter et
    al. 2022); one model step is taken from them. The adversarial and NLL rows go through
    the ensemble in one forward. Returns (terms, next_obs)."""
    n = obs.shape[0]
    with torch.no_grad():
        act = actor.sample(obs)[0]
    mean, logvar = dynamics(torch.cat([obs, data["observations"]]), torch.cat([act, data["actions"]]))
    with torch.no_grad():
        # s' ~ M: a uniformly chosen elite per row, then its Gaussian
        member = dynamics.elites[torch.randint(0, dynamics.elites.numel(), (n,), device=obs.device)]
        rows = torch.arange(n, device=obs.device)
        z = mean[member, rows] + torch.randn_like(obs) * (0.5 * logvar[member, rows]).exp()
        next_obs = dynamics.next_obs(obs, z)
        next_act = actor.sample(next_obs)[0]
        q_now, q_next = (
            critic(torch.cat([obs, next_obs]), torch.cat([act, next_act]))
            .clamp(-args.q_clip, args.q_clip)
            .min(0)
            .values.split(n)
        )
        if terminal_fn is not None:
            q_next = q_next * (~terminal_fn(next_obs)).float()
        advantage = normalise_advantage(model_advantage(q_next, q_now, args.gamma), args.adv_clip)
    log_m = common.elite_log_likelihood(mean[:, :n], logvar[:, :n], z, dynamics.elites)
    target = dynamics.target(data["observations"], data["next_observations"])
    terms = {
        "adversarial": args.adv_weight * reinforce_surrogate(log_m, advantage),
        "model_nll": common.dynamics_nll(mean[:, n:], logvar[:, n:], target, dynamics.max_logvar, dynamics.min_logvar),
    }
    return terms, next_obs


def mixed_start_states(expert_obs, subopt_obs, n, expert_ratio):
    """n draws from D^ES_kappa (Appendix B.3): each one an expert state with probability
    kappa (--expert-ratio), otherwise a suboptimal state; uniform within each set."""
    from_expert = torch.rand(n, device=expert_obs.device) < expert_ratio
    e = expert_obs[torch.randint(0, expert_obs.shape[0], (n,), device=expert_obs.device)]
    s = subopt_obs[torch.randint(0, subopt_obs.shape[0], (n,), device=subopt_obs.device)]
    return torch.where(from_expert[:, None], e, s)


# ---------------------------------------------------------------- training
def main(args):
    torch.set_num_threads(args.threads)
    device = common.get_device(args.device)
    common.set_seed(args.seed)

    # ---- data: 10 random expert trajectories (+ held-out ones), suboptimal data (<= 1M rows)
    expert_all = common.load_dataset(args.env, args.expert_dataset, args.data_dir)
    expert, heldout = common.sample_expert_trajectories(
        expert_all, args.num_expert_trajs, args.seed, source=args.expert_dataset
    )
    subopt = common.load_dataset(args.env, args.dataset, args.data_dir)
    if len(subopt["observations"]) > args.max_suboptimal:
        keep = np.sort(
            np.random.default_rng(args.seed).choice(len(subopt["observations"]), args.max_suboptimal, replace=False)
        )
        subopt = common.select(subopt, keep)
    obs_mean, obs_std = common.obs_stats(expert, subopt)
    expert_t = common.to_tensors(expert, device, obs_mean, obs_std)
    subopt_t = common.to_tensors(subopt, device, obs_mean, obs_std)
    heldout_t = common.to_tensors(heldout, device, obs_mean, obs_std) if len(heldout["observations"]) else None
    # D^ES: what the dynamics model is fitted to (Appendix C adds the expert trajectories)
    sources = (expert_t, subopt_t) if args.dynamics_expert_data else (subopt_t,)
    model_data = {k: torch.cat([s[k] for s in sources]) for k in ("observations", "actions", "next_observations")}
    obs_dim, act_dim = expert["observations"].shape[1], expert["actions"].shape[1]
    terminal_fn = common.termination_fn(args.env, obs_mean, obs_std) if args.use_terminals else None

    # ---- networks
    actor = Actor(obs_dim, act_dim).to(device)
    critic = Critic(obs_dim, act_dim, args.num_q, zero_init_last=args.zero_init_critic).to(device)
    critic_target = copy.deepcopy(critic).requires_grad_(False)
    dynamics = common.DynamicsEnsemble(obs_dim, act_dim, args.num_members, args.num_elites).to(device)
    adam = common.adam_kwargs(device)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr, **adam)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.critic_lr, **adam)
    dynamics_opt = torch.optim.Adam(dynamics.param_groups(), lr=args.dynamics_lr, **adam)
    generator = torch.Generator(device=device).manual_seed(args.seed)
    # MBPO's model pool: rollouts of the last --model-retain-epochs epochs
    capacity = (
        args.model_retain_epochs
        * math.ceil(args.steps_per_epoch / args.rollout_every)
        * args.rollout_batch_size
        * args.rollout_length
    )
    buffer = common.TransitionBuffer(capacity, obs_dim, act_dim, device)

    # ---- dynamics pretraining, cached per (env, dataset, seed, data, settings)
    ckpt = common.load_checkpoint(args.resume) if args.resume else None
    dynamics_info = {}
    if ckpt is not None:
        dynamics.load_state_dict(ckpt["dynamics"])
    elif args.benchmark:
        # throughput does not depend on what the model has learnt: skip the one-off pretraining
        delta = model_data["next_observations"] - model_data["observations"]
        dynamics.delta_mean.copy_(delta.mean(0))
        dynamics.delta_std.copy_(delta.std(0).clamp_min(1e-6))
    else:
        config = {
            "env": args.env,
            "dataset": args.dataset,
            "expert_dataset": args.expert_dataset,
            "seed": args.seed,
            "num_expert_trajs": args.num_expert_trajs,
            "members": args.num_members,
            "elites": args.num_elites,
            "lr": args.dynamics_pretrain_lr,
            "batch_size": args.dynamics_batch_size,
            "patience": args.dynamics_patience,
            "max_epochs": args.dynamics_max_epochs,
        }
        fingerprint = common.dynamics_fingerprint(
            config, model_data["observations"], model_data["actions"], model_data["next_observations"]
        )
        tag = os.path.splitext(os.path.basename(args.dataset))[0].replace(":", "_").replace("/", "_")
        path = args.dynamics_path or os.path.join(
            common.data_dir(args.data_dir), "dynamics", f"{args.env}-{tag}-s{args.seed}-{fingerprint}.pt"
        )
        train_kwargs = {
            "batch_size": args.dynamics_batch_size,
            "lr": args.dynamics_pretrain_lr,
            "patience": args.dynamics_patience,
            "max_epochs": args.dynamics_max_epochs,
            "disable_progress": args.no_progress,
        }
        # a forked RNG: training draws the same random numbers whether the model was pretrained now or loaded
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            dynamics_info = common.pretrained_dynamics(
                path,
                dynamics,
                model_data["observations"],
                model_data["actions"],
                model_data["next_observations"],
                config,
                train_kwargs,
                fingerprint,
            )
        print(
            f"dynamics: {'loaded ' + dynamics_info['loaded'] if 'loaded' in dynamics_info else 'pretrained, saved to ' + dynamics_info['saved']} "
            f"(elites {dynamics_info['elites']}, {dynamics_info['epochs']} epochs)"
        )

    def start_states(n):
        return mixed_start_states(expert_t["observations"], subopt_t["observations"], n, args.expert_ratio)

    def refresh_rollouts():
        rollout = common.model_rollout(
            dynamics,
            lambda o: actor.sample(o)[0],
            start_states,
            args.rollout_batch_size,
            args.rollout_length,
            args.obs_limit,
            terminal_fn,
        )
        buffer.add(rollout)
        return rollout["mean_length"]

    def adversarial_update():
        """Algorithm 1 lines 6-8: a few model steps on eq. 14 along branched rollouts that
        restart (from D^ES_kappa) on the obs limit, on termination, or after --rollout-length steps."""
        obs = start_states(args.adv_batch_size)
        age = torch.zeros(args.adv_batch_size, device=device)
        sums = torch.zeros(2, device=device)
        for _ in range(args.adv_steps):
            data = common.sample_batch(model_data, args.adv_batch_size, generator)
            terms, next_obs = adversarial_loss_terms(dynamics, actor, critic, obs, data, args, terminal_fn)
            dynamics_opt.zero_grad(set_to_none=True)
            (terms["adversarial"] + terms["model_nll"]).backward()
            dynamics_opt.step()
            sums += torch.stack([terms["adversarial"].detach(), terms["model_nll"].detach()])
            age += 1
            restart = (next_obs.abs() > args.obs_limit).any(-1) | (age >= args.rollout_length)
            if terminal_fn is not None:
                restart |= terminal_fn(next_obs)
            obs = torch.where(restart[:, None], start_states(args.adv_batch_size), next_obs)
            age = torch.where(restart, torch.zeros_like(age), age)
        return sums / max(args.adv_steps, 1)

    critic_params, target_params = list(critic.parameters()), list(critic_target.parameters())
    actor_params = list(actor.parameters())
    half = args.batch_size // 2
    keys = ("observations", "actions", "next_observations", "terminals")

    def update(step):
        """One step of Algorithm 1 (lines 3-5): critic on eq. 13, then SAC actor, then target."""
        expert_b = common.sample_batch(expert_t, args.batch_size, generator, keys)
        rollout_b = buffer.sample(args.batch_size, generator)
        td_batch = None
        if args.separate_td_batch:
            td_batch = (common.sample_batch(expert_t, half, generator, keys), buffer.sample(half, generator))
        for group in critic_opt.param_groups:
            group["lr"] = critic_lr(step, args)
        terms, diagnostics = critic_loss_terms(critic, critic_target, actor, expert_b, rollout_b, args, td_batch)
        critic_opt.zero_grad(set_to_none=True)
        terms["critic_total"].backward()
        if args.critic_grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(critic_params, args.critic_grad_clip, foreach=True)
        critic_opt.step()

        policy_obs = torch.cat([expert_b["observations"][:half], rollout_b["observations"][:half]])
        loss_pi, entropy = policy_loss_terms(actor, critic, policy_obs, args)
        actor_opt.zero_grad(set_to_none=True)
        loss_pi.backward(inputs=actor_params)  # no gradients into the critic's weights
        actor_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(target_params, critic_params, args.tau)
        return {
            **{f"losses/{k}": v.detach() for k, v in terms.items()},
            "losses/actor": loss_pi.detach(),
            "charts/entropy": entropy,
            **diagnostics,
        }

    # per-step metrics are summed on the device; the host reads them every --log-every steps
    acc = {"names": None, "sums": None, "count": 0, "extra": {}, "t0": time.time(), "t0_step": 0}

    def train_step(step):
        """Algorithm 1 with its schedules: rollout refresh, update, adversarial model phase."""
        if (step - 1) % args.rollout_every == 0 or buffer.size == 0:
            acc["extra"]["rollout/mean_length"] = refresh_rollouts()
        metrics = update(step)
        if acc["names"] is None:
            acc["names"] = list(metrics)
            acc["sums"] = torch.zeros(len(metrics), device=device)
        acc["sums"] += torch.stack([metrics[k] for k in acc["names"]])
        acc["count"] += 1
        if step % args.adv_every == 0 and args.adv_steps > 0:
            adv = adversarial_update()
            acc["extra"]["losses/adversarial"], acc["extra"]["losses/model_nll"] = adv[0], adv[1]

    def flush(step):
        values = dict(zip(acc["names"], (acc["sums"] / acc["count"]).unbind()), **acc["extra"])
        common.check_finite(values, step)
        logged = {k: float(v) for k, v in values.items()}
        now = time.time()
        logged.update(
            {
                "rollout/buffer_size": buffer.size,
                "charts/critic_lr": critic_lr(step, args),
                "charts/updates_per_second": (step - acc["t0_step"]) / (now - acc["t0"]),
            }
        )
        acc["sums"].zero_()
        acc.update(count=0, t0=now, t0_step=step)
        return logged

    # ---- benchmark: updates/s of the full default loop (rollouts and adversarial phases included)
    if args.benchmark:
        for step in range(1, 51):  # warm-up: first rollout, allocator, thread pool
            train_step(step)
        t = time.time()
        for step in range(1, args.benchmark + 1):
            train_step(step)
        ups = args.benchmark / (time.time() - t)
        # where the time goes: each phase alone, amortised over its period
        t = time.time()
        for step in range(1, 51):
            update(step)
        per_update = (time.time() - t) / 50
        t = time.time()
        refresh_rollouts()
        per_rollout = time.time() - t
        t = time.time()
        adversarial_update()
        per_adversarial = time.time() - t
        print(
            f"irmirl benchmark {args.env}: {ups:.1f} updates/s over {args.benchmark} steps "
            f"({args.threads} threads, {device.type}; rollouts every {args.rollout_every}, adversarial every {args.adv_every})\n"
            f"  update {1000 * per_update:.1f} ms; rollout refresh {per_rollout:.2f} s = {1000 * per_rollout / args.rollout_every:.1f} ms/step; "
            f"adversarial phase {per_adversarial:.2f} s = {1000 * per_adversarial / args.adv_every:.1f} ms/step"
        )
        return {
            "charts/updates_per_second": ups,
            "benchmark/update_ms": 1000 * per_update,
            "benchmark/rollout_ms_per_step": 1000 * per_rollout / args.rollout_every,
            "benchmark/adversarial_ms_per_step": 1000 * per_adversarial / args.adv_every,
        }

    start_step = 0
    if ckpt is not None:
        for module, key in (
            (actor, "actor"),
            (critic, "critic"),
            (critic_target, "critic_target"),
            (actor_opt, "actor_opt"),
            (critic_opt, "critic_opt"),
            (dynamics_opt, "dynamics_opt"),
            (buffer, "buffer"),
        ):
            module.load_state_dict(ckpt[key])
        generator.set_state(ckpt["generator"])
        common.set_rng_state(ckpt["rng"])
        start_step = ckpt["step"]
    run_dir = common.run_dir_for(args, "irmirl")
    logger = common.Logger(run_dir, args, args.track)
    if dynamics_info:
        logger.log(
            {
                "dynamics/pretrain_epochs": dynamics_info["epochs"],
                "dynamics/holdout_mse_elites": float(
                    np.mean(np.array(dynamics_info["holdout_mse"])[dynamics_info["elites"]])
                ),
            },
            0,
        )
    checkpoint_every = args.checkpoint_every or args.eval_every

    def checkpoint(step):
        common.save_checkpoint(
            os.path.join(run_dir, "checkpoint.pt"),
            {
                "actor": actor.state_dict(),
                "critic": critic.state_dict(),
                "critic_target": critic_target.state_dict(),
                "dynamics": dynamics.state_dict(),
                "actor_opt": actor_opt.state_dict(),
                "critic_opt": critic_opt.state_dict(),
                "dynamics_opt": dynamics_opt.state_dict(),
                "buffer": buffer.state_dict(),
                "generator": generator.get_state(),
                "rng": common.rng_state(),
                "step": step,
                "obs_mean": obs_mean,
                "obs_std": obs_std,
                "args": vars(args),
            },
        )

    @torch.no_grad()
    def reward_correlation():
        """Diagnostic only (rewards are never trained on): Pearson correlation of the implicit
        reward min_h Q - gamma V(s') with the dataset reward on held-out expert trajectories
        plus up to 10k suboptimal transitions."""
        parts = ([heldout_t] if heldout_t is not None else []) + [{k: v[:10_000] for k, v in subopt_t.items()}]
        data = {
            k: torch.cat([p[k] for p in parts]) for k in ("observations", "actions", "next_observations", "rewards")
        }
        next_act, logp = actor.sample(data["next_observations"])
        v_next = soft_value(critic_target(data["next_observations"], next_act).min(0).values, logp, args.alpha)
        q = critic(data["observations"], data["actions"]).min(0).values
        return float(
            np.corrcoef(implicit_reward(q, v_next, args.gamma).cpu().numpy(), data["rewards"].cpu().numpy())[0, 1]
        )

    def evaluate(episodes, step):
        actor.eval()
        result = common.evaluate(actor.act, args.env, episodes, args.seed * 1000 + step, obs_mean, obs_std, device)
        actor.train()
        return {
            "eval/return": float(result["returns"].mean()),
            "eval/normalized_score": common.iqm(result["normalized"]),
            "eval/d4rl_normalized_score": common.iqm(result["d4rl_normalized"]),
            "diagnostics/reward_correlation": reward_correlation(),
        }

    bar = common.progress(args.total_steps, start_step, f"irmirl {args.env}", args.no_progress)
    acc.update(t0=time.time(), t0_step=start_step)
    last = {}
    for step in range(start_step + 1, args.total_steps + 1):
        train_step(step)
        if step % args.log_every == 0 or step == args.total_steps:
            last = flush(step)
            logger.log(last, step)
        if step % args.eval_every == 0 and step != args.total_steps:
            result = evaluate(args.eval_episodes, step)
            logger.log(result, step)
            bar.set_postfix(score=f"{result['eval/normalized_score']:.1f}", refresh=False)
        if step % checkpoint_every == 0 or step == args.total_steps:
            checkpoint(step)
        bar.update(1)
    bar.close()

    # ---- final evaluation: IQM over --final-eval-episodes (paper: 30)
    final = {**last, **evaluate(args.final_eval_episodes, args.total_steps)}
    logger.log(final, args.total_steps)
    logger.close()
    if args.save_model:
        common.save_checkpoint(
            os.path.join(run_dir, "model.pt"),
            {
                "actor": actor.state_dict(),
                "critic": critic.state_dict(),
                "dynamics": dynamics.state_dict(),
                "obs_mean": obs_mean,
                "obs_std": obs_std,
                "args": vars(args),
            },
        )
    print(
        f"irmirl {args.env}: final normalized score (IQM of {args.final_eval_episodes} episodes) "
        f"{final['eval/normalized_score']:.1f}, mean return {final['eval/return']:.1f}, run folder {run_dir}"
    )
    return final


if __name__ == "__main__":
    common.run_cli(main, parse_args)
