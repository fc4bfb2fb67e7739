"""rmirl.py: the loss math of the reward, soft TD, temperature and adversarial model steps,
golden values, and in-process runs of the script's own branches.

Each math test compares a function rmirl.py itself uses with an independent float64
computation written out here (manual MLP forwards, explicit Gaussian densities), so that a
sign flip, a dropped factor, a missing detach or wrong rows fails a test named after that
math, not only the golden file. Golden values (tests/golden/rmirl.json) are regenerated,
after a deliberate change of the math, with:

    REGENERATE_GOLDEN=1 pytest tests/test_rmirl.py -k golden
"""

import json
import math
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import critic_read_by_the_actor_step, descends, pre_tanh_noise, spy_adversarial_phase
from hypothesis import given, settings
from hypothesis import strategies as st
from test_scripts import argv

import common
import irmirl
import rmirl

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GOLDEN = os.path.join(ROOT, "tests", "golden", "rmirl.json")
f64 = torch.float64
OBS, ACT = 3, 2


def tiny_args(*extra):
    return rmirl.parse_args(["--env", "hopper", *extra])


def mlp(net, obs, act, head):
    """Independent forward of one head of a Critic-shaped network (SiLU MLP), from its weights."""
    x = torch.cat([obs, act], -1)
    for i, layer in enumerate(net.layers):
        x = F.linear(x, layer.weight[head].T, layer.bias[head, 0])
        x = F.silu(x) if i < len(net.layers) - 1 else x
    return x[..., 0]


def batch(n, seed, obs_dim=OBS, act_dim=ACT, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return {
        "observations": torch.randn(n, obs_dim, generator=g, dtype=f64) * scale,
        "actions": torch.rand(n, act_dim, generator=g, dtype=f64) * 2 - 1,
        "next_observations": torch.randn(n, obs_dim, generator=g, dtype=f64) * scale,
        "terminals": (torch.rand(n, generator=g) < 0.3).double(),
    }


def nets(seed=0, heads=2):
    torch.manual_seed(seed)
    actor = rmirl.Actor(OBS, ACT).double()
    critic = rmirl.Critic(OBS, ACT, heads).double()
    target = rmirl.Critic(OBS, ACT, heads).double()  # other weights than the online critic
    reward = rmirl.Critic(OBS, ACT, heads=1).double()
    return actor, critic, target, reward


# ---------------------------------------------------------------- the reward step
def reference_reward_loss(reward, expert, rollout, u, clip, gp_target, gp_weight, l2_weight):
    """-(E_E[r] - E_B[r]) + gp_weight E[max(0, ||grad r(x_hat)||_inf - c)^2] + l2_weight
    sum||psi||^2/2, float64."""
    r = lambda o, a: mlp(reward, o, a, 0).clamp(-clip, clip)  # noqa: E731
    contrast = -(
        r(expert["observations"], expert["actions"]).mean()
        - r(rollout["observations"], rollout["actions"]).mean()
    )
    x_hat = (u * torch.cat([expert["observations"], expert["actions"]], 1)
             + (1 - u) * torch.cat([rollout["observations"], rollout["actions"]], 1)
             ).requires_grad_(True)  # fmt: skip
    (grad,) = torch.autograd.grad(r(x_hat[:, :OBS], x_hat[:, OBS:]).sum(), x_hat, create_graph=True)
    norm = grad.abs().max(1).values
    gp = torch.where(norm > gp_target, (norm - gp_target) ** 2, torch.zeros_like(norm)).mean()
    l2 = 0.5 * sum((p**2).sum() for p in reward.parameters())
    return contrast, gp, l2, contrast + gp_weight * gp + l2_weight * l2, norm


@pytest.mark.parametrize("clip", [10.0, 0.05])
def test_reward_loss_matches_a_float64_reference_with_its_gradient(clip):
    _, _, _, reward = nets()
    expert, rollout = batch(6, 1, scale=2.0), batch(6, 2, scale=2.0)
    u = torch.rand(6, 1, generator=torch.Generator().manual_seed(3), dtype=f64)
    with torch.no_grad():  # a non-trivial reward: the default init is near zero everywhere
        reward.layers[-1].weight.mul_(30)
    args = tiny_args("--reward-clip", str(clip), "--gp-target", "0.5", "--reward-l2", "0.01")
    ref = reference_reward_loss(reward, expert, rollout, u, clip, 0.5, args.gp_weight, 0.01)
    norm = ref[4]
    if clip == 10.0:  # the hinge is active on some rows and not on others
        assert (norm > 0.5).any() and (norm < 0.5).any(), norm
    terms, diag = rmirl.reward_loss_terms(reward, expert, rollout, args, u)
    for name, expected in zip(
        ("reward_contrast", "reward_gradient_penalty", "reward_l2", "reward_total"), ref
    ):
        torch.testing.assert_close(terms[name], expected, rtol=1e-12, atol=1e-14, msg=name)
    params = list(reward.parameters())
    got = torch.autograd.grad(terms["reward_total"], params)
    expected = torch.autograd.grad(ref[3], params)
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(
        diag["values/reward_grad_inf_norm"], norm.mean(), rtol=1e-12, atol=1e-14
    )


def test_gradient_penalty_hinge_is_zero_below_the_target_and_quadratic_above():
    assert rmirl.hinge_gradient_penalty(
        torch.tensor([0.5, 2.0, 4.0], dtype=f64), 1.0
    ).item() == pytest.approx(10 / 3)
    _, _, _, reward = nets()
    with torch.no_grad():
        reward.layers[-1].weight.mul_(30)
    expert, rollout = batch(8, 1, scale=2.0), batch(8, 2, scale=2.0)
    u = torch.rand(8, 1, generator=torch.Generator().manual_seed(3), dtype=f64)

    def gp(target):
        return rmirl.reward_loss_terms(
            reward, expert, rollout, tiny_args("--gp-target", str(target)), u
        )[0]["reward_gradient_penalty"]

    norm = rmirl.reward_loss_terms(reward, expert, rollout, tiny_args(), u)[1][
        "values/reward_grad_inf_norm"
    ]
    below = gp(1e6)
    assert below.item() == 0.0
    assert all(
        g is None or (g == 0).all()
        for g in torch.autograd.grad(below, list(reward.parameters()), allow_unused=True)
    )
    # with every row above the target the penalty is the mean squared excess:
    # (n - c)^2 quadratic in c
    norms = reference_reward_loss(reward, expert, rollout, u, 10.0, 0.0, 10.0, 0.0)[4].detach()
    c = float(norms.min()) / 2
    for t in (0.0, c):
        torch.testing.assert_close(gp(t), ((norms - t) ** 2).mean(), rtol=1e-12, atol=1e-14)
    assert norm.item() > 0


def test_gradient_penalty_is_at_the_interpolates_of_expert_and_rollout_pairs():
    """u = 1 puts x_hat on the expert pairs, u = 0 on the rollout pairs, row by row."""
    _, _, _, reward = nets()
    with torch.no_grad():
        reward.layers[-1].weight.mul_(30)
    expert, rollout = batch(5, 1, scale=2.0), batch(5, 2, scale=2.0)
    args = tiny_args("--gp-target", "0")
    for u, rows in ((1.0, expert), (0.0, rollout)):
        gp = rmirl.reward_loss_terms(
            reward, expert, rollout, args, torch.full((5, 1), u, dtype=f64)
        )[0]
        o, a = (
            rows["observations"].clone().requires_grad_(),
            rows["actions"].clone().requires_grad_(),
        )
        go, ga = torch.autograd.grad(mlp(reward, o, a, 0).sum(), (o, a))
        expected = torch.cat([go, ga], 1).abs().max(1).values.pow(2).mean()
        torch.testing.assert_close(gp["reward_gradient_penalty"], expected, rtol=1e-12, atol=1e-14)


# -------------------------------------------------------- the critic: soft TD on the learned reward
def test_soft_td_target_hand_computed():
    # y = r + gamma (clip(q') - alpha logp'): 0.5 + 0.9 (2 - 0.1 * -1) = 2.39;
    # q' = 5000 clipped to 1000: 1.0 + 0.9 (1000 - 0.1 * 2)
    reward, q_next = torch.tensor([0.5, 1.0], dtype=f64), torch.tensor([2.0, 5000.0], dtype=f64)
    logp = torch.tensor([-1.0, 2.0], dtype=f64)
    y = rmirl.soft_td_target(reward, q_next, logp, 0.1, 0.9, 1000.0)
    torch.testing.assert_close(
        y, torch.tensor([2.39, 1.0 + 0.9 * 999.8], dtype=f64), rtol=1e-14, atol=0
    )
    y = rmirl.soft_td_target(
        reward, q_next, logp, 0.1, 0.9, 1000.0, torch.tensor([0.0, 1.0], dtype=f64)
    )
    torch.testing.assert_close(
        y, torch.tensor([0.5, 1.0 + 0.9 * 999.8], dtype=f64), rtol=1e-14, atol=0
    )
    q = torch.tensor([[1.0, 2.0], [3.0, 0.0]], dtype=f64)
    assert rmirl.critic_td_loss(q, torch.tensor([0.0, 1.0], dtype=f64)).item() == pytest.approx(
        (1 + 1 + 9 + 1) / 4
    )


def policy_batch(n_data=4, n_rollout=4, seed=1):
    b = {k: torch.cat([v, batch(n_rollout, seed + 1)[k]]) for k, v in batch(n_data, seed).items()}
    b["n_data"] = n_data
    return b


@pytest.mark.parametrize(
    "extra", [[], ["--use-terminals"], ["--q-clip", "0.01", "--reward-clip", "0.02"]]
)
def test_critic_loss_is_soft_td_on_the_learned_reward(extra):
    """Independent float64 TD loss: r_psi(s,a) (clipped) + gamma (min_k Qbar_k(s',a') clipped
    - alpha log pi(a'|s')), a' the same sample, against every online head, unclipped."""
    actor, critic, target, reward = nets()
    with torch.no_grad():
        reward.layers[-1].bias.fill_(0.3)  # a reward clearly away from zero
    args = tiny_args("--gamma", "0.9", *extra)
    b, alpha = policy_batch(), torch.tensor(0.3, dtype=f64)
    torch.manual_seed(5)
    terms, diag = rmirl.critic_loss_terms(critic, target, actor, reward, b, args, alpha)
    torch.manual_seed(5)  # the same a' ~ pi(.|s')
    with torch.no_grad():
        a_next, logp_next = actor.sample(b["next_observations"])
        q_next = torch.minimum(*(mlp(target, b["next_observations"], a_next, k) for k in range(2)))
        v_next = q_next.clamp(-args.q_clip, args.q_clip) - 0.3 * logp_next
        if args.use_terminals:
            v_next = v_next * (1 - b["terminals"])
        r = mlp(reward, b["observations"], b["actions"], 0).clamp(
            -args.reward_clip, args.reward_clip
        )
        y = r + 0.9 * v_next
    q = torch.stack([mlp(critic, b["observations"], b["actions"], k) for k in range(2)])
    expected = ((q - y) ** 2).mean()
    torch.testing.assert_close(terms["critic"], expected, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(diag["values/td_target"], y.mean(), rtol=1e-12, atol=1e-14)
    got = torch.autograd.grad(terms["critic"], list(critic.parameters()))
    for g, e in zip(got, torch.autograd.grad(expected, list(critic.parameters()))):
        torch.testing.assert_close(g, e, rtol=1e-10, atol=1e-12)


def test_no_gradient_into_the_reward_the_target_critic_or_the_actor():
    actor, critic, target, reward = nets()
    terms, _ = rmirl.critic_loss_terms(
        critic, target, actor, reward, policy_batch(), tiny_args(), torch.tensor(0.1)
    )
    terms["critic"].backward()
    for net in (reward, target, actor):
        assert all(p.grad is None for p in net.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in critic.parameters())


def test_a_saturated_critic_still_gets_a_gradient():
    """Issue 9's bug: a clip on the online Q zeroes the gradient of every row beyond it. Here
    every Q is near -1500, beyond the +-1000 clip of the target values."""
    actor, critic, target, reward = nets()
    with torch.no_grad():
        critic.layers[-1].bias.fill_(-1500.0)
    args = tiny_args()
    b = policy_batch()
    terms, _ = rmirl.critic_loss_terms(
        critic, target, actor, reward, b, args, torch.tensor(0.1, dtype=f64)
    )
    grads = torch.autograd.grad(terms["critic"], list(critic.parameters()))
    # d/db_k mean_{k,rows} (Q - y)^2 = 2 mean_rows(Q_k - y) / heads ~ -1500:
    # descent pushes Q back up
    assert (grads[-1] < -1000).all()
    loss_actor, _ = rmirl.policy_loss_terms(
        actor, critic, b["observations"], torch.tensor(0.1, dtype=f64)
    )
    assert all(g.abs().sum() > 0 for g in torch.autograd.grad(loss_actor, list(actor.parameters())))


# ---------------------------------------------------------------- the actor and the temperature
def test_actor_loss_prefers_higher_q_and_uses_the_min_over_heads():
    q, logp = (
        torch.tensor([1.0, 3.0], dtype=f64, requires_grad=True),
        torch.tensor([-1.0, 0.5], dtype=f64),
    )
    loss = rmirl.actor_loss(q, logp, 0.2)
    assert loss.item() == pytest.approx(((0.2 * -1 - 1) + (0.2 * 0.5 - 3)) / 2)
    (grad,) = torch.autograd.grad(loss, q)
    assert (grad < 0).all()  # minimising the loss raises Q
    actor, critic, _, _ = nets()
    obs = batch(5, 1)["observations"]
    torch.manual_seed(0)
    loss, logp = rmirl.policy_loss_terms(actor, critic, obs, 0.2)
    torch.manual_seed(0)
    a, lp = actor.sample(obs)
    q_min = torch.minimum(mlp(critic, obs, a, 0), mlp(critic, obs, a, 1))
    torch.testing.assert_close(loss, (0.2 * lp - q_min).mean(), rtol=1e-12, atol=1e-14)
    assert not logp.requires_grad


def test_actor_loss_differentiates_through_q_into_the_sampled_action():
    """SAC's actor improves by moving its reparameterised action uphill in Q: the gradient must
    reach the actor through Q(s, a(theta)), not only through alpha log pi. With alpha = 0 the
    entropy term carries no gradient, so a detached action leaves the actor with none at all."""
    actor, critic, _, _ = nets()
    obs = batch(16, 1)["observations"]

    def loss_at_fixed_noise():  # -mean min_k Q_k(s, a), a ~ pi(.|s) with the same noise each call
        torch.manual_seed(0)
        return rmirl.policy_loss_terms(actor, critic, obs, 0.0)[0]

    reaches, lowered = descends(loss_at_fixed_noise, list(actor.parameters()))
    assert reaches, "no gradient reaches the actor through Q"
    assert lowered  # the step raised min Q of the same-noise samples


@pytest.mark.parametrize("entropy_vs_target", ["below", "above"])
def test_alpha_loss_drives_the_entropy_toward_its_target(entropy_vs_target):
    """Target entropy -|A|: alpha must grow while the entropy -E[log pi] is below it (more
    exploration) and shrink above it; log pi is a constant of the temperature step."""
    act_dim = 3
    target = -float(act_dim)
    entropy = target - 1.5 if entropy_vs_target == "below" else target + 1.5
    logp = torch.full((7,), -entropy, dtype=f64, requires_grad=True)
    log_alpha = torch.tensor(math.log(0.1), dtype=f64, requires_grad=True)
    loss = rmirl.alpha_loss(log_alpha, logp, target)
    assert loss.item() == pytest.approx(-0.1 * (-entropy + target))
    g_alpha, g_logp = torch.autograd.grad(loss, (log_alpha, logp), allow_unused=True)
    assert g_logp is None  # no gradient into the policy
    if entropy_vs_target == "below":
        assert g_alpha.item() < 0  # descent raises alpha
    else:
        assert g_alpha.item() > 0
    # one Adam step of the script's temperature module moves alpha the same way
    module = rmirl.LogAlpha(0.1).double()
    opt = torch.optim.Adam(module.parameters(), lr=1e-2)
    common.optimizer_step(
        opt, rmirl.alpha_loss(module.value, logp.detach(), target), [module.value], 1000.0
    )
    moved = module.value.exp().item() - 0.1
    assert moved < 0 if entropy_vs_target == "above" else moved > 0


# ----------------------------------------------------------- the adversarial model step (eq. 14-15)
def test_model_advantage_includes_the_reward_and_the_baseline_q():
    r, v, q = (torch.tensor(x, dtype=f64) for x in ([1.0, -2.0], [10.0, 4.0], [3.0, 0.5]))
    torch.testing.assert_close(
        rmirl.model_advantage(r, v, q, 0.9), torch.tensor([1 + 9 - 3, -2 + 3.6 - 0.5], dtype=f64)
    )


def test_normalised_advantage_is_standardised_and_clipped():
    adv = torch.cat([torch.zeros(99), torch.tensor([1000.0])])
    out = rmirl.normalise_advantage(adv, clip=3.0)
    assert out.max().item() == 3.0 and out.min().item() > -3.0
    out = rmirl.normalise_advantage(torch.randn(1000) * 50 + 7, clip=100.0)
    assert abs(out.mean().item()) < 1e-5 and abs(out.std().item() - 1) < 1e-4


def tiny_dynamics(seed=3):
    torch.manual_seed(seed)
    model = common.DynamicsEnsemble(OBS, ACT, members=3, elites=2).double()
    model.elites.copy_(torch.tensor([2, 0]))  # member 1 is not an elite
    return model


def gaussian_log_density(x, mean, logvar):
    return (-0.5 * ((x - mean) ** 2 / logvar.exp() + logvar + math.log(2 * math.pi))).sum(-1)


@pytest.mark.parametrize(
    "extra", [[], ["--use-terminals"], ["--no-adv-dim-scale", "--q-clip", "0.05"]]
)
def test_adversarial_loss_matches_an_independent_float64_computation(extra):
    """(adv_weight / (obs_dim + 1)) mean(A_hat log M(s'|s,a)) with A = r(s,a) + gamma (clip
    min Q(s',a') - alpha log pi(a'|s')) - min Q(s,a) on the ONLINE critic, + the NLL
    averaged over the elites."""
    actor, critic, _, reward = nets()
    with torch.no_grad():
        reward.layers[-1].bias.fill_(0.3)
    model = tiny_dynamics()
    args = tiny_args("--gamma", "0.9", "--adv-clip", "1.5", *extra)
    obs, data, alpha = batch(8, 1)["observations"], batch(8, 2), torch.tensor(0.2, dtype=f64)
    terminal_fn = (lambda o: o[:, 0] > 0.5) if args.use_terminals else None  # noqa: E731
    torch.manual_seed(7)
    terms, next_obs = rmirl.adversarial_loss_terms(
        model, actor, critic, reward, obs, data, args, alpha, terminal_fn
    )
    # replay the same draws: a ~ pi(s), the elite per row, the Gaussian noise, a' ~ pi(s')
    torch.manual_seed(7)
    with torch.no_grad():
        a = actor.sample(obs)[0]
    # all three members, independently of the script's elite-only forward
    mean, logvar = model(obs, a)
    with torch.no_grad():
        member = torch.randint(0, 2, (8,))
        elite = model.elites[member]
        z = (
            mean[elite, torch.arange(8)]
            + torch.randn(8, OBS, dtype=f64) * (0.5 * logvar[elite, torch.arange(8)]).exp()
        )
        s_next = obs + model.delta_mean + model.delta_std * z
        a_next, logp_next = actor.sample(s_next)
        q_min = lambda o, act: torch.minimum(  # noqa: E731
            mlp(critic, o, act, 0), mlp(critic, o, act, 1)
        )
        v_next = q_min(s_next, a_next).clamp(-args.q_clip, args.q_clip) - 0.2 * logp_next
        if args.use_terminals:
            v_next = torch.where(s_next[:, 0] > 0.5, torch.zeros_like(v_next), v_next)
        adv = mlp(reward, obs, a, 0).clamp(-10, 10) + 0.9 * v_next - q_min(obs, a)
        adv = ((adv - adv.mean()) / (adv.std() + 1e-6)).clamp(-1.5, 1.5)
    torch.testing.assert_close(next_obs, s_next, rtol=1e-12, atol=1e-14)
    log_m = torch.logsumexp(
        torch.stack([gaussian_log_density(z, mean[k], logvar[k]) for k in (2, 0)]), 0
    ) - math.log(2)
    scale = 0.05 / (1 if "--no-adv-dim-scale" in extra else OBS + 1)
    expected_adv = scale * (adv * log_m).mean()
    m_data, lv_data = model(data["observations"], data["actions"])
    y = (data["next_observations"] - data["observations"] - model.delta_mean) / model.delta_std
    per_member = ((m_data - y) ** 2 * torch.exp(-lv_data) + lv_data).mean((1, 2))
    bounds = model.max_logvar.sum() - model.min_logvar.sum()
    expected_nll = (per_member[2] + per_member[0]) / 2 + common.LOGVAR_BOUND_WEIGHT * bounds
    torch.testing.assert_close(terms["adversarial"], expected_adv, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(terms["model_nll"], expected_nll, rtol=1e-12, atol=1e-14)
    # the release's weight decay, a loss term on every layer's weights: 2.5e-5, 5e-5, 7.5e-5, 7.5e-5
    decays = zip(model.layers, (2.5e-5, 5e-5, 7.5e-5, 7.5e-5))
    torch.testing.assert_close(
        terms["model_decay"], sum(c * (layer.weight**2).sum() / 2 for layer, c in decays)
    )
    params = list(model.parameters())
    got = torch.autograd.grad(terms["adversarial"] + terms["model_nll"], params, allow_unused=True)
    expected = torch.autograd.grad(expected_adv + expected_nll, params, allow_unused=True)
    for g, e in zip(got, expected):
        g = torch.zeros_like(e) if g is None else g
        torch.testing.assert_close(g, e, rtol=1e-9, atol=1e-12)
    first_layer = got[[p is model.layers[0].weight for p in params].index(True)]
    # the non-elite member 1 gets no gradient
    assert (first_layer[1] == 0).all() and (first_layer[0] != 0).any()


def test_adversarial_term_pushes_the_model_toward_low_advantage_transitions():
    """Minimising (1/lambda) E[A_hat log M] lowers log M where A > 0 and raises it where A < 0."""
    log_m = torch.zeros(4, dtype=f64, requires_grad=True)
    advantage = torch.tensor([2.0, -1.0, 0.5, -1.5], dtype=f64)
    (grad,) = torch.autograd.grad(rmirl.reinforce_surrogate(log_m, advantage), log_m)
    torch.testing.assert_close(grad, advantage / 4)
    # the advantage is a constant of the model step, even when handed in with a graph
    source = torch.tensor(1.0, dtype=f64, requires_grad=True)
    grads = torch.autograd.grad(
        rmirl.reinforce_surrogate(log_m, advantage * source), (log_m, source), allow_unused=True
    )
    assert grads[1] is None


# REINFORCE with baseline through the ensemble's own log-likelihood: for s' ~ N(mu, sigma) and
# a quadratic f, the estimate of grad E[r + gamma f(s') - b] must match the analytic gradient of
# gamma E[f(s')]; the reward r(s,a) and the baseline Q(s,a) do not depend on s' and so only
# change the variance (tests/test_irmirl.py does the same for irmirl's surrogate).
A = torch.tensor([[1.0, 0.3, 0.0], [0.3, -0.5, 0.2], [0.0, 0.2, 2.0]], dtype=f64)
C = torch.tensor([0.2, -0.4, 1.0], dtype=f64)
MU, SIGMA, GAMMA, N = [0.5, -1.0, 0.3], [0.8, 1.2, 0.5], 0.99, 400_000


def quadratic(x):
    return ((x @ A) * x).sum(-1) + x @ C


def reinforce_gradient(reward, baseline, seed=0):
    mu = torch.tensor(MU, dtype=f64, requires_grad=True)
    sigma = torch.tensor(SIGMA, dtype=f64, requires_grad=True)
    s_next = (
        mu + sigma * torch.randn(N, 3, generator=torch.Generator().manual_seed(seed), dtype=f64)
    ).detach()
    log_m = common.elite_log_likelihood(
        mu.expand(1, N, 3), (2 * sigma.log()).expand(1, N, 3), s_next, torch.tensor([0])
    )
    advantage = rmirl.model_advantage(reward, quadratic(s_next), baseline, GAMMA)
    grad = torch.autograd.grad(rmirl.reinforce_surrogate(log_m, advantage), (mu, sigma))
    score = torch.cat(
        [(s_next - mu) / sigma**2, (s_next - mu) ** 2 / sigma**3 - 1 / sigma], 1
    ).detach()
    return torch.cat(grad), (advantage[:, None] * score).std(0) / math.sqrt(N)


def analytic_gradient():
    # E[x^T A x + c^T x] = mu^T A mu + sum_i A_ii sigma_i^2 + c^T mu
    mu, sigma = torch.tensor(MU, dtype=f64), torch.tensor(SIGMA, dtype=f64)
    return GAMMA * torch.cat([(A + A.T) @ mu + C, 2 * torch.diagonal(A) * sigma])


@pytest.mark.parametrize("reward,baseline", [(0.0, 0.0), (2.0, 4.0), ("per-row", "per-row")])
def test_reinforce_with_reward_and_baseline_matches_the_analytic_gradient(reward, baseline):
    if reward == "per-row":  # r(s,a) and Q(s,a) vary across rows, not with s'
        reward = torch.linspace(-5, 5, N, dtype=f64).flip(0)
        baseline = torch.linspace(-3, 9, N, dtype=f64)
    estimate, standard_error = reinforce_gradient(reward, baseline)
    error = (estimate - analytic_gradient()).abs()
    # stated tolerance: 0.06 absolute on gradient entries of size 0.3-3, and
    # within 5 standard errors
    assert (error < 0.06).all(), (estimate, analytic_gradient())
    assert (error < 5 * standard_error).all(), (error, standard_error)


def test_the_reward_in_the_advantage_changes_the_variance_not_the_expectation():
    with_r, se_r = reinforce_gradient(torch.tensor(20.0, dtype=f64), 0.0)
    without_r, se_0 = reinforce_gradient(0.0, 0.0)
    assert ((with_r - without_r).abs() < 5 * torch.sqrt(se_r**2 + se_0**2)).all()
    assert (se_r > 2 * se_0).all()


# ---------------------------------------------------------------- networks and helpers
def test_reward_network_is_one_critic_head_clipped():
    _, _, _, reward = nets()
    with torch.no_grad():
        reward.layers[-1].bias.fill_(50.0)
    obs, act = batch(4, 1)["observations"], batch(4, 1)["actions"]
    r = rmirl.learned_reward(reward, obs, act, 10.0)
    assert r.shape == (4,) and (r == 10.0).all()
    with torch.no_grad():
        reward.layers[-1].bias.fill_(0.0)
    torch.testing.assert_close(
        rmirl.learned_reward(reward, obs, act, 10.0), mlp(reward, obs, act, 0)
    )


def test_critic_last_layer_is_zero_initialised_by_default():
    assert tiny_args().zero_init_critic and not tiny_args("--default-init-critic").zero_init_critic
    assert (
        rmirl.Critic(3, 2, zero_init_last=True)(torch.randn(4, 3), torch.randn(4, 2)) == 0
    ).all()


@given(seed=st.integers(0, 1000))
@settings(max_examples=10)
def test_start_states_follow_the_expert_ratio(seed):
    torch.manual_seed(seed)
    expert, other = torch.full((10, 2), 1.0), torch.full((30, 2), -1.0)
    for ratio in (0.0, 0.5, 1.0):
        frac = (
            (common.mixed_start_states(expert, other, 20_000, ratio)[:, 0] > 0)
            .double()
            .mean()
            .item()
        )
        assert frac == pytest.approx(ratio, abs=0.015)


# ---------------------------------------------------------------- golden float64 values
def golden_values():
    """Every loss term of rmirl.py on a tiny fixed float64 batch."""
    values = {}
    actor, critic, target, reward = nets(0)
    expert, rollout = batch(6, 1, scale=2.0), batch(6, 2, scale=2.0)
    torch.manual_seed(1)
    terms, diag = rmirl.reward_loss_terms(reward, expert, rollout, tiny_args("--gp-target", "0.01"))
    values.update({f"reward/{k}": v.item() for k, v in {**terms, **diag}.items()})
    alpha = torch.tensor(0.1, dtype=f64)
    for name, extra in (("paper", []), ("terminals", ["--use-terminals"])):
        torch.manual_seed(2)
        terms, diag = rmirl.critic_loss_terms(
            critic, target, actor, reward, policy_batch(), tiny_args(*extra), alpha
        )
        values.update({f"critic_{name}/{k}": v.item() for k, v in {**terms, **diag}.items()})
    torch.manual_seed(3)
    loss, logp = rmirl.policy_loss_terms(actor, critic, expert["observations"], alpha)
    values.update(
        {
            "actor/loss": loss.item(),
            "alpha/loss": rmirl.alpha_loss(torch.log(alpha), logp, -2.0).item(),
        }
    )
    for name, extra in (("release", []), ("no_dim_scaling", ["--no-adv-dim-scale"])):
        torch.manual_seed(4)
        terms, next_obs = rmirl.adversarial_loss_terms(
            tiny_dynamics(),
            actor,
            critic,
            reward,
            rollout["observations"],
            expert,
            tiny_args(*extra),
            alpha,
        )
        values.update({f"model_{name}/{k}": v.item() for k, v in terms.items()})
        values[f"model_{name}/next_obs_sum"] = next_obs.sum().item()
    return values


def test_golden_values():
    values = golden_values()
    if os.environ.get("REGENERATE_GOLDEN"):
        os.makedirs(os.path.dirname(GOLDEN), exist_ok=True)
        with open(GOLDEN, "w") as f:
            json.dump(
                {
                    "regenerate": "REGENERATE_GOLDEN=1 pytest tests/test_rmirl.py -k golden",
                    "torch": torch.__version__,
                    "values": values,
                },
                f,
                indent=1,
                sort_keys=True,
            )
    with open(GOLDEN) as f:
        golden = json.load(f)["values"]
    assert set(values) == set(golden)
    for k, v in golden.items():
        assert values[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    assert golden["reward/reward_gradient_penalty"] > 0 and golden["model_release/adversarial"] != 0


# ---------------------------------------------------------------- script-specific runs
# (smoke, determinism, resume, bad shared flags, benchmark: tests/test_scripts.py, for every script)
TINY_FLAGS = [
    "--batch-size", "32", "--reward-batch-size", "16", "--reward-every", "5",
    "--rollout-batch-size", "64", "--rollout-length", "3", "--rollout-every", "10",
    "--rollout-buffer-size", "2000", "--adv-every", "20", "--adv-steps", "3",
    "--adv-batch-size", "32", "--adv-rollout-length", "2", "--dynamics-max-epochs", "2",
    "--dynamics-epoch-steps", "0",
]  # fmt: skip
METRICS = (
    "losses/critic", "losses/actor", "losses/alpha", "losses/reward_contrast",
    "losses/reward_gradient_penalty", "losses/reward_l2", "losses/reward_total",
    "losses/adversarial", "losses/model_nll", "values/q_data", "values/q_rollout",
    "values/td_target", "values/reward_expert", "values/reward_rollout",
    "values/reward_grad_inf_norm", "charts/entropy", "charts/alpha", "rollout/mean_length",
    "rollout/adv_restart_rate", "diagnostics/reward_correlation",
)  # fmt: skip


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")  # pretrained dynamics shared by the runs below


def smoke_args(files, out, cache, *extra):
    return rmirl.parse_args(argv("rmirl", files, out, cache, *extra))


def run_dir(out):
    (name,) = os.listdir(out)
    return os.path.join(out, name)


def test_loads_the_dynamics_model_irmirl_pretrained(hopper_files, tmp_path, monkeypatch, capsys):
    """Same data and dynamics flags -> the same cached model file as irmirl.py's (issue 10)."""
    cache_dir = tmp_path / "cache"  # empty: irmirl pretrains, rmirl must load
    flags = ("--total-steps", "5", "--dynamics-max-epochs", "2")
    irmirl.main(irmirl.parse_args(argv("irmirl", hopper_files, tmp_path / "i", cache_dir, *flags)))
    saved = capsys.readouterr().out.split("saved to ")[1].split(" ")[0]

    def no_training(*a, **k):
        raise AssertionError("rmirl retrained a dynamics model irmirl had cached")

    monkeypatch.setattr(common, "train_dynamics", no_training)
    metrics = rmirl.main(smoke_args(hopper_files, tmp_path / "r", cache_dir))
    assert f"loaded {saved}" in capsys.readouterr().out
    for key in METRICS:
        assert np.isfinite(metrics[key]), key


def test_a_fresh_cache_gives_the_same_dynamics_model_whichever_script_pretrains_it(
    hopper_files, tmp_path, capsys
):
    """The cached model is keyed by data, seed and dynamics flags only, so its weights must be a
    function of those alone: irmirl.py and rmirl.py, each on an empty cache, pretrain the same
    model bit for bit (they build different networks before it, so the global RNG differs)."""
    flags = ("--total-steps", "5", "--dynamics-max-epochs", "2")
    irmirl.main(
        irmirl.parse_args(argv("irmirl", hopper_files, tmp_path / "i", tmp_path / "ci", *flags))
    )
    rmirl.main(smoke_args(hopper_files, tmp_path / "r", tmp_path / "cr", *flags))
    saved = [p for p in capsys.readouterr().out.split() if p.endswith(".pt")]
    assert len(saved) == 2 and os.path.basename(saved[0]) == os.path.basename(saved[1])
    by_irmirl, by_rmirl = (torch.load(p, weights_only=True)["state_dict"] for p in saved)
    assert by_irmirl.keys() == by_rmirl.keys()
    for key in by_irmirl:
        assert torch.equal(by_irmirl[key], by_rmirl[key]), key


NO_ADVERSARIAL = {"losses/adversarial", "losses/model_nll", "rollout/adv_restart_rate"}
SMOKE_BRANCHES = [  # (name, flags, metrics the branch does not have)
    ("terminal masks (release)", ["--use-terminals"], set()),
    ("single Q, no gradient penalty", ["--num-q", "1", "--gp-weight", "0"], set()),
    ("rollouts only in the policy batch", ["--data-ratio", "0", "--expert-ratio", "1"],
     {"values/q_data"}),
    ("offline data only in the policy batch", ["--data-ratio", "1", "--expert-ratio", "0"],
     {"values/q_rollout"}),
    ("release options off",
     ["--default-init-critic", "--no-adv-dim-scale", "--policy-data-with-expert",
      "--no-dynamics-expert-data", "--adv-steps", "0"], NO_ADVERSARIAL),
]  # fmt: skip


@pytest.mark.parametrize(
    "name,extra,skip", SMOKE_BRANCHES, ids=[name for name, _, _ in SMOKE_BRANCHES]
)
def test_smoke_non_default_branches(hopper_files, tmp_path, cache_dir, name, extra, skip):
    metrics = rmirl.main(
        smoke_args(hopper_files, tmp_path, cache_dir, "--total-steps", "20", *extra)
    )
    for key in set(METRICS) - skip:
        assert np.isfinite(metrics[key]), (name, key)
    assert not skip & set(metrics)
    ckpt = torch.load(os.path.join(run_dir(tmp_path), "checkpoint.pt"), weights_only=False)
    assert ckpt["critic"]["layers.0.weight"].shape[0] == (1 if "--num-q" in extra else 2)
    assert ckpt["reward"]["layers.0.weight"].shape[0] == 1


def test_batches_come_from_the_right_rows(hopper_files, tmp_path, monkeypatch):
    """The policy batch: --data-ratio rows from D^S (D^ES with --policy-data-with-expert), the rest
    from the rollout buffer; the reward step: expert pairs against rollout-buffer pairs."""
    for extra, sources in (
        ([], ("subopt",)),
        (["--policy-data-with-expert"], ("subopt", "expert")),
    ):
        args = smoke_args(hopper_files, tmp_path, tmp_path / "cache", *extra)
        run = rmirl.setup(args)
        marker = {k: torch.full_like(v[:50], 77.0) for k, v in run.rollout_buffer.data.items()}
        run.rollout_buffer.add(marker)
        b = rmirl.sample_batches(run, args)
        assert b["n_data"] == 16 and (b["observations"][16:] == 77).all()
        allowed = torch.cat([getattr(run, s)["observations"] for s in sources])
        rows = (b["observations"][:16, None] == allowed[None]).all(-1)
        assert rows.any(1).all()
        if sources == ("subopt",):
            assert (
                not (b["observations"][:16, None] == run.expert["observations"][None]).all(-1).any()
            )
        seen, original = {}, rmirl.reward_loss_terms
        spy = lambda n, e, r, a, _seen=seen, _f=original: (  # noqa: E731
            _seen.update(e=e, r=r) or _f(n, e, r, a)
        )
        monkeypatch.setattr(rmirl, "reward_loss_terms", spy)
        rmirl.reward_phase(run, args)
        monkeypatch.undo()
        assert (seen["r"]["observations"] == 77).all() and seen["e"]["observations"].shape[0] == 16
        assert (
            (seen["e"]["observations"][:, None] == run.expert["observations"][None])
            .all(-1)
            .any(1)
            .all()
        )
    assert run.target_entropy == -3.0  # -|A| for hopper


def test_one_train_step_moves_the_target_critic_by_tau_toward_the_updated_critic(
    hopper_files, tmp_path
):
    args = smoke_args(
        hopper_files, tmp_path, tmp_path / "cache", "--tau", "0.25", "--default-init-critic"
    )
    run = rmirl.setup(args)
    before = [p.detach().clone() for p in run.critic_target.parameters()]
    rmirl.train_step(run, args, 1, common.RunningMeans(0))
    for old, new, online in zip(before, run.critic_target.parameters(), run.critic.parameters()):
        assert not torch.equal(online, old)  # the critic stepped first
        torch.testing.assert_close(new, old + 0.25 * (online - old), rtol=1e-6, atol=1e-7)


def test_the_actor_step_reads_the_online_critic_just_updated(hopper_files, tmp_path, monkeypatch):
    """SAC's policy step follows the critic this step just updated (the release's order), not
    the slow Polyak target: the critic the actor step reads must hold the parameters run.critic
    has after its update, and they must differ from the ones before the step."""
    args = smoke_args(hopper_files, tmp_path, tmp_path / "cache", "--default-init-critic")
    run = rmirl.setup(args)
    before = [p.detach().clone() for p in run.critic.parameters()]
    critic, params = critic_read_by_the_actor_step(
        rmirl, run, args, monkeypatch, common.RunningMeans(0)
    )
    seen = {"critic": critic, "params": params}
    assert seen["critic"] is run.critic, "the actor step read another critic than run.critic"
    assert all(torch.equal(s, p) for s, p in zip(seen["params"], run.critic.parameters()))
    # after the critic's update
    assert all(not torch.equal(s, b) for s, b in zip(seen["params"], before))


def test_the_adversarial_phase_reads_the_online_critic(hopper_files, tmp_path, monkeypatch):
    """Eq. 14-15: the model is trained against the policy's current value, the online critic
    (the release's); the target critic lags it by the Polyak average."""
    args = smoke_args(hopper_files, tmp_path, tmp_path / "cache")
    run = rmirl.setup(args)
    for s in spy_adversarial_phase(rmirl, run, args, monkeypatch, torch.tensor(0.1)):
        assert s["critic"] is run.critic, (
            "the adversarial phase read another critic than run.critic"
        )


def test_the_model_step_descends_reinforce_plus_nll_plus_weight_decay(
    hopper_files, tmp_path, monkeypatch
):
    """Eq. 14: each model step minimises the adversarial REINFORCE term + the supervised NLL on
    D^ES + the release's weight decay, each with weight one (the 1/lambda is inside the first),
    on the dynamics parameters. Without the NLL the model drifts from the data; without the
    adversarial term RMIRL is plain MBPO."""
    args = smoke_args(hopper_files, tmp_path, tmp_path / "cache")
    run = rmirl.setup(args)
    for s in spy_adversarial_phase(rmirl, run, args, monkeypatch, torch.tensor(0.1)):
        assert s["params"] is run.dynamics_params
        for name, grad in s["d_loss"].items():
            assert grad is not None and grad.item() == 1.0, (
                f"d model loss / d {name} = {grad}, not 1"
            )


def test_rollouts_sample_the_stochastic_policy_not_its_mean(hopper_files, tmp_path):
    """The rollout buffer holds samples of pi(.|s) (the release's, and what the reward and the
    critic are trained on), not the deterministic tanh(mean): the pre-tanh noise
    (atanh(a) - mean(s)) / std(s) of the stored actions is standard normal."""
    args = smoke_args(hopper_files, tmp_path, tmp_path / "cache")
    run = rmirl.setup(args)
    rmirl.refresh_rollouts(run, args)
    n = run.rollout_buffer.size
    obs, act = run.rollout_buffer.data["observations"][:n], run.rollout_buffer.data["actions"][:n]
    noise = pre_tanh_noise(run.actor, obs, act)
    assert noise.numel() > 300
    assert 0.8 < noise.std().item() < 1.2 and abs(noise.mean().item()) < 0.2, (
        noise.mean(),
        noise.std(),
    )


def test_adversarial_rollout_restarts_rows_at_the_obs_limit_and_the_batch_every_horizon(
    hopper_files, tmp_path, monkeypatch
):
    """Appendix C: a row whose next state leaves |obs| <= 30 restarts from a fresh start state,
    the others roll on; the release: the whole batch restarts every --adv-rollout-length steps."""
    extra = ("--adv-steps", "5", "--adv-rollout-length", "3", "--adv-batch-size", "8")
    args = smoke_args(hopper_files, tmp_path, tmp_path / "cache", *extra)
    run = rmirl.setup(args)
    seen = []

    def fake_step(model, actor, critic, reward, obs, data, args, alpha, terminal_fn):
        seen.append(obs.clone())
        next_obs = obs + 0.5
        next_obs[0, 0] = 31.0  # row 0 leaves the limit
        zero = sum(p.sum() for p in run.dynamics_params) * 0
        return {"adversarial": zero, "model_nll": zero, "model_decay": zero}, next_obs

    monkeypatch.setattr(rmirl, "adversarial_loss_terms", fake_step)
    rmirl.adversarial_phase(run, args, torch.tensor(0.1))
    starts = torch.cat([run.expert["observations"], run.subopt["observations"]])

    def fresh(rows):
        return (rows[:, None] == starts[None]).all(-1).any(1)

    assert len(seen) == 5 and fresh(seen[0]).all()
    for k in (1, 2, 4):  # within a rollout: row 0 restarted, the others one model step on
        assert fresh(seen[k][:1]).all()
        torch.testing.assert_close(seen[k][1:], seen[k - 1][1:] + 0.5)
    assert fresh(seen[3]).all()  # after 3 steps: a whole fresh batch


def test_benchmark_runs_the_training_steps_of_main(hopper_files, tmp_path, cache_dir, monkeypatch):
    calls = []
    for phase in ("train_step", "refresh_rollouts", "adversarial_phase", "reward_phase"):
        original = getattr(rmirl, phase)
        monkeypatch.setattr(
            rmirl, phase, lambda *a, _f=original, _n=phase, **k: calls.append(_n) or _f(*a, **k)
        )
    rmirl.main(smoke_args(hopper_files, tmp_path / "b", cache_dir, "--benchmark", "40"))
    # 50 warm-up + 40 timed steps, then each periodic phase once alone
    assert calls.count("train_step") == 90
    assert calls.count("refresh_rollouts") == 5 + 4 + 1  # every 10 steps
    assert calls.count("adversarial_phase") == 2 + 2 + 1  # every 20 steps
    assert calls.count("reward_phase") == 10 + 8 + 1  # every 5 steps


def test_non_finite_loss_stops_with_its_name(hopper_files, tmp_path, cache_dir, monkeypatch):
    # a NaN constant: the logged term is non-finite while the gradients stay finite
    monkeypatch.setattr(rmirl, "critic_td_loss", lambda q, y: (q - y).pow(2).mean() + float("nan"))
    with pytest.raises(common.UserError, match="loss losses/critic became non-finite at step 20"):
        rmirl.main(smoke_args(hopper_files, tmp_path, cache_dir, "--checkpoint-every", "10"))
    assert (
        torch.load(os.path.join(run_dir(tmp_path), "checkpoint.pt"), weights_only=False)["step"]
        == 10
    )


# ---------------------------------------------------------------- bad input
BAD_FLAGS = [
    (["--expert-ratio", "1.5"], "--expert-ratio must be in [0, 1], got 1.5"),
    (["--data-ratio", "-0.1"], "--data-ratio must be in [0, 1], got -0.1"),
    (["--alpha", "0"], "--alpha must be in (0, inf], got 0.0"),
    (["--gp-weight", "-1"], "--gp-weight must be in [0, inf], got -1.0"),
    (["--reward-every", "0"], "--reward-every must be in (0, inf], got 0"),
    (["--num-elites", "8"], "--num-elites must be at most --num-members (7), got 8"),
    (["--rollout-length", "0"], "--rollout-length must be in (0, inf], got 0"),
    (["--gamma", "0"], "--gamma must be in (0, 1], got 0.0"),
    (["--num-q", "3"], "invalid choice: 3"),
]


@pytest.mark.parametrize("flags,message", BAD_FLAGS, ids=[" ".join(f) for f, _ in BAD_FLAGS])
def test_bad_flags_are_clear_one_line_errors(flags, message, capsys):
    with pytest.raises(SystemExit) as e:
        rmirl.parse_args(["--env", "hopper", *flags])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err


def test_the_adversarial_step_feeds_the_model_policy_samples_not_the_mean(
    hopper_files, tmp_path, monkeypatch
):
    """Eq. 14-15: the actions the adversarial step feeds the model at its rollout states are samples
    of pi(.|s), not tanh(mean): their pre-tanh noise is standard normal."""
    args = smoke_args(hopper_files, tmp_path, tmp_path / "cache")
    run = rmirl.setup(args)
    obs = rmirl.start_states(run, args, 512)
    data = common.sample_batch(run.model_data, 64, run.generator)
    seen, forward = [], run.dynamics.forward
    monkeypatch.setattr(
        run.dynamics, "forward", lambda o, a, *m: seen.append(a[:512].detach()) or forward(o, a, *m)
    )
    rmirl.adversarial_loss_terms(
        run.dynamics, run.actor, run.critic, run.reward, obs, data, args, torch.tensor(0.1)
    )
    noise = pre_tanh_noise(run.actor, obs, seen[0])
    assert 0.8 < noise.std().item() < 1.2 and abs(noise.mean().item()) < 0.2, (
        noise.mean(),
        noise.std(),
    )
