"""IBC: implicit behaviour cloning with a SAC-style sampler (the paper's energy-based baseline).

Florence et al. 2022, "Implicit Behavioral Cloning" (https://arxiv.org/abs/2109.00137), as
the paper "Implicit vs. Explicit Offline Inverse Reinforcement Learning: A Credit Assignment
Perspective" runs it (Table 1, column IBC; Appendix C; eq. 16 and B.4): an energy E(s,a) is
trained with info-NCE to rank each expert action above 1 policy sample and 3 uniform actions,
and a SAC policy, trained on the energy at expert states, replaces IBC's Langevin sampler.
No reward, no TD term, no target network, no suboptimal data. Docs: docs/ibc.md.

    python ibc.py --env hopper
    python ibc.py --env hopper --total-steps 5000 --eval-episodes 2
    python ibc.py --env hopper --benchmark 2000     # updates/s, nothing written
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
    # fmt: off
    p = common.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_common_args(p, total_steps=500_000, num_expert_trajs=20)
    # the shared vocabulary keeps --dataset in every script; IBC never reads it
    p.option("--dataset").help = (
        "ignored: IBC learns from the expert trajectories only (the flag exists in every script)"
    )
    positive, non_negative = common.POSITIVE_FLOAT, common.NON_NEGATIVE_FLOAT
    g = p.add_argument_group("IBC (paper Appendix C)")
    g.add_argument("--alpha", type=non_negative, default=0.1,
                   help="fixed SAC temperature of the sampler (Appendix C: every method but RMIRL)")
    g.add_argument("--num-policy-negatives", type=common.NON_NEGATIVE_INT, default=1,
                   help="info-NCE negatives drawn from the policy per expert pair")
    g.add_argument("--num-uniform-negatives", type=common.NON_NEGATIVE_INT, default=3,
                   help="info-NCE negatives drawn uniformly within the action "
                   "bounds per expert pair")
    g = p.add_argument_group("authors' release, where the paper is silent or "
                             "disagrees (see docs/ibc.md)")
    g.add_argument("--batch-size", type=common.POSITIVE_INT, default=256,
                   help="expert states of the actor step, and expert pairs of "
                   "the energy step (each)")
    g.add_argument("--actor-lr", type=positive, default=3e-4,
                   help="Adam learning rate of the policy")
    g.add_argument("--energy-lr", type=positive, default=3e-4,
                   help="Adam learning rate of the energy")
    g.add_argument("--temperature", type=positive, default=1.0, help="info-NCE temperature")
    g.add_argument("--energy-clip", type=positive, default=100.0,
                   help="energies are bounded to [-clip, clip]")
    g.add_argument("--hard-energy-clip", action="store_true",
                   help="bound the energy with a clamp, as the release (default: "
                   "clip*tanh(E/clip), no dead gradient)")
    g.add_argument("--gp-weight", type=non_negative, default=10.0,
                   help="weight of the hinge gradient penalty (0 = off)")
    g.add_argument("--gp-target", type=non_negative, default=1.0,
                   help="hinge target of ||grad_(s,a) E||_inf")
    g.add_argument("--grad-clip", type=non_negative, default=1000.0,
                   help="gradient-norm clip of the actor and energy steps (release: 1000; 0 = off)")
    g.add_argument("--uniform-from-batch", action="store_true",
                   help="draw uniform negatives between the batch's per-dimension expert action "
                        "min and max (release) instead of the action bounds (paper)")
    g.add_argument("--auto-alpha", action="store_true",
                   help="tune alpha towards entropy -|A| (release) instead of fixing it (paper)")
    g.add_argument("--alpha-init", type=positive, default=0.2,
                   help="initial alpha of --auto-alpha (release)")
    g.add_argument("--alpha-lr", type=positive, default=3e-4,
                   help="Adam learning rate of log alpha (--auto-alpha)")
    # fmt: on
    p.checks.append(check_negatives)
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def check_negatives(parser, args):
    if args.num_policy_negatives + args.num_uniform_negatives == 0:
        parser.error(
            "info-NCE needs at least one negative: --num-policy-negatives + "
            "--num-uniform-negatives >= 1"
        )


# ---------------------------------------------------------------- losses
def clip_energy(raw, bound, hard=False):
    """E(s,a) bounded to [-bound, bound] (release: 100). A clamp passes no gradient beyond
    the bound, and info-NCE is blind to a per-state offset, so a state whose energies all
    drift past it would stop learning for good; bound*tanh(E/bound) keeps a gradient (and,
    since it compresses the logits' gaps, pulls such a state back), and differs from E by
    under 0.4% for |E| <= 10. `hard` is the release's clamp."""
    return raw.clamp(-bound, bound) if hard else bound * torch.tanh(raw / bound)


def info_nce_loss(logits, temperature=1.0):
    """-E[log softmax(logits / T)_0]: column 0 is the expert action, the other columns its
    negatives, and the positive is inside the partition (Florence et al. 2022, eq. 3)."""
    scaled = logits / temperature
    return -(scaled[:, 0] - torch.logsumexp(scaled, -1)).mean()


def info_nce_accuracy(logits):
    """Share of rows whose expert logit is the largest (ties count as misses)."""
    return (logits[:, 0] > logits[:, 1:].amax(-1)).to(logits.dtype).mean()


def uniform_actions(low, high, num, batch, generator=None):
    """[num, batch, act_dim] actions uniform in the box [low, high] (per-dimension tensors)."""
    u = torch.rand(
        num, batch, low.shape[-1], generator=generator, device=low.device, dtype=low.dtype
    )
    return low + (high - low) * u


def interpolate_actions(expert_actions, negatives, u):
    """The gradient penalty's points: u a_E + (1 - u) a_neg for every (positive, negative)
    pair; the state is shared, so only the action moves. [K, B, A] from a_E [B, A],
    negatives [K, B, A] and u [K, B, 1]."""
    return u * expert_actions + (1 - u) * negatives


def hinge_gradient_penalty(grad_inf_norm, target):
    """IBC's one-sided gradient penalty (Florence et al. 2022), as the authors' release applies
    it: E[max(0, ||grad_x f(x)||_inf - target)^2] over the rows of `grad_inf_norm`."""
    return F.relu(grad_inf_norm - target).pow(2).mean()


def energy_contrast(e_expert, e_policy):
    """E_E[E(s,a_E)] - E_{s~E, a~pi}[E(s,a)]: eq. 16's expert-state contrast. When pi is the
    soft-optimal sampler pi ∝ exp(E/alpha) it equals alpha (E_E[log pi(a_E|s)] + H(pi(.|s)))."""
    return e_expert.mean() - e_policy.mean()


def actor_loss(q_pi, logp, alpha):
    """SAC's policy loss E_s[alpha log pi(a|s) - Q(s,a)], a ~ pi reparameterised; Q is the
    critic (min over heads) or, in ibc.py, the energy. Its minimiser is pi ∝ exp(Q/alpha)."""
    return (alpha * logp - q_pi).mean()


def alpha_loss(log_alpha, logp, target_entropy):
    """SAC's temperature loss -E[alpha (log pi(a|s) + target_entropy)], log pi held fixed: alpha
    grows while the entropy -E[log pi] is below the target and shrinks above it."""
    return -(log_alpha.exp() * (logp.detach() + target_entropy)).mean()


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


def energy(net, obs, act, args):
    """E_theta(s,a) [batch]: the single-head critic (Appendix C: IBC uses a single Q), bounded."""
    return clip_energy(net(obs, act)[0], args.energy_clip, args.hard_energy_clip)


def energy_grad_inf_norm(net, obs, act, args):
    """||grad_(s,a) E(s,a)||_inf per row, over state and action inputs as the release takes it,
    differentiable (double backward) so the gradient penalty can be minimised."""
    obs, act = obs.detach().requires_grad_(True), act.detach().requires_grad_(True)
    grad_obs, grad_act = torch.autograd.grad(
        energy(net, obs, act, args).sum(), (obs, act), create_graph=True
    )
    return torch.maximum(grad_obs.abs().amax(-1), grad_act.abs().amax(-1))


# ---------------------------------------------------------------- objectives on batches
def sample_negatives(actor, obs, low, high, args, generator=None):
    """[K, B, A]: --num-policy-negatives samples of pi(.|s) (no gradient: they are constants
    of the energy step), then --num-uniform-negatives actions uniform in [low, high]."""
    n_pol, batch = args.num_policy_negatives, obs.shape[0]
    with torch.no_grad():
        policy = actor.sample(obs.repeat(n_pol, 1), generator)[0].view(n_pol, batch, low.shape[-1])
    return torch.cat(
        [policy, uniform_actions(low, high, args.num_uniform_negatives, batch, generator)]
    )


def energy_logits(net, obs, expert_actions, negatives, args):
    """[B, 1 + K] info-NCE logits, column 0 = E(s, a_E), column 1 + k = E(s, negative k), from
    ONE energy forward over the (1 + K) B rows (row r of block j is state r, action j)."""
    actions = torch.cat([expert_actions[None], negatives])  # [1 + K, B, A]
    blocks, batch = actions.shape[:2]
    obs_rows = obs.expand(blocks, -1, -1).reshape(blocks * batch, -1)
    return energy(net, obs_rows, actions.reshape(blocks * batch, -1), args).view(blocks, batch).T


def energy_loss_terms(net, actor, batch, bounds, args, generator=None):
    """The energy step: info-NCE over {a_E, negatives} + gp_weight * the hinge gradient penalty
    on interpolations between each positive and each of its negatives. `bounds` = (low, high)
    of the uniform negatives, replaced by the batch's expert action range with
    --uniform-from-batch. Returns (terms, diagnostics)."""
    obs, expert_actions = batch["observations"], batch["actions"]
    if args.uniform_from_batch:
        bounds = (expert_actions.min(0).values, expert_actions.max(0).values)
    negatives = sample_negatives(actor, obs, *bounds, args, generator)
    logits = energy_logits(net, obs, expert_actions, negatives, args)
    terms = {"info_nce": info_nce_loss(logits, args.temperature)}
    total = terms["info_nce"]
    diagnostics = {}
    if args.gp_weight > 0:
        u = torch.rand(
            negatives.shape[0],
            obs.shape[0],
            1,
            generator=generator,
            device=obs.device,
            dtype=obs.dtype,
        )
        points = interpolate_actions(expert_actions, negatives, u)
        obs_rows = obs.expand(points.shape[0], -1, -1).reshape(-1, obs.shape[1])
        norm = energy_grad_inf_norm(net, obs_rows, points.reshape(-1, points.shape[-1]), args)
        terms["gradient_penalty"] = hinge_gradient_penalty(norm, args.gp_target)
        total = total + args.gp_weight * terms["gradient_penalty"]
        diagnostics["values/grad_inf_norm"] = norm.detach().mean()
    terms["energy_total"] = total
    with torch.no_grad():
        n_pol = args.num_policy_negatives
        diagnostics["values/energy_expert"] = logits[:, 0].mean()
        diagnostics["charts/nce_accuracy"] = info_nce_accuracy(logits)
        if n_pol:
            diagnostics["values/energy_policy"] = logits[:, 1 : 1 + n_pol].mean()
            diagnostics["values/energy_contrast"] = energy_contrast(
                logits[:, 0], logits[:, 1 : 1 + n_pol]
            )
        if args.num_uniform_negatives:
            diagnostics["values/energy_uniform"] = logits[:, 1 + n_pol :].mean()
    return terms, diagnostics


def policy_loss_terms(actor, net, obs, alpha, args, generator=None):
    """SAC actor step against the energy on expert states; the energy is only read.
    Returns (loss, log-densities of the sampled actions)."""
    actions, logp = actor.sample(obs, generator)
    return actor_loss(energy(net, obs, actions, args), logp, alpha), logp


# ---------------------------------------------------------------- training
class LogAlpha(nn.Module):
    """SAC's learned temperature, kept as log alpha (positive alpha, unconstrained steps), in a
    module so that it checkpoints and resumes with the networks."""

    def __init__(self, alpha):
        super().__init__()
        self.value = nn.Parameter(torch.tensor(math.log(alpha)))


def setup(args):
    """Data, networks and optimisers of a run; shared by main and benchmark."""
    torch.set_num_threads(args.threads)
    device = common.get_device(args.device)
    common.set_seed(args.seed)
    # N random complete expert trajectories + held-out ones; statistics of the training set only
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
    obs_dim, act_dim = expert["observations"].shape[1], expert["actions"].shape[1]
    run = SimpleNamespace(device=device, obs_mean=obs_mean, obs_std=obs_std)
    run.expert = common.to_tensors(expert, device, obs_mean, obs_std)
    run.heldout = (
        common.to_tensors(heldout, device, obs_mean, obs_std)
        if len(heldout["observations"])
        else None
    )
    # the Actor's [-1, 1]^d
    run.bounds = (-torch.ones(act_dim, device=device), torch.ones(act_dim, device=device))
    run.actor = Actor(obs_dim, act_dim).to(device)
    run.energy = Critic(obs_dim, act_dim, heads=1).to(device)
    adam = common.adam_kwargs(device)
    run.actor_opt = torch.optim.Adam(run.actor.parameters(), lr=args.actor_lr, **adam)
    run.energy_opt = torch.optim.Adam(run.energy.parameters(), lr=args.energy_lr, **adam)
    run.actor_params, run.energy_params = (
        list(run.actor.parameters()),
        list(run.energy.parameters()),
    )
    run.modules = {
        "actor": run.actor,
        "energy": run.energy,
        "actor_opt": run.actor_opt,
        "energy_opt": run.energy_opt,
    }
    if args.auto_alpha:
        run.log_alpha = LogAlpha(args.alpha_init).to(device)
        run.alpha_opt = torch.optim.Adam(run.log_alpha.parameters(), lr=args.alpha_lr, **adam)
        run.modules |= {"log_alpha": run.log_alpha, "alpha_opt": run.alpha_opt}
        run.target_entropy = -float(act_dim)
    else:
        # a device tensor, like the tuned alpha, for the metrics
        run.alpha = torch.tensor(args.alpha, device=device)
    run.generator = torch.Generator(device=device).manual_seed(args.seed)
    return run


def train_step(run, args, means):
    """One iteration, in the release's order: the actor step on expert states, then the energy
    step on a fresh expert batch with negatives from the updated policy. Per-step metrics go
    to `means` (common.RunningMeans) without a host sync; main and benchmark both run this."""
    # the actor (and alpha) step: SAC against E on expert states; alpha from before its own step
    alpha = run.log_alpha.value.exp().detach() if args.auto_alpha else run.alpha
    obs = common.sample_batch(run.expert, args.batch_size, run.generator, keys=("observations",))[
        "observations"
    ]
    loss_actor, logp = policy_loss_terms(run.actor, run.energy, obs, alpha, args, run.generator)
    actor_norm = common.optimizer_step(run.actor_opt, loss_actor, run.actor_params, args.grad_clip)
    metrics = {"losses/actor": loss_actor, "charts/entropy": -logp.mean(), "charts/alpha": alpha}
    if args.auto_alpha:
        loss_alpha = alpha_loss(run.log_alpha.value, logp, run.target_entropy)
        run.alpha_opt.zero_grad(set_to_none=True)
        loss_alpha.backward()
        run.alpha_opt.step()
        metrics["losses/alpha"] = loss_alpha
    # the energy step: info-NCE + gradient penalty on a fresh expert batch
    batch = common.sample_batch(
        run.expert, args.batch_size, run.generator, keys=("observations", "actions")
    )
    terms, diagnostics = energy_loss_terms(
        run.energy, run.actor, batch, run.bounds, args, run.generator
    )
    energy_norm = common.optimizer_step(
        run.energy_opt, terms["energy_total"], run.energy_params, args.grad_clip
    )
    losses = {f"losses/{k}": v for k, v in terms.items()}
    means.add(
        metrics
        | losses
        | diagnostics
        | {"charts/actor_grad_norm": actor_norm, "charts/energy_grad_norm": energy_norm}
    )


@torch.no_grad()
def heldout_diagnostics(run):
    """The sampler's -log pi(a_E|s) on held-out expert trajectories: eq. 16's
    BC term on unseen data."""
    if run.heldout is None:
        return {}
    nll = -run.actor.log_prob(run.heldout["observations"], run.heldout["actions"]).mean()
    return {"diagnostics/heldout_policy_nll": nll.item()}


def main(args):
    """Setup, then train_step for --total-steps in the run every script shares (common.train:
    logging, evaluation, checkpoints, resume)."""
    run = setup(args)
    means = common.RunningMeans()  # the open log period travels with the checkpoint
    run.modules["metrics"] = means

    def evaluate(episodes, step):
        return common.evaluate_policy(
            run.actor.act, args, episodes, step, run.obs_mean, run.obs_std, run.device
        )

    return common.train(
        "ibc", args, run, run.modules,
        step=lambda step: train_step(run, args, means), evaluate=evaluate,
        flush=lambda step: means.flush(step) | heldout_diagnostics(run),
        model=lambda: {"actor": run.actor.state_dict(), "energy": run.energy.state_dict()},
        dataset=args.expert_dataset,
    )  # fmt: skip


if __name__ == "__main__":
    common.run_cli(main, parse_args)
