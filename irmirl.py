"""i-RMIRL: implicit-reward robust model-based offline IRL (the paper's method).

Paper: "Implicit vs. Explicit Offline Inverse Reinforcement Learning: A Credit
Assignment Perspective" (eq. 3 and 10-16, Algorithm 1, Appendix C, Table 2). One
critic Q carries the reward implicitly, R = Q - gamma V(s'): it is pushed up on 10
expert trajectories and down on rollouts of the policy in a learned dynamics ensemble
(preference learning), and TD-regularised towards gamma V(s') (credit assignment).
The ensemble is trained adversarially against Q as in RMIRL (Wei et al. 2023).
Docs: docs/irmirl.md. Read `main` top to bottom: its loop is Algorithm 1, line by line.

    python irmirl.py --env hopper --td-weight 0.5 --expert-ratio 0.5
    python irmirl.py --env hopper --total-steps 5000 --eval-episodes 2
    python irmirl.py --env hopper --benchmark 2000  # updates/s of the full loop, nothing written
"""

import copy
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common

# --release: the release's value of each switch between the paper's text and the release (the
# values it trains with, docs/irmirl.md's table; where the paper is silent the default is already
# the release's), and its adversarial steps per phase (Table 2: 50)
RELEASE = {
    "expert_ratio_mode": "release", "adv_dim_scale": True, "model_nll_members": "elites",
    "adv_q_clip": True, "adv_entropy": True, "bc_weight": 1.0, "separate_td_batch": True,
    "zero_init_critic": True, "grad_clip": 1000.0, "actor_grad_clip": 0.0, "adv_steps": 100,
}  # fmt: skip

# gradient-penalty targets of the authors' release, per env (Appendix C: a target that is
# too small hurts; walker2d needs the tighter one)
GP_TARGETS = {"hopper": 600.0, "halfcheetah": 600.0, "walker2d": 100.0}


def build_parser():
    """The command line, flags and checks; parse_args runs it (tools/sweep.py reads
    its flags and defaults)."""
    # fmt: off
    p = common.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_common_args(p, total_steps=1_000_000, num_expert_trajs=10)
    positive_int, positive, non_negative = (
        common.POSITIVE_INT, common.POSITIVE_FLOAT, common.NON_NEGATIVE_FLOAT
    )
    g = p.add_argument_group("i-RMIRL (defaults: paper Table 2)")
    g.add_argument("--expert-ratio", type=common.UNIT_FLOAT, default=0.5,
                   help="kappa: share of model rollouts started from expert "
                   "states (Fig. 2 ablation)")
    g.add_argument("--td-weight", type=non_negative, default=0.5,
                   help="beta: weight of the TD regulariser (Fig. 2 ablation; 0 = implicit BC)")
    g.add_argument("--gamma", type=common.OPEN_UNIT_FLOAT, default=0.99, help="discount factor")
    g.add_argument("--tau", type=common.OPEN_UNIT_FLOAT, default=5e-3,
                   help="Polyak rate of the target critic")
    g.add_argument("--alpha", type=non_negative, default=0.1, help="fixed SAC temperature")
    g.add_argument("--batch-size", type=common.ranged(int, 2), default=256,
                   help="rows per critic step: half expert pairs, half rollout pairs "
                   "(release: 128 + 128)")
    g.add_argument("--actor-lr", type=positive, default=3e-4,
                   help="Adam learning rate of the policy")
    g.add_argument("--critic-lr", type=positive, default=3e-4, help="initial critic learning rate")
    g.add_argument("--critic-lr-min", type=positive, default=1e-5,
                   help="critic learning rate after the annealing")
    g.add_argument("--critic-lr-anneal-epochs", type=positive_int, default=300,
                   help="epochs of cosine annealing (Table 2: critic warmup epochs)")
    g.add_argument("--steps-per-epoch", type=positive_int, default=1000,
                   help="gradient steps per epoch (1000 epochs x 1000 steps)")
    g.add_argument("--num-q", type=int, default=2, choices=[1, 2],
                   help="Q heads: 2 = double Q (min for targets), 1 = single Q")
    g.add_argument("--q-clip", type=positive, default=1000.0,
                   help="targets Q_targ(s',a') are clipped to [-q-clip, q-clip] "
                   "(Appendix C); never the online Q")
    g.add_argument("--gp-weight", type=non_negative, default=10.0,
                   help="weight of the hinge gradient penalty on the critic (0 = off)")
    g.add_argument("--gp-target", type=non_negative, default=None,
                   help="hinge target of ||grad_(s,a) Q||_inf (default: 600 "
                   "hopper/halfcheetah, 100 walker2d)")
    g, _ = common.add_model_args(p, rollout_length=20, adv_steps=50)  # Table 2
    g.add_argument("--model-retain-epochs", type=positive_int, default=5,
                   help="epochs of rollouts the buffer keeps (--rollout-buffer-size binds first)")
    g.add_argument("--use-terminals", action="store_true",
                   help="stop rollouts and cut V(s') at env terminations (paper: off, it hurts)")
    g = p.add_argument_group(
        "the paper or the authors' release (docs/irmirl.md's table; --release: all the release's)"
    )
    p.add_preset(g, "--release", RELEASE,
                 help="the authors' release's choice on every switch of this group, and its 100 "
                 "adversarial steps (a flag given here too keeps its own value)")
    g.add_argument("--expert-ratio-mode", default="paper", choices=["paper", "release"],
                   help="paper: each start is an expert state w.p. kappa; release: floor(n kappa) "
                   "expert starts, the rest from expert + suboptimal states")
    g.add_argument("--no-adv-dim-scale", dest="adv_dim_scale", action="store_false",
                   help="do not divide the REINFORCE term by obs_dim + 1 (the release divides; "
                   "the paper is silent)")
    g.add_argument("--model-nll-members", default="elites", choices=["elites", "all"],
                   help="members whose NLL the adversarial update averages (release: "
                   "elites) or sums (all)")
    g.add_argument("--adv-q-clip", action="store_true",
                   help="clip Q(s,a) and Q(s',a') in the advantage to [-q-clip, q-clip] "
                   "(release; eq. 15: none)")
    g.add_argument("--adv-entropy", action="store_true",
                   help="advantage gamma (Q(s',a') - alpha log pi(a'|s')) - Q(s,a), as the "
                   "release (eq. 15: none)")
    g.add_argument("--bc-weight", type=non_negative, default=0.0,
                   help="extra implicit-BC term -(E_E[Q(s,a_E)] - E_E[Q(s,pi(s))]) (release: 1)")
    g.add_argument("--separate-td-batch", action="store_true",
                   help="TD term on its own batch of batch-size/2 expert + batch-size/2 "
                   "rollout pairs (release)")
    g.add_argument("--zero-init-critic", action="store_true",
                   help="last critic layer initialised to zero (release)")
    g.add_argument("--grad-clip", type=non_negative, default=1000.0,
                   help="gradient-norm clip of the critic and dynamics updates "
                   "(release: 1000; 0 = off)")
    g.add_argument("--actor-grad-clip", type=non_negative, default=0.0,
                   help="gradient-norm clip of the actor update (release: none, "
                   "unlike its RMIRL; 0 = off)")
    g = p.add_argument_group("speed")
    g.add_argument("--compile", default="off", choices=common.COMPILE_MODES,
                   help="torch.compile the critic and actor losses in this mode "
                   "(docs/irmirl.md: no gain on an idle CPU core, ~40 s to compile; "
                   "reduce-overhead adds CUDA graphs)")
    # fmt: on
    common.add_dynamics_args(p)
    p.checks.append(default_gp_target)
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def default_gp_target(parser, args):
    """--gp-target left out is the env's (after the resume check, which leaves
    a None to the script)."""
    if args.gp_target is None:
        args.gp_target = GP_TARGETS[args.env]


# ---------------------------------------------------------------- losses (eq. 3, 10-16)
def contrastive_loss(q_expert, q_learner):
    """Preference learning of eq. 3/13, negated for minimisation:
    -(E_{D^E}[Q(s,a)] - E_{d_M^pi}[Q(s,a)]). Inputs [heads, batch]; heads averaged."""
    return (q_learner.mean(-1) - q_expert.mean(-1)).mean()


def soft_value(q_next, logp_next, alpha):
    """One-sample soft value V(s') = Q(s',a') - alpha log pi(a'|s'), a' ~ pi(.|s'), where Q is
    the target critic (min over its heads; Appendix C: values from policy samples, no value net)."""
    return q_next - alpha * logp_next


def implicit_reward(q, v_next, gamma):
    """The implicit reward R(s,a) = Q(s,a) - gamma V(s') (eq. 10)."""
    return q - gamma * v_next


def td_regulariser(q, v_next, gamma, td_weight):
    """Credit assignment of eq. 3/11: beta E_{D^mix}[(Q(s,a) - gamma V(s'))^2]. Semi-gradient:
    the caller computes v_next without grad, so only Q(s,a) moves."""
    return td_weight * implicit_reward(q, v_next, gamma).pow(2).mean(-1).mean()


def hinge_gradient_penalty(grad_inf_norm, target):
    """IBC's one-sided gradient penalty (Florence et al. 2022), as the authors' release applies
    it: E[max(0, ||grad_x f(x)||_inf - target)^2] over the rows of `grad_inf_norm`."""
    return F.relu(grad_inf_norm - target).pow(2).mean()


def actor_loss(q_pi, logp, alpha):
    """SAC's policy loss E_s[alpha log pi(a|s) - Q(s,a)], a ~ pi reparameterised; Q is the
    critic (min over heads) or, in ibc.py, the energy. Its minimiser is pi ∝ exp(Q/alpha)."""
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
    estimate of grad E_{s'~M}[f(s')] for the part f of A that depends on s' (i-RMIRL: gamma V(s');
    RMIRL: r + gamma V(s')); a baseline inside A adds nothing, since E[grad log M] = 0."""
    return (advantage.detach() * log_prob).mean()


def critic_lr(step, args):
    """Cosine annealing from --critic-lr to --critic-lr-min over --critic-lr-anneal-epochs
    epochs, then held at the minimum (Appendix C)."""
    frac = min(step / (args.critic_lr_anneal_epochs * args.steps_per_epoch), 1.0)
    return args.critic_lr_min + 0.5 * (args.critic_lr - args.critic_lr_min) * (
        1 + math.cos(math.pi * frac)
    )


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


# ---------------------------------------------------------------- objectives on batches
def critic_loss_terms(critic, critic_target, actor, expert, rollout, args, td_batch=None):
    """Eq. 13 (negated), every term separately, from ONE critic forward over the rows
    [expert | rollout | the release's separate TD rows | expert states with policy actions]
    and ONE actor + target-critic forward for V(s'). Without `td_batch` the TD term runs on
    the contrastive batch itself, a D^mix = D^E U rollouts minibatch. Batches are dicts of
    normalised tensors; `terminals` is read only with --use-terminals.
    Returns (terms, diagnostics)."""
    separate = td_batch is not None
    td_expert, td_rollout = td_batch if separate else (expert, rollout)
    n_expert, n_rollout, n_td_expert = (
        b["observations"].shape[0] for b in (expert, rollout, td_expert)
    )
    td_next = torch.cat([td_expert["next_observations"], td_rollout["next_observations"]])
    bc_obs = expert["observations"][: expert["observations"].shape[0] if args.bc_weight > 0 else 0]
    with torch.no_grad():
        # one actor forward: a' ~ pi(.|s') for V(s'), and the policy actions
        # of the release's BC term
        actions, logp = actor.sample(torch.cat([td_next, bc_obs]))
        next_actions, bc_actions = actions.split([td_next.shape[0], bc_obs.shape[0]])
        # only the target is clipped (Al-Hafez et al. 2023): a clip of the online Q below would
        # stop its gradient on every row beyond the clip, and a saturated critic could never recover
        q_next = critic_target(td_next, next_actions).clamp(-args.q_clip, args.q_clip).min(0).values
        v_next = soft_value(q_next, logp[: td_next.shape[0]], args.alpha)
        if args.use_terminals:
            v_next = v_next * (1 - torch.cat([td_expert["terminals"], td_rollout["terminals"]]))
    td_rows = [td_expert, td_rollout] if separate else []
    obs = torch.cat(
        [
            expert["observations"],
            rollout["observations"],
            *(b["observations"] for b in td_rows),
            bc_obs,
        ]
    )
    act = torch.cat(
        [expert["actions"], rollout["actions"], *(b["actions"] for b in td_rows), bc_actions]
    )
    n = n_expert + n_rollout  # the penalised rows
    # under torch.compile (--compile) the penalty's input gradient is written forward (compile
    # refuses a double backward); eager, autograd takes it off the same forward
    explicit_grad = args.gp_weight > 0 and torch.compiler.is_compiling()
    if args.gp_weight > 0 and not explicit_grad:
        # the penalty reads dQ/d(s,a) off this same forward (a second forward of the penalised rows
        # cost ~20% of the update): each head gets its own copy of the inputs, so autograd returns
        # each head's gradient rather than their sum
        heads = critic.layers[0].weight.shape[0]
        obs, act = (x.expand(heads, -1, -1).clone().requires_grad_(True) for x in (obs, act))
    if explicit_grad:
        q, grad_input = common.critic_with_input_grad(critic, obs, act, n)
    else:
        q = critic(obs, act)
    sizes = [n_expert, n_rollout, td_next.shape[0] if separate else 0, bc_obs.shape[0]]
    q_expert, q_rollout, q_td_rows, q_bc = q.split(sizes, dim=1)
    q_td = q_td_rows if separate else torch.cat([q_expert, q_rollout], 1)

    terms = {
        "contrastive": contrastive_loss(q_expert, q_rollout),
        "td": td_regulariser(q_td, v_next, args.gamma, args.td_weight),
    }
    total = terms["contrastive"] + terms["td"]
    if args.bc_weight > 0:
        terms["implicit_bc"] = contrastive_loss(q_expert, q_bc)
        total = total + args.bc_weight * terms["implicit_bc"]
    diagnostics = {}
    if args.gp_weight > 0:
        # the release's penalty: at every expert and rollout pair of the batch, per head, averaged
        if explicit_grad:
            norm = grad_input.abs().amax(-1)
        else:
            grad_obs, grad_act = torch.autograd.grad(q[:, :n].sum(), (obs, act), create_graph=True)
            norm = torch.maximum(grad_obs[:, :n].abs().amax(-1), grad_act[:, :n].abs().amax(-1))
        terms["gradient_penalty"] = hinge_gradient_penalty(norm, args.gp_target)
        if common.penalty_is_backpropagated(norm, args.gp_target, explicit_grad):
            total = total + args.gp_weight * terms["gradient_penalty"]
        diagnostics["values/grad_inf_norm"] = norm.detach().mean()
    terms["critic_total"] = total
    with torch.no_grad():
        reward = implicit_reward(q_td, v_next, args.gamma)
        diagnostics |= {
            "values/q_expert": q_expert.mean(),
            "values/q_rollout": q_rollout.mean(),
            "values/implicit_reward_expert": reward[:, :n_td_expert].mean(),
            "values/implicit_reward_rollout": reward[:, n_td_expert:].mean(),
        }
    return terms, diagnostics


def policy_loss_terms(actor, critic, obs, args):
    """SAC actor step on (expert and rollout) states; the critic is only read."""
    actions, logp = actor.sample(obs)
    q = critic(obs, actions).min(0).values  # unclipped: a clip would zero dQ/da on saturated rows
    return actor_loss(q, logp, args.alpha), -logp.detach().mean()


def adversarial_loss_terms(model, actor, critic, obs, data, args, terminal_fn=None):
    """Eq. 14: (1/lambda) E_{d_M^pi}[Q] by eq. 15's REINFORCE + the supervised NLL on a
    D^ES batch `data`. `obs` are the current states of the branched rollout (Rigter et
    al. 2022); one model step is taken from them. The adversarial and NLL rows go through
    the ensemble in one forward (of the elites only, unless --model-nll-members all).
    Returns (terms, next_obs)."""
    n, obs_dim = obs.shape
    with torch.no_grad():
        act = actor.sample(obs)[0]
    only_elites = args.model_nll_members == "elites"
    members = model.elites if only_elites else None
    mean, logvar = model(
        torch.cat([obs, data["observations"]]), torch.cat([act, data["actions"]]), members
    )
    elites = torch.arange(model.elites.numel(), device=obs.device) if only_elites else model.elites
    with torch.no_grad():
        # s' ~ M: a uniformly chosen elite per row, then its Gaussian
        member = elites[torch.randint(0, elites.numel(), (n,), device=obs.device)]
        rows = torch.arange(n, device=obs.device)
        z = mean[member, rows] + torch.randn_like(obs) * (0.5 * logvar[member, rows]).exp()
        next_obs = model.next_obs(obs, z)
        next_act, next_logp = actor.sample(next_obs)
        q_now, q_next = (
            critic(torch.cat([obs, next_obs]), torch.cat([act, next_act])).min(0).values.split(n)
        )
        # the advantage is standardised and clipped anyway; this only caps outliers first
        if args.adv_q_clip:
            q_now, q_next = (
                q_now.clamp(-args.q_clip, args.q_clip),
                q_next.clamp(-args.q_clip, args.q_clip),
            )
        if args.adv_entropy:  # the release's soft value in place of eq. 15's Q(s',a')
            q_next = q_next - args.alpha * next_logp
        if terminal_fn is not None:
            q_next = q_next * (~terminal_fn(next_obs)).float()
        advantage = normalise_advantage(model_advantage(q_next, q_now, args.gamma), args.adv_clip)
    log_m = common.elite_log_likelihood(mean[:, :n], logvar[:, :n], z, elites)
    # the release divides the surrogate by the model's output size (obs_dim + its reward head)
    scale = args.adv_weight / (obs_dim + 1) if args.adv_dim_scale else args.adv_weight
    target = model.target(data["observations"], data["next_observations"])
    nll = common.dynamics_nll(
        mean[:, n:],
        logvar[:, n:],
        target,
        model.max_logvar,
        model.min_logvar,
        "mean" if only_elites else "sum",
    )
    terms = {
        "adversarial": scale * reinforce_surrogate(log_m, advantage),
        "model_nll": nll,
        "model_decay": model.decay_loss(),
    }
    return terms, next_obs


# ---------------------------------------------------------------- the phases of Algorithm 1
BATCH_KEYS = ("observations", "actions", "next_observations", "terminals")


def setup(args):
    """Data, networks, optimisers and the rollout buffer of a run (main runs it, --benchmark too).
    The dynamics ensemble is created here untrained; main pretrains or loads it."""
    # D^E (10 random full trajectories), D^S, D^ES, obs statistics, on the device
    run = common.model_based_run(args)
    device = run.device
    obs_dim, act_dim = run.expert["observations"].shape[1], run.expert["actions"].shape[1]

    run.actor = Actor(obs_dim, act_dim).to(device)
    run.critic = Critic(obs_dim, act_dim, args.num_q, zero_init_last=args.zero_init_critic).to(
        device
    )
    run.critic_target = copy.deepcopy(run.critic).requires_grad_(False)
    run.dynamics = common.DynamicsEnsemble(obs_dim, act_dim, args.num_members, args.num_elites).to(
        device
    )
    adam = common.adam_kwargs(device)
    run.actor_opt = torch.optim.Adam(run.actor.parameters(), lr=args.actor_lr, **adam)
    run.critic_opt = torch.optim.Adam(run.critic.parameters(), lr=args.critic_lr, **adam)
    run.dynamics_opt = torch.optim.Adam(run.dynamics.parameters(), lr=args.dynamics_lr, **adam)
    run.critic_params, run.target_params = (
        list(run.critic.parameters()),
        list(run.critic_target.parameters()),
    )
    run.actor_params = list(run.actor.parameters())
    run.generator = torch.Generator(device=device).manual_seed(args.seed)
    # MBPO's model pool: rollouts of the last --model-retain-epochs epochs
    refreshes_per_epoch = math.ceil(args.steps_per_epoch / args.rollout_every)
    retained = (
        args.model_retain_epochs
        * refreshes_per_epoch
        * args.rollout_batch_size
        * args.rollout_length
    )
    capacity = min(retained, args.rollout_buffer_size)
    run.rollout_buffer = common.TransitionBuffer(capacity, obs_dim, act_dim, device)
    return run


def start_states(run, args, n):
    expert, subopt = run.expert["observations"], run.subopt["observations"]
    return common.mixed_start_states(expert, subopt, n, args.expert_ratio, args.expert_ratio_mode)


def refresh_rollouts(run, args):
    """Algorithm 1 line 2: --rollout-batch-size model rollouts of pi from
    D^ES_kappa, added to the buffer."""
    rollout = common.model_rollout(
        run.dynamics, lambda o: run.actor.sample(o)[0], lambda n: start_states(run, args, n),
        args.rollout_batch_size, args.rollout_length, args.obs_limit, run.terminal_fn,
    )  # fmt: skip
    run.rollout_buffer.add(rollout)
    return rollout["mean_length"]


def sample_batches(run, args):
    """Algorithm 1 lines 3-4: --batch-size / 2 expert pairs from D^E and as many learner pairs
    from the rollout buffer (and the release's separate TD batch of the same sizes, when asked)."""
    half = args.batch_size // 2
    expert = common.sample_batch(run.expert, half, run.generator, BATCH_KEYS)
    rollout = run.rollout_buffer.sample(half, run.generator)
    td_batch = None
    if args.separate_td_batch:
        td_batch = (
            common.sample_batch(run.expert, half, run.generator, BATCH_KEYS),
            run.rollout_buffer.sample(half, run.generator),
        )
    return expert, rollout, td_batch


def adversarial_phase(run, args):
    """Algorithm 1 lines 6-8: --adv-steps model steps on eq. 14 along branched rollouts that
    restart (from D^ES_kappa) on the obs limit, on termination, or after --rollout-length steps.
    Returns the mean (adversarial, model NLL) losses as a device tensor."""
    obs = start_states(run, args, args.adv_batch_size)
    age = torch.zeros(args.adv_batch_size, device=run.device)
    sums = torch.zeros(2, device=run.device)
    params = [p for group in run.dynamics_opt.param_groups for p in group["params"]]
    for _ in range(args.adv_steps):
        data = common.sample_batch(run.model_data, args.adv_batch_size, run.generator)
        terms, next_obs = adversarial_loss_terms(
            run.dynamics, run.actor, run.critic, obs, data, args, run.terminal_fn
        )
        # eq. 14: the adversarial term + the supervised loss on D^ES (NLL and the
        # release's weight decay)
        model_loss = terms["adversarial"] + terms["model_nll"] + terms["model_decay"]
        common.optimizer_step(run.dynamics_opt, model_loss, params, args.grad_clip)
        sums += torch.stack([terms["adversarial"].detach(), terms["model_nll"].detach()])
        age += 1
        restart = (next_obs.abs() > args.obs_limit).any(-1) | (age >= args.rollout_length)
        if run.terminal_fn is not None:
            restart |= run.terminal_fn(next_obs)
        obs = torch.where(restart[:, None], start_states(run, args, args.adv_batch_size), next_obs)
        age = torch.where(restart, torch.zeros_like(age), age)
    return sums / max(args.adv_steps, 1)


@torch.no_grad()
def reward_correlation(run, args):
    """Diagnostic only (rewards are never trained on): Pearson correlation of the implicit
    reward min_h Q - gamma V(s') with the dataset reward on held-out expert trajectories
    plus up to 10k suboptimal transitions."""
    parts = ([run.heldout] if run.heldout is not None else []) + [
        {k: v[:10_000] for k, v in run.subopt.items()}
    ]
    data = {
        k: torch.cat([p[k] for p in parts])
        for k in ("observations", "actions", "next_observations", "rewards")
    }
    next_act, logp = run.actor.sample(data["next_observations"])
    v_next = soft_value(
        run.critic_target(data["next_observations"], next_act).min(0).values, logp, args.alpha
    )
    reward = implicit_reward(
        run.critic(data["observations"], data["actions"]).min(0).values, v_next, args.gamma
    )
    return float(np.corrcoef(reward.cpu().numpy(), data["rewards"].cpu().numpy())[0, 1])


def evaluate(run, args, episodes, step):
    metrics = common.evaluate_policy(
        run.actor.act, args, episodes, step, run.obs_mean, run.obs_std, run.device
    )
    return metrics | {"diagnostics/reward_correlation": reward_correlation(run, args)}


def train_step(run, args, step, means):
    """One iteration of Algorithm 1, its lines in order; per-step metrics go to `means`
    (common.RunningMeans) without a host sync; --benchmark times it too."""
    # line 2: roll out pi in the model from D^ES_kappa into the rollout buffer
    if (step - 1) % args.rollout_every == 0 or run.rollout_buffer.size == 0:
        means.latest["rollout/mean_length"] = refresh_rollouts(run, args)
    # lines 3-4: expert pairs from D^E, learner pairs from the rollout buffer
    expert, rollout, td_batch = sample_batches(run, args)
    # line 5, critic: one gradient step on eq. 13 (negated), cosine-annealed learning rate
    for group in run.critic_opt.param_groups:
        group["lr"] = critic_lr(step, args)
    terms, diagnostics = common.compiled(critic_loss_terms, args.compile)(
        run.critic, run.critic_target, run.actor, expert, rollout, args, td_batch
    )
    common.optimizer_step(run.critic_opt, terms["critic_total"], run.critic_params, args.grad_clip)
    # line 5, actor: SAC's policy step against the updated critic, on the batch's
    # expert and rollout states
    policy_obs = torch.cat([expert["observations"], rollout["observations"]])
    loss_actor, entropy = common.compiled(policy_loss_terms, args.compile)(
        run.actor, run.critic, policy_obs, args
    )
    # no gradient into the critic
    common.optimizer_step(run.actor_opt, loss_actor, run.actor_params, args.actor_grad_clip)
    # line 5, target critic: Polyak averaging with rate tau
    with torch.no_grad():
        torch._foreach_lerp_(run.target_params, run.critic_params, args.tau)
    # lines 6-8: every --adv-every steps, a few adversarial model steps on
    # eq. 14 (REINFORCE of eq. 15)
    if step % args.adv_every == 0 and args.adv_steps > 0:
        adversarial, model_nll = adversarial_phase(run, args)
        means.latest.update({"losses/adversarial": adversarial, "losses/model_nll": model_nll})
    losses = {f"losses/{k}": v for k, v in terms.items()} | {"losses/actor": loss_actor}
    means.add(losses | {"charts/entropy": entropy} | diagnostics)


# ---------------------------------------------------------------- training
def main(args):
    """Setup, dynamics pretraining (Appendix C), then Algorithm 1 (train_step) in the run every
    script shares (common.train: logging, evaluation, checkpoints, resume)."""
    run = setup(args)
    means = common.RunningMeans()  # the open log period travels with the checkpoint
    modules = {
        "actor": run.actor, "critic": run.critic, "critic_target": run.critic_target,
        "dynamics": run.dynamics, "actor_opt": run.actor_opt, "critic_opt": run.critic_opt,
        "dynamics_opt": run.dynamics_opt, "rollout_buffer": run.rollout_buffer, "metrics": means,
    }  # fmt: skip

    def pretrain():
        info = common.pretrain_dynamics(args, run.dynamics, run.model_data, run.device)
        return common.pretraining_metrics(info)

    def flush(step):  # one host sync per log period
        logged = means.flush(step) | {"rollout/buffer_size": run.rollout_buffer.size}
        return logged | {"charts/critic_lr": critic_lr(step, args)}

    def model():  # tools/transfer.py reads the reward, Q - gamma V(s'), from here
        names = ("actor", "critic", "critic_target", "dynamics")
        return {"script": "irmirl"} | {k: modules[k].state_dict() for k in names}

    if args.benchmark:  # an untrained model but for the data's delta statistics, to stay in range
        run.dynamics.fit_delta(run.model_data["next_observations"] - run.model_data["observations"])
    phases = [  # timed alone by --benchmark
        ("rollout refresh", "rollout", args.rollout_every, lambda: refresh_rollouts(run, args)),
        ("adversarial phase", "adversarial", args.adv_every, lambda: adversarial_phase(run, args)),
    ]
    return common.train(
        "irmirl", args, run, modules,
        step=lambda step: train_step(run, args, step, means),  # Algorithm 1, lines 2-8
        evaluate=lambda episodes, step: evaluate(run, args, episodes, step),
        flush=flush, model=model, pretrain=pretrain, phases=phases,
    )  # fmt: skip


if __name__ == "__main__":
    common.run_cli(main, parse_args)
