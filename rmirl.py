"""RMIRL: robust model-based offline IRL with an explicit reward, the paper's baseline.

Wei et al. (2023), "A Bayesian Approach to Robust Inverse Reinforcement Learning", as
re-implemented by "Implicit vs. Explicit Offline Inverse Reinforcement Learning:
A Credit Assignment Perspective" (eq. 2 and 9, eq. 14-15, Appendix C "RMIRL", Table 1). The
explicit-reward twin of i-RMIRL (irmirl.py): a reward network r(s,a) is pushed up on 10 expert
trajectories and down on rollouts of the policy in a learned dynamics ensemble (preference
learning), SAC with automatic entropy tuning maximises that reward in the model (credit
assignment), and the ensemble is trained adversarially against the policy's value with the
reward in the REINFORCE advantage. Defaults: the paper's text where it speaks, the authors'
release where it is silent. Docs: docs/rmirl.md. `train_step` is one iteration, in order.

    python rmirl.py --env hopper
    python rmirl.py --env hopper --total-steps 5000 --eval-episodes 2
    python rmirl.py --env hopper --benchmark 1000      # updates/s of the full loop, nothing written
"""

import copy
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common


def build_parser():
    """The command line, flags and checks; parse_args runs it (tools/sweep.py reads
    its flags and defaults)."""
    # fmt: off
    p = common.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_common_args(p, total_steps=1_000_000, num_expert_trajs=10)
    positive_int, positive, non_negative = (
        common.POSITIVE_INT, common.POSITIVE_FLOAT, common.NON_NEGATIVE_FLOAT
    )
    g = p.add_argument_group("RMIRL (Appendix C; where it is silent, the authors' release)")
    g.add_argument("--expert-ratio", type=common.UNIT_FLOAT, default=0.5,
                   help="share of model-rollout start states drawn from expert "
                   "states (Appendix C: half)")
    g.add_argument("--gamma", type=common.OPEN_UNIT_FLOAT, default=0.99, help="discount factor")
    g.add_argument("--tau", type=common.OPEN_UNIT_FLOAT, default=5e-3,
                   help="Polyak rate of the target critic")
    g.add_argument("--alpha", type=positive, default=0.1,
                   help="initial SAC temperature, then tuned automatically "
                   "(Appendix C; release: 0.1)")
    g.add_argument("--target-entropy", type=float, default=None,
                   help="entropy the temperature is tuned towards (default: -|A|, SAC's)")
    g.add_argument("--batch-size", type=common.ranged(int, 2), default=256,
                   help="rows per critic and actor step: offline data and model rollouts together")
    g.add_argument("--data-ratio", type=common.UNIT_FLOAT, default=0.5,
                   help="share of each policy batch drawn from the suboptimal data, "
                   "the rest from rollouts")
    g.add_argument("--actor-lr", type=positive, default=3e-4,
                   help="Adam learning rate of the policy")
    g.add_argument("--critic-lr", type=positive, default=3e-4,
                   help="Adam learning rate of the critic")
    g.add_argument("--alpha-lr", type=positive, default=3e-4,
                   help="Adam learning rate of log alpha")
    g.add_argument("--num-q", type=int, default=2, choices=[1, 2],
                   help="Q heads: 2 = double Q (min for targets and the actor), 1 = single Q")
    g.add_argument("--q-clip", type=positive, default=1000.0,
                   help="target values Q_targ(s',a') are clipped to [-q-clip, q-clip] "
                   "(never the online Q)")
    g.add_argument("--use-terminals", action="store_true",
                   help="cut V(s') at terminal flags (dataset flags, the env's rule in the model) "
                        "and stop model rollouts there (Appendix C: off, terminal flags hurt "
                        "RMIRL; the release: on)")
    g = p.add_argument_group("reward model (Appendix C; values of the authors' release)")
    g.add_argument("--reward-every", type=positive_int, default=10,
                   help="one reward step every N policy steps, from the policy's "
                   "rollout buffer (Appendix C)")
    g.add_argument("--reward-batch-size", type=positive_int, default=256,
                   help="expert pairs and rollout pairs per reward step (each)")
    g.add_argument("--reward-lr", type=positive, default=3e-4,
                   help="Adam learning rate of the reward")
    g.add_argument("--reward-clip", type=positive, default=10.0,
                   help="the reward is clipped to [-clip, clip]")
    g.add_argument("--gp-weight", type=non_negative, default=10.0,
                   help="weight of the hinge gradient penalty on the reward (0 = off)")
    g.add_argument("--gp-target", type=non_negative, default=1.0,
                   help="hinge target of ||grad_(s,a) r||_inf at expert-rollout interpolations")
    g.add_argument("--reward-l2", type=non_negative, default=1e-5,
                   help="weight of sum ||psi||^2 / 2")
    # the paper gives no rollout length for RMIRL: the release's 40; its 100 adversarial steps
    _, g = common.add_model_args(p, rollout_length=40, adv_steps=100)
    g.add_argument("--adv-rollout-length", type=positive_int, default=40,
                   help="model steps of the branched adversarial rollout before a "
                   "fresh batch of starts")
    g = p.add_argument_group("authors' release, not in the paper text (see docs/rmirl.md)")
    g.add_argument("--default-init-critic", dest="zero_init_critic", action="store_false",
                   help="PyTorch's default init for the last critic layer (release: "
                   "zero weights and bias)")
    g.add_argument("--grad-clip", type=non_negative, default=1000.0,
                   help="gradient-norm clip of every update (critic, actor, alpha, "
                   "reward, model; 0 = off)")
    g.add_argument("--no-adv-dim-scale", dest="adv_dim_scale", action="store_false",
                   help="do not divide the REINFORCE term by obs_dim + 1 (the release divides)")
    g.add_argument("--policy-data-with-expert", action="store_true",
                   help="draw the data half of each policy batch from D^ES, suboptimal + "
                   "expert rows (release)")
    # fmt: on
    common.add_dynamics_args(p)
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


# ---------------------------------------------------------------- losses (eq. 2/9, 14-15, SAC)
def reward_contrast(r_expert, r_rollout):
    """Preference learning of eq. 9, negated for minimisation:
    -(E_{D^E}[r(s,a)] - E_{d_M^pi}[r(s,a)])."""
    return r_rollout.mean() - r_expert.mean()


def interpolate(x_expert, x_rollout, u):
    """x_hat = u x_E + (1 - u) x_B, u one uniform draw per row (shape [rows, 1]): where the
    gradient penalty is evaluated (WGAN-GP's and IBC's interpolates)."""
    return u * x_expert + (1 - u) * x_rollout


def hinge_gradient_penalty(grad_inf_norm, target):
    """IBC's one-sided gradient penalty (Florence et al. 2022), as the authors' release applies
    it: E[max(0, ||grad_x f(x)||_inf - target)^2] over the rows of `grad_inf_norm`."""
    return F.relu(grad_inf_norm - target).pow(2).mean()


def l2_penalty(params):
    """sum ||psi||^2 / 2 over every parameter tensor (the release's reward L2)."""
    return sum(p.pow(2).sum() for p in params) / 2


def soft_value(q_next, logp_next, alpha):
    """One-sample soft value V(s') = Q(s',a') - alpha log pi(a'|s'), a' ~ pi(.|s'), where Q is
    the target critic (min over its heads; Appendix C: values from policy samples, no value net)."""
    return q_next - alpha * logp_next


def soft_td_target(reward, q_next, logp_next, alpha, gamma, q_clip, not_done=None):
    """SAC's target with the learned reward: y = r(s,a) + gamma (clip(min_k Qbar_k(s',a')) -
    alpha log pi(a'|s')). Only the target value is clipped (Al-Hafez et al. 2023, as the
    release); `not_done` (1 - d') is given only with --use-terminals. The caller computes every
    input without gradient."""
    v_next = soft_value(q_next.clamp(-q_clip, q_clip), logp_next, alpha)
    if not_done is not None:
        v_next = v_next * not_done
    return reward + gamma * v_next


def critic_td_loss(q, target):
    """mean over heads and rows of (Q_k(s,a) - y)^2. The online Q is never clipped: a clip here
    would zero the gradient of every row beyond it, so a saturated critic could not recover."""
    return (q - target).pow(2).mean()


def actor_loss(q_pi, logp, alpha):
    """SAC's policy loss E_s[alpha log pi(a|s) - Q(s,a)], a ~ pi reparameterised; Q is the
    critic (min over heads) or, in ibc.py, the energy. Its minimiser is pi ∝ exp(Q/alpha)."""
    return (alpha * logp - q_pi).mean()


def alpha_loss(log_alpha, logp, target_entropy):
    """SAC's temperature loss -E[alpha (log pi(a|s) + target_entropy)], log pi held fixed: alpha
    grows while the entropy -E[log pi] is below the target and shrinks above it."""
    return -(log_alpha.exp() * (logp.detach() + target_entropy)).mean()


def model_advantage(reward, v_next, q, gamma):
    """The adversarial advantage with the learned reward: r(s,a) + gamma V(s') - Q(s,a), the
    baseline b(s,a) = Q(s,a) of eq. 15 (Appendix C: the reward enters RMIRL's advantage)."""
    return reward + gamma * v_next - q


def normalise_advantage(advantage, clip):
    """Zero mean, unit variance over the batch, clipped: keeps the 1/lambda weighting of the
    adversarial term meaningful whatever the scale of Q."""
    return ((advantage - advantage.mean()) / (advantage.std() + 1e-6)).clamp(-clip, clip)


def reinforce_surrogate(log_prob, advantage):
    """Score-function surrogate of eq. 15: its gradient is E[A grad log M(s'|s,a)], an unbiased
    estimate of grad E_{s'~M}[f(s')] for the part f of A that depends on s' (i-RMIRL: gamma V(s');
    RMIRL: r + gamma V(s')); a baseline inside A adds nothing, since E[grad log M] = 0."""
    return (advantage.detach() * log_prob).mean()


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


class LogAlpha(nn.Module):
    """SAC's learned temperature, kept as log alpha (positive alpha, unconstrained steps), in a
    module so that it checkpoints and resumes with the networks."""

    def __init__(self, alpha):
        super().__init__()
        self.value = nn.Parameter(torch.tensor(math.log(alpha)))


def learned_reward(reward_net, obs, act, clip):
    """r_psi(s,a) of a one-head Critic, hard-clipped to [-clip, clip] (the
    release: +-10), [batch]."""
    return reward_net(obs, act)[0].clamp(-clip, clip)


# ---------------------------------------------------------------- objectives on batches
def reward_loss_terms(reward_net, expert, rollout, args, u=None):
    """The reward step: -(E_E[r] - E_B[r]) + gp_weight GP + l2 sum ||psi||^2/2, every term
    separately, from ONE reward forward over [expert | rollout | interpolates]. GP is the hinge
    on ||grad_(s,a) r||_inf at x_hat = u x_E + (1 - u) x_B of row-paired expert and rollout pairs,
    kept in the graph (double backward) so that it is minimised. `u` ([rows, 1]) defaults to
    fresh uniforms. Returns (terms, diagnostics)."""
    n = expert["observations"].shape[0]
    if u is None:
        u = torch.rand(
            n, 1, device=expert["observations"].device, dtype=expert["observations"].dtype
        )
    obs_hat = interpolate(expert["observations"], rollout["observations"][:n], u).requires_grad_(
        True
    )
    act_hat = interpolate(expert["actions"], rollout["actions"][:n], u).requires_grad_(True)
    obs = torch.cat([expert["observations"], rollout["observations"], obs_hat])
    act = torch.cat([expert["actions"], rollout["actions"], act_hat])
    r = learned_reward(reward_net, obs, act, args.reward_clip)
    r_expert, r_rollout, r_hat = r.split([n, rollout["observations"].shape[0], n])
    grad_obs, grad_act = torch.autograd.grad(r_hat.sum(), (obs_hat, act_hat), create_graph=True)
    # L-inf over all (s, a) dims
    norm = torch.maximum(grad_obs.abs().amax(-1), grad_act.abs().amax(-1))
    terms = {
        "reward_contrast": reward_contrast(r_expert, r_rollout),
        "reward_gradient_penalty": hinge_gradient_penalty(norm, args.gp_target),
        "reward_l2": l2_penalty(reward_net.parameters()),
    }
    terms["reward_total"] = (
        terms["reward_contrast"]
        + args.gp_weight * terms["reward_gradient_penalty"]
        + args.reward_l2 * terms["reward_l2"]
    )
    with torch.no_grad():
        diagnostics = {
            "values/reward_expert": r_expert.mean(),
            "values/reward_rollout": r_rollout.mean(),
            "values/reward_grad_inf_norm": norm.mean(),
            # share of rows at the +-clip, where the hard clip passes no gradient
            "values/reward_at_clip": (torch.cat([r_expert, r_rollout]).abs() >= args.reward_clip)
            .float()
            .mean(),
        }
    return terms, diagnostics


def critic_loss_terms(critic, critic_target, actor, reward_net, batch, args, alpha):
    """Soft policy evaluation on the learned reward: one online-critic forward over the batch
    (offline rows then rollout rows), and one actor + target-critic forward for V(s'). The target
    r(s,a) + gamma V(s') is computed without gradient: neither the reward nor the target net nor
    the actor moves here. Returns (terms, diagnostics)."""
    with torch.no_grad():
        reward = learned_reward(
            reward_net, batch["observations"], batch["actions"], args.reward_clip
        )
        next_act, next_logp = actor.sample(batch["next_observations"])
        q_next = critic_target(batch["next_observations"], next_act).min(0).values
        not_done = 1 - batch["terminals"] if args.use_terminals else None
        target = soft_td_target(reward, q_next, next_logp, alpha, args.gamma, args.q_clip, not_done)
    q = critic(batch["observations"], batch["actions"])
    terms = {"critic": critic_td_loss(q, target)}
    with torch.no_grad():
        n_data = batch["n_data"]
        diagnostics = {
            "values/q_abs_max": q.abs().max(),
            "values/td_target": target.mean(),
            "values/reward_policy_batch": reward.mean(),
        }
        # only the parts the batch has (--data-ratio 0 or 1 leaves one empty); constant within a run
        if n_data > 0:
            diagnostics["values/q_data"] = q[:, :n_data].mean()
        if n_data < q.shape[1]:
            diagnostics["values/q_rollout"] = q[:, n_data:].mean()
    return terms, diagnostics


def policy_loss_terms(actor, critic, obs, alpha):
    """SAC actor step on the policy batch's states; the critic is only read. Returns the loss and
    log pi(a|s) of the sampled actions (detached), which the temperature step reuses."""
    actions, logp = actor.sample(obs)
    q = critic(obs, actions).min(0).values
    return actor_loss(q, logp, alpha), logp.detach()


def adversarial_loss_terms(
    model, actor, critic, reward_net, obs, data, args, alpha, terminal_fn=None
):
    """Eq. 14 for RMIRL: (1/lambda) E_{d_M^pi}[...] by eq. 15's REINFORCE, with the advantage
    r(s,a) + gamma V(s') - Q(s,a) (online critic, min over heads, V(s') soft), + the supervised
    NLL averaged over the elites on a D^ES batch `data`. Only the elites run (the release keeps
    no others): the adversarial and NLL rows go through them in one forward. `obs` are the
    current states of the branched rollout; one model step is taken. Returns (terms, next_obs)."""
    n, elites = obs.shape[0], model.elites
    with torch.no_grad():
        act = actor.sample(obs)[0]
        reward = learned_reward(reward_net, obs, act, args.reward_clip)
    mean, logvar = model(
        torch.cat([obs, data["observations"]]), torch.cat([act, data["actions"]]), elites
    )
    with torch.no_grad():
        # s' ~ M: a uniformly chosen elite per row, then its Gaussian
        member = torch.randint(0, elites.numel(), (n,), device=obs.device)
        rows = torch.arange(n, device=obs.device)
        z = mean[member, rows] + torch.randn_like(obs) * (0.5 * logvar[member, rows]).exp()
        next_obs = model.next_obs(obs, z)
        next_act, next_logp = actor.sample(next_obs)
        q_now, q_next = (
            critic(torch.cat([obs, next_obs]), torch.cat([act, next_act])).min(0).values.split(n)
        )
        v_next = soft_value(q_next.clamp(-args.q_clip, args.q_clip), next_logp, alpha)
        if terminal_fn is not None:
            v_next = v_next * (~terminal_fn(next_obs)).float()
        advantage = normalise_advantage(
            model_advantage(reward, v_next, q_now, args.gamma), args.adv_clip
        )
    log_m = common.elite_log_likelihood(mean[:, :n], logvar[:, :n], z, torch.arange(elites.numel()))
    target = model.target(data["observations"], data["next_observations"])
    nll = common.dynamics_nll(
        mean[:, n:], logvar[:, n:], target, model.max_logvar, model.min_logvar, "mean"
    )
    # the release divides by its model's output size, obs_dim + 1 (it also predicted the reward):
    # log M sums obs_dim log-densities, the NLL averages them
    weight = args.adv_weight / (obs.shape[1] + 1 if args.adv_dim_scale else 1)
    terms = {
        "adversarial": weight * reinforce_surrogate(log_m, advantage),
        "model_nll": nll,
        "model_decay": model.decay_loss(),
    }
    return terms, next_obs


# ---------------------------------------------------------------- the phases of the loop
BATCH_KEYS = ("observations", "actions", "next_observations", "terminals")


def setup(args):
    """Data, networks, optimisers and the rollout buffer of a run (main runs it, --benchmark too).
    The dynamics ensemble is created here untrained; main pretrains or loads it."""
    # D^E (10 random full trajectories), D^S, D^ES, obs statistics, on the device
    run = common.model_based_run(args)
    device = run.device
    obs_dim, act_dim = run.expert["observations"].shape[1], run.expert["actions"].shape[1]
    run.target_entropy = -float(act_dim) if args.target_entropy is None else args.target_entropy
    # the data half of each policy batch: D^S, or D^ES with its terminal flags (the release's T)
    data_sources = (run.expert, run.subopt) if args.policy_data_with_expert else (run.subopt,)
    run.policy_data = {k: torch.cat([s[k] for s in data_sources]) for k in BATCH_KEYS}

    run.actor = Actor(obs_dim, act_dim).to(device)
    run.critic = Critic(obs_dim, act_dim, args.num_q, zero_init_last=args.zero_init_critic).to(
        device
    )
    run.critic_target = copy.deepcopy(run.critic).requires_grad_(False)
    run.reward = Critic(obs_dim, act_dim, heads=1).to(device)
    run.log_alpha = LogAlpha(args.alpha).to(device)
    run.dynamics = common.DynamicsEnsemble(obs_dim, act_dim, args.num_members, args.num_elites).to(
        device
    )
    adam = common.adam_kwargs(device)
    run.actor_opt = torch.optim.Adam(run.actor.parameters(), lr=args.actor_lr, **adam)
    run.critic_opt = torch.optim.Adam(run.critic.parameters(), lr=args.critic_lr, **adam)
    run.alpha_opt = torch.optim.Adam(run.log_alpha.parameters(), lr=args.alpha_lr, **adam)
    run.reward_opt = torch.optim.Adam(run.reward.parameters(), lr=args.reward_lr, **adam)
    run.dynamics_opt = torch.optim.Adam(run.dynamics.parameters(), lr=args.dynamics_lr, **adam)
    run.critic_params, run.target_params = (
        list(run.critic.parameters()),
        list(run.critic_target.parameters()),
    )
    run.actor_params, run.reward_params = (
        list(run.actor.parameters()),
        list(run.reward.parameters()),
    )
    run.dynamics_params = [p for group in run.dynamics_opt.param_groups for p in group["params"]]
    run.generator = torch.Generator(device=device).manual_seed(args.seed)
    run.rollout_buffer = common.TransitionBuffer(args.rollout_buffer_size, obs_dim, act_dim, device)
    # the reward step's metrics, averaged over its own steps
    run.reward_means = common.RunningMeans(0)
    return run


def start_states(run, args, n):
    return common.mixed_start_states(
        run.expert["observations"], run.subopt["observations"], n, args.expert_ratio
    )


def refresh_rollouts(run, args):
    """--rollout-batch-size model rollouts of the stochastic policy, half from expert states
    (Appendix C), --rollout-length steps, restarted at the obs limit; added to the buffer."""
    rollout = common.model_rollout(
        run.dynamics, lambda o: run.actor.sample(o)[0], lambda n: start_states(run, args, n),
        args.rollout_batch_size, args.rollout_length, args.obs_limit, run.terminal_fn,
    )  # fmt: skip
    run.rollout_buffer.add(rollout)
    return rollout["mean_length"]


def sample_batches(run, args):
    """The policy batch: --data-ratio of --batch-size rows from the offline data, the rest from
    the rollout buffer, concatenated in that order (`n_data` marks the split)."""
    n_data = round(args.batch_size * args.data_ratio)
    data = common.sample_batch(run.policy_data, n_data, run.generator, BATCH_KEYS)
    rollout = run.rollout_buffer.sample(args.batch_size - n_data, run.generator)
    batch = {k: torch.cat([data[k], rollout[k]]) for k in BATCH_KEYS}
    batch["n_data"] = n_data
    return batch


def reward_phase(run, args):
    """One reward step (Appendix C: every 10 policy steps, from the policy's buffer) on
    --reward-batch-size expert pairs and as many rollout pairs; metrics to run.reward_means."""
    expert = common.sample_batch(run.expert, args.reward_batch_size, run.generator)
    rollout = run.rollout_buffer.sample(args.reward_batch_size, run.generator)
    terms, diagnostics = reward_loss_terms(run.reward, expert, rollout, args)
    common.optimizer_step(run.reward_opt, terms["reward_total"], run.reward_params, args.grad_clip)
    run.reward_means.add({f"losses/{k}": v for k, v in terms.items()} | diagnostics)


def adversarial_phase(run, args, alpha):
    """--adv-steps model steps on eq. 14 along a branched rollout of --adv-batch-size rows: rows
    restart from fresh starts (half expert) at the obs limit (Appendix C) or at a termination
    (--use-terminals); the whole batch restarts every --adv-rollout-length steps (the release).
    Returns the mean (adversarial, model NLL, restarted share) as a device tensor."""
    n = args.adv_batch_size
    obs = start_states(run, args, n)
    sums = torch.zeros(3, device=run.device)
    for i in range(args.adv_steps):
        data = common.sample_batch(run.model_data, n, run.generator)
        terms, next_obs = adversarial_loss_terms(
            run.dynamics, run.actor, run.critic, run.reward, obs, data, args, alpha, run.terminal_fn
        )
        # eq. 14: the adversarial term + the supervised loss on D^ES (NLL and the
        # release's weight decay)
        model_loss = terms["adversarial"] + terms["model_nll"] + terms["model_decay"]
        common.optimizer_step(run.dynamics_opt, model_loss, run.dynamics_params, args.grad_clip)
        restart = (next_obs.abs() > args.obs_limit).any(-1)
        if run.terminal_fn is not None:
            restart |= run.terminal_fn(next_obs)
        sums += torch.stack(
            [terms["adversarial"].detach(), terms["model_nll"].detach(), restart.float().mean()]
        )
        if (i + 1) % args.adv_rollout_length == 0:
            obs = start_states(run, args, n)
        else:
            obs = torch.where(restart[:, None], start_states(run, args, n), next_obs)
    return sums / max(args.adv_steps, 1)


@torch.no_grad()
def reward_correlation(run, args):
    """Diagnostic only (rewards are never trained on): Pearson correlation of the learned
    reward r_psi(s,a) with the dataset reward on held-out expert trajectories plus up to 10k
    suboptimal transitions."""
    parts = ([run.heldout] if run.heldout is not None else []) + [
        {k: v[:10_000] for k, v in run.subopt.items()}
    ]
    data = {k: torch.cat([p[k] for p in parts]) for k in ("observations", "actions", "rewards")}
    reward = learned_reward(run.reward, data["observations"], data["actions"], args.reward_clip)
    return float(np.corrcoef(reward.cpu().numpy(), data["rewards"].cpu().numpy())[0, 1])


def evaluate(run, args, episodes, step):
    metrics = common.evaluate_policy(
        run.actor.act, args, episodes, step, run.obs_mean, run.obs_std, run.device
    )
    return metrics | {"diagnostics/reward_correlation": reward_correlation(run, args)}


def train_step(run, args, step, means):
    """One iteration of the loop, its phases in the release's order; per-step metrics go to
    `means` (common.RunningMeans) without a host sync; --benchmark times it too."""
    # 1. every --rollout-every steps: roll the policy out in the model into the rollout buffer
    if (step - 1) % args.rollout_every == 0 or run.rollout_buffer.size == 0:
        means.latest["rollout/mean_length"] = refresh_rollouts(run, args)
    # the temperature from before this step's updates, for every loss of the step
    alpha = run.log_alpha.value.detach().exp()
    # 2. policy batch: offline rows and rollout rows
    batch = sample_batches(run, args)
    # 3. critic: soft TD on the learned reward, r = sg(r_psi(s,a))
    terms, diagnostics = critic_loss_terms(
        run.critic, run.critic_target, run.actor, run.reward, batch, args, alpha
    )
    common.optimizer_step(run.critic_opt, terms["critic"], run.critic_params, args.grad_clip)
    # 4. actor: SAC's policy step against the updated critic, on the same states
    loss_actor, logp = policy_loss_terms(run.actor, run.critic, batch["observations"], alpha)
    # no gradient into the critic
    common.optimizer_step(run.actor_opt, loss_actor, run.actor_params, args.grad_clip)
    # 5. temperature: towards the target entropy (-|A|), with the actor step's log pi
    loss_alpha = alpha_loss(run.log_alpha.value, logp, run.target_entropy)
    common.optimizer_step(run.alpha_opt, loss_alpha, [run.log_alpha.value], args.grad_clip)
    # 6. target critic: Polyak averaging with rate tau
    with torch.no_grad():
        torch._foreach_lerp_(run.target_params, run.critic_params, args.tau)
    # 7. every --adv-every steps: adversarial model steps on eq. 14 (REINFORCE of eq. 15)
    if step % args.adv_every == 0 and args.adv_steps > 0:
        adversarial, model_nll, restarted = adversarial_phase(run, args, alpha)
        means.latest.update(
            {
                "losses/adversarial": adversarial,
                "losses/model_nll": model_nll,
                "rollout/adv_restart_rate": restarted,
            }
        )
    # 8. every --reward-every steps: one reward step, expert pairs against the rollout buffer
    if step % args.reward_every == 0:
        reward_phase(run, args)
    losses = {f"losses/{k}": v for k, v in terms.items()} | {
        "losses/actor": loss_actor,
        "losses/alpha": loss_alpha,
    }
    means.add(losses | {"charts/entropy": -logp.mean(), "charts/alpha": alpha} | diagnostics)


# ---------------------------------------------------------------- training
def main(args):
    """Setup, dynamics pretraining (Appendix C; the same cached model as irmirl.py for the same
    data and flags), then the loop (train_step) in the run every script shares (common.train:
    logging, evaluation, checkpoints, resume)."""
    run = setup(args)
    means = common.RunningMeans()  # the open log period travels with the checkpoint
    modules = {
        "actor": run.actor, "critic": run.critic, "critic_target": run.critic_target,
        "reward": run.reward, "log_alpha": run.log_alpha, "dynamics": run.dynamics,
        "actor_opt": run.actor_opt,
        "critic_opt": run.critic_opt, "alpha_opt": run.alpha_opt, "reward_opt": run.reward_opt,
        "dynamics_opt": run.dynamics_opt, "rollout_buffer": run.rollout_buffer,
        "metrics": means, "reward_metrics": run.reward_means,
    }  # fmt: skip

    def pretrain():
        info = common.pretrain_dynamics(args, run.dynamics, run.model_data, run.device)
        return common.pretraining_metrics(info)

    def flush(step):  # one host transfer per RunningMeans; the reward steps' if the period had any
        logged = means.flush(step)
        if run.reward_means.count:
            reward = run.reward_means.flush(step)
            logged |= {k: v for k, v in reward.items() if "per_second" not in k}
        return logged | {"rollout/buffer_size": run.rollout_buffer.size}

    def model():  # tools/transfer.py reads the explicit reward r_psi(s,a) from here
        names = ("actor", "critic", "critic_target", "reward", "dynamics")
        return {"script": "rmirl"} | {k: modules[k].state_dict() for k in names}

    if args.benchmark:  # an untrained model but for the data's delta statistics, to stay in range
        run.dynamics.fit_delta(run.model_data["next_observations"] - run.model_data["observations"])
    alpha = run.log_alpha.value.detach().exp()
    phases = [  # timed alone by --benchmark
        ("rollout refresh", "rollout", args.rollout_every, lambda: refresh_rollouts(run, args)),
        (
            "adversarial phase",
            "adversarial",
            args.adv_every,
            lambda: adversarial_phase(run, args, alpha),
        ),
        ("reward step", "reward", args.reward_every, lambda: reward_phase(run, args)),
    ]
    return common.train(
        "rmirl", args, run, modules,
        step=lambda step: train_step(run, args, step, means),
        evaluate=lambda episodes, step: evaluate(run, args, episodes, step),
        flush=flush, model=model, pretrain=pretrain, phases=phases,
    )  # fmt: skip


if __name__ == "__main__":
    common.run_cli(main, parse_args)
