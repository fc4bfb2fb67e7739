"""irmirl.py: the loss math of eq. 11-16, golden values, networks, and in-process smoke runs.

Golden values (tests/golden/irmirl.json) are regenerated, after a deliberate change
of the math, with:

    REGENERATE_GOLDEN=1 pytest tests/test_irmirl.py -k golden
"""

import json
import math
import os

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from conftest import critic_read_by_the_actor_step, pre_tanh_noise, spy_adversarial_phase
from hypothesis import given, settings
from hypothesis import strategies as st
from test_scripts import argv, assert_same_state, only_run_dir, run

import common
import irmirl

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GOLDEN = os.path.join(ROOT, "tests", "golden", "irmirl.json")
f64 = torch.float64


# ---------------------------------------------------------------- TD regulariser (eq. 11)
@given(
    v=st.lists(st.floats(-100, 100), min_size=1, max_size=8),
    data=st.data(),
    gamma=st.floats(0.5, 0.999),
    beta=st.floats(0.01, 10),
)
@settings(max_examples=50)
def test_td_regulariser_is_zero_iff_q_equals_gamma_v(v, data, gamma, beta):
    v = torch.tensor(v, dtype=f64)
    offsets = data.draw(
        st.lists(st.sampled_from([0.0, 0.0, 0.001, -0.5, 3.0]), min_size=len(v), max_size=len(v))
    )
    q = (gamma * v + torch.tensor(offsets, dtype=f64))[None]
    loss = irmirl.td_regulariser(q, v, gamma, beta).item()
    if all(o == 0 for o in offsets):
        assert loss == 0.0
    else:
        assert loss > 0.0


@given(seed=st.integers(0, 1000), b1=st.floats(0, 5), b2=st.floats(0, 5))
@settings(max_examples=30)
def test_td_regulariser_is_linear_in_beta(seed, b1, b2):
    g = torch.Generator().manual_seed(seed)
    q, v = torch.randn(2, 7, generator=g, dtype=f64), torch.randn(7, generator=g, dtype=f64)
    td = lambda beta: irmirl.td_regulariser(q, v, 0.99, beta)  # noqa: E731
    torch.testing.assert_close(td(b1 + b2), td(b1) + td(b2), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(td(3 * b1), 3 * td(b1), rtol=1e-12, atol=1e-12)
    assert td(0.0).item() == 0.0


def test_td_regulariser_hand_computed():
    # head 0 residuals 1 - 0.9*0.5 = 0.55 and 2 - 0.9 = 1.1 -> mean square 0.75625
    # head 1 residuals -0.45 and -0.9 -> 0.50625; mean over heads 0.63125; times beta 0.5
    q = torch.tensor([[1.0, 2.0], [0.0, 0.0]], dtype=f64)
    v = torch.tensor([0.5, 1.0], dtype=f64)
    assert irmirl.td_regulariser(q, v, 0.9, 0.5).item() == pytest.approx(0.315625, rel=1e-14)


def tiny_setup(seed=0, obs_dim=3, act_dim=2, n=6, heads=2):
    torch.manual_seed(seed)
    actor = irmirl.Actor(obs_dim, act_dim).double()
    critic = irmirl.Critic(obs_dim, act_dim, heads).double()
    target = irmirl.Critic(obs_dim, act_dim, heads).double()

    def batch():
        return {
            "observations": torch.randn(n, obs_dim, dtype=f64),
            "actions": torch.rand(n, act_dim, dtype=f64) * 2 - 1,
            "next_observations": torch.randn(n, obs_dim, dtype=f64),
            "terminals": (torch.rand(n) < 0.3).double(),
        }

    return actor, critic, target, batch(), batch(), batch


def tiny_args(*extra):
    return irmirl.parse_args(["--env", "hopper", *extra])


def test_without_td_weight_the_critic_loss_is_the_implicit_bc_contrast():
    actor, critic, target, expert, rollout, _ = tiny_setup()
    args = tiny_args("--td-weight", "0", "--gp-weight", "0")
    terms, _ = irmirl.critic_loss_terms(critic, target, actor, expert, rollout, args)
    q_e = critic(expert["observations"], expert["actions"])
    q_l = critic(rollout["observations"], rollout["actions"])
    contrast = -(q_e.mean() - q_l.mean())
    torch.testing.assert_close(terms["critic_total"], contrast, rtol=1e-14, atol=0)
    assert terms["td"].item() == 0.0
    grads = torch.autograd.grad(terms["critic_total"], list(critic.parameters()))
    expected = torch.autograd.grad(contrast, list(critic.parameters()))
    for g, e in zip(grads, expected):
        torch.testing.assert_close(g, e, rtol=1e-12, atol=1e-14)


def test_td_term_uses_a_dmix_batch_and_no_gradient_through_v():
    actor, critic, target, expert, rollout, _ = tiny_setup()
    args = tiny_args("--gp-weight", "0")
    terms, _ = irmirl.critic_loss_terms(critic, target, actor, expert, rollout, args)
    # the gradient reaches the online critic only; the target and the actor are constants here
    terms["critic_total"].backward()
    assert all(p.grad is None for p in list(target.parameters()) + list(actor.parameters()))
    assert all(p.grad is not None for p in critic.parameters())


class FixedActor(nn.Module):
    """A deterministic stand-in for the policy: the action a(s) and log pi(a(s)|s) are fixed
    functions of s, so an independent computation can reproduce exactly what a loss saw."""

    def __init__(self, act_dim=2):
        super().__init__()
        self.act_dim = act_dim

    def sample(self, obs):
        return torch.tanh(0.7 * obs[..., : self.act_dim] + 0.1), -0.3 * obs.pow(2).sum(-1) + 0.2


def rows_of(*batches):
    return {k: torch.cat([b[k] for b in batches]) for k in batches[0]}


def test_td_term_is_beta_times_the_squared_implicit_reward_on_dmix_with_the_target_critic():
    """Eq. 11/13: beta E_{D^mix}[(Q(s,a) - gamma V(s'))^2], V(s') = min_h Q_targ(s',a') -
    alpha log pi(a'|s'), on the expert AND rollout rows of the batch, V from the target
    critic (not the online one)."""
    _, critic, target, expert, rollout, _ = tiny_setup()
    actor = FixedActor()
    args = tiny_args("--gp-weight", "0", "--td-weight", "0.7", "--gamma", "0.9", "--alpha", "0.3")
    terms, _ = irmirl.critic_loss_terms(critic, target, actor, expert, rollout, args)
    dmix = rows_of(expert, rollout)
    with torch.no_grad():
        next_act, next_logp = actor.sample(dmix["next_observations"])
        q_targ = target(dmix["next_observations"], next_act)
        v_next = torch.minimum(q_targ[0], q_targ[1]) - 0.3 * next_logp
        residual = critic(dmix["observations"], dmix["actions"]) - 0.9 * v_next
    torch.testing.assert_close(terms["td"], 0.7 * residual.pow(2).mean(), rtol=1e-12, atol=0)


def test_a_saturated_critic_still_gets_gradients():
    """Only target values are clipped: a critic far beyond --q-clip (last bias -1500) must still
    receive a TD and contrastive gradient, and the actor a non-zero dQ/da."""
    actor, critic, target, expert, rollout, _ = tiny_setup()
    with torch.no_grad():
        critic.layers[-1].bias.fill_(-1500.0)
    terms, _ = irmirl.critic_loss_terms(
        critic, target, actor, expert, rollout, tiny_args("--gp-weight", "0")
    )
    for name in ("td", "critic_total"):
        grads = torch.autograd.grad(terms[name], list(critic.parameters()), retain_graph=True)
        assert sum(g.abs().sum() for g in grads) > 1.0, name
    loss, _ = irmirl.policy_loss_terms(actor, critic, expert["observations"], tiny_args())
    grads = torch.autograd.grad(loss, list(actor.parameters()))
    assert sum(g.abs().sum() for g in grads) > 0


def test_actor_loss_is_alpha_log_pi_minus_the_min_q_of_a_reparameterised_sample():
    actor, critic, _, expert, _, _ = tiny_setup()
    args = tiny_args("--alpha", "0.3")
    torch.manual_seed(5)
    loss, entropy = irmirl.policy_loss_terms(actor, critic, expert["observations"], args)
    torch.manual_seed(5)
    action, logp = actor.sample(expert["observations"])
    q = critic(expert["observations"], action)
    torch.testing.assert_close(
        loss, (0.3 * logp - torch.minimum(q[0], q[1])).mean(), rtol=1e-12, atol=0
    )
    torch.testing.assert_close(entropy, -logp.mean().detach(), rtol=1e-12, atol=0)
    # descending the loss moves the actions uphill in Q (alpha 0: pure maximisation of min Q)
    torch.manual_seed(5)
    before = irmirl.policy_loss_terms(
        actor, critic, expert["observations"], tiny_args("--alpha", "0")
    )[0]
    opt = torch.optim.SGD(actor.parameters(), lr=1e-3)
    before.backward()
    opt.step()
    torch.manual_seed(5)
    after = irmirl.policy_loss_terms(
        actor, critic, expert["observations"], tiny_args("--alpha", "0")
    )[0]
    assert after < before


def input_grad_norms(critic, rows, create_graph=False):
    """||grad_(s,a) Q_h||_inf per head and row, head by head with plain autograd: the
    independent computation the penalty tests compare against."""
    norms = []
    for h in range(critic.layers[0].weight.shape[0]):
        o, a = (
            rows["observations"].clone().requires_grad_(),
            rows["actions"].clone().requires_grad_(),
        )
        go, ga = torch.autograd.grad(critic(o, a)[h].sum(), (o, a), create_graph=create_graph)
        norms.append(torch.cat([go, ga], 1).abs().amax(1))
    return torch.stack(norms)


@pytest.mark.parametrize("target_norm", [0.0, "median", 1e6])
def test_gradient_penalty_hinges_at_its_target_at_every_expert_and_rollout_row(target_norm):
    actor, critic, target, expert, rollout, _ = tiny_setup()
    norms = input_grad_norms(critic, rows_of(expert, rollout))
    level = norms.median().item() if target_norm == "median" else target_norm
    terms, _ = irmirl.critic_loss_terms(
        critic, target, actor, expert, rollout, tiny_args("--gp-target", str(level))
    )
    expected = (norms - level).clamp_min(0).pow(2).mean()
    torch.testing.assert_close(terms["gradient_penalty"], expected, rtol=1e-9, atol=1e-12)
    total = terms["contrastive"] + terms["td"] + 10.0 * terms["gradient_penalty"]
    torch.testing.assert_close(terms["critic_total"], total, rtol=1e-12, atol=1e-12)
    if target_norm == 1e6:
        assert terms["gradient_penalty"].item() == 0.0


@pytest.mark.parametrize("level", ["above every row", "between the rows", "below every row"])
def test_a_flat_hinge_leaves_the_backward_with_every_gradient_bit_for_bit_the_same(
    level, monkeypatch
):
    """penalty_is_backpropagated drops the penalty's double backward only while no row is past
    the hinge: the parameter gradients of critic_total are then identical, bit for bit, to
    those of the always-differentiated penalty, and with any row past it the penalty is kept."""
    actor, critic, target, expert, rollout, _ = tiny_setup()
    norms = input_grad_norms(critic, rows_of(expert, rollout))
    hinge = {"above every row": 2 * norms.max(), "between the rows": norms.median(),
             "below every row": torch.tensor(0.0)}[level].item()  # fmt: skip
    args = tiny_args("--gp-target", repr(hinge))
    params = list(critic.parameters())

    def step():
        torch.manual_seed(0)  # the same a' ~ pi(.|s') for V(s')
        terms, _ = irmirl.critic_loss_terms(critic, target, actor, expert, rollout, args)
        grads = torch.autograd.grad(terms["critic_total"], params, allow_unused=True)
        return terms, grads

    terms, grads = step()
    monkeypatch.setattr(common, "penalty_is_backpropagated", lambda *a: True)
    kept_terms, kept_grads = step()
    assert torch.equal(terms["critic_total"], kept_terms["critic_total"])
    for g, k in zip(grads, kept_grads):
        assert (g is None and k is None) or torch.equal(g, k)
    flat = level == "above every row"
    monkeypatch.undo()
    assert common.penalty_is_backpropagated(norms, hinge, False) is not flat
    assert (terms["gradient_penalty"].item() == 0.0) is flat
    # an accelerator (a host sync would stall it) and torch.compile (a graph break) always keep it
    assert common.penalty_is_backpropagated(torch.zeros(3, device="meta"), 1.0, False)
    assert common.penalty_is_backpropagated(torch.zeros(3), 1.0, True)


def test_leaving_out_a_flat_hinge_changes_no_bit_of_a_training_run(
    hopper_files, tmp_path, monkeypatch
):
    """Hopper's hinge (600) is above every row's gradient norm of a young critic: 20 steps of
    irmirl.py skip the penalty's double backward at every step, and end in the very state (all
    networks, optimisers, buffers, generator) of the same run that always backpropagates it."""
    real, decided = common.penalty_is_backpropagated, []
    monkeypatch.setattr(
        common, "penalty_is_backpropagated", lambda *a: decided.append(real(*a)) or decided[-1]
    )
    flags = ("--gp-target", "600", "--total-steps", "20", "--checkpoint-every", "20")
    cache = tmp_path / "cache"
    run("irmirl", hopper_files, tmp_path / "skipped", cache, *flags)
    assert decided and not any(decided)
    monkeypatch.setattr(common, "penalty_is_backpropagated", lambda *a: True)
    run("irmirl", hopper_files, tmp_path / "kept", cache, *flags)
    skipped, kept = (
        torch.load(os.path.join(only_run_dir(tmp_path / o), "checkpoint.pt"), weights_only=False)
        for o in ("skipped", "kept")
    )
    skipped.pop("args"), kept.pop("args")  # differ by --out only
    assert_same_state(skipped, kept)


def test_reinforce_surrogate_passes_no_gradient_into_the_advantage():
    x = torch.randn(5, dtype=f64, requires_grad=True)
    log_m = torch.randn(5, dtype=f64, requires_grad=True)
    gx, gl = torch.autograd.grad(
        irmirl.reinforce_surrogate(log_m, 3 * x), (x, log_m), allow_unused=True
    )
    assert gx is None
    torch.testing.assert_close(gl, 3 * x.detach() / 5)


def tiny_dynamics(seed=3):
    torch.manual_seed(seed)
    model = common.DynamicsEnsemble(3, 2, members=3, elites=2).double()
    model.elites.copy_(torch.tensor([2, 0]))
    return model


@pytest.mark.parametrize("entropy,q_clip", [(False, None), (True, None), (False, 0.01)])
def test_adversarial_advantage_is_gamma_q_next_minus_the_baseline_q_now(
    entropy, q_clip, monkeypatch
):
    """Eq. 15: A = gamma Q(s',a') - Q(s,a) (release: gamma (Q(s',a') - alpha log pi(a'|s')) -
    Q(s,a), and with --adv-q-clip both values clipped at +-q-clip), from the online critic,
    normalised over the batch; the term is weighted 1/lambda / (obs_dim + 1)."""
    _, critic, _, expert, rollout, _ = tiny_setup()
    actor, model, seen = FixedActor(), tiny_dynamics(), {}
    original = irmirl.reinforce_surrogate
    monkeypatch.setattr(
        irmirl,
        "reinforce_surrogate",
        lambda log_m, adv: seen.update(adv=adv) or original(log_m, adv),
    )
    extra = (["--adv-entropy"] if entropy else []) + (
        ["--adv-q-clip", "--q-clip", str(q_clip)] if q_clip else []
    )
    args = tiny_args("--gamma", "0.8", "--alpha", "0.3", "--adv-clip", "100", *extra)
    obs = rollout["observations"]
    terms, next_obs = irmirl.adversarial_loss_terms(model, actor, critic, obs, expert, args)
    with torch.no_grad():
        (act, _), (next_act, next_logp) = actor.sample(obs), actor.sample(next_obs)
        q_now, q_next = critic(obs, act).min(0).values, critic(next_obs, next_act).min(0).values
        if q_clip:  # a clip this tight must bind on some rows, or the case tests nothing
            assert (q_now.abs() > q_clip).any() and (q_next.abs() > q_clip).any()
            q_now, q_next = q_now.clamp(-q_clip, q_clip), q_next.clamp(-q_clip, q_clip)
        raw = 0.8 * (q_next - (0.3 * next_logp if entropy else 0)) - q_now
        expected = (raw - raw.mean()) / (raw.std() + 1e-6)
        mean, logvar = model(obs, act, model.elites)
        log_m = common.elite_log_likelihood(
            mean, logvar, model.target(obs, next_obs), torch.arange(2)
        )
    torch.testing.assert_close(seen["adv"], expected, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(
        terms["adversarial"], 0.05 / 4 * (expected * log_m).mean(), rtol=1e-9, atol=1e-12
    )


def test_adversarial_model_nll_averages_the_elites_only():
    _, critic, _, expert, rollout, _ = tiny_setup()
    model = tiny_dynamics()
    terms, _ = irmirl.adversarial_loss_terms(
        model, FixedActor(), critic, rollout["observations"], expert, tiny_args()
    )
    target = model.target(expert["observations"], expert["next_observations"])
    per_member = []
    for m in (2, 0):  # the elites, one at a time
        mean, logvar = model(expert["observations"], expert["actions"], torch.tensor([m]))
        per_member.append(((mean - target).pow(2) * torch.exp(-logvar) + logvar).mean())
    bounds = 1e-3 * (model.max_logvar.sum() - model.min_logvar.sum())
    torch.testing.assert_close(
        terms["model_nll"], torch.stack(per_member).mean() + bounds, rtol=1e-12, atol=0
    )
    # the release's, on every layer's weights
    decays = zip(model.layers, (2.5e-5, 5e-5, 7.5e-5, 7.5e-5))
    torch.testing.assert_close(
        terms["model_decay"], sum(c * (layer.weight**2).sum() / 2 for layer, c in decays)
    )
    # --model-nll-members all: MBPO's sum over every member
    terms, _ = irmirl.adversarial_loss_terms(
        model,
        FixedActor(),
        critic,
        rollout["observations"],
        expert,
        tiny_args("--model-nll-members", "all"),
    )
    mean, logvar = model(expert["observations"], expert["actions"])
    everyone = ((mean - target).pow(2) * torch.exp(-logvar) + logvar).mean((1, 2)).sum()
    torch.testing.assert_close(terms["model_nll"], everyone + bounds, rtol=1e-12, atol=0)


# ---------------------------------------------------------- eq. 16: contrast with a mixture learner
@given(k=st.integers(1, 7), seed=st.integers(0, 100))
@settings(max_examples=20)
def test_contrast_with_delta_mixture_learner_decomposes(k, seed):
    n = 8
    actor, critic, _, expert, subopt, _ = tiny_setup(seed, n=n)
    delta = k / n
    s_e, s_s = expert["observations"], subopt["observations"]
    with torch.no_grad():
        a_pi_e, a_pi_s = actor.sample(s_e)[0], actor.sample(s_s)[0]
        q_e = critic(s_e, expert["actions"])
        # learner d_M^pi = delta d^E(s) + (1 - delta) d^S(s), actions from the policy
        q_learner = critic(
            torch.cat([s_e[:k], s_s[: n - k]]), torch.cat([a_pi_e[:k], a_pi_s[: n - k]])
        )
        expert_state_term = irmirl.contrastive_loss(q_e, critic(s_e[:k], a_pi_e[:k]))
        subopt_term = irmirl.contrastive_loss(q_e, critic(s_s[: n - k], a_pi_s[: n - k]))
        lhs = irmirl.contrastive_loss(q_e, q_learner)
    torch.testing.assert_close(
        lhs, delta * expert_state_term + (1 - delta) * subopt_term, rtol=1e-12, atol=1e-12
    )


@given(k=st.integers(0, 8), seed=st.integers(0, 100))
@settings(max_examples=20)
def test_eq16_critic_objective_with_a_delta_mixture_learner_is_bc_plus_expert_vs_suboptimal(
    k, seed
):
    """Eq. 16 through the script's own critic objective: a learner batch of k expert states and
    n - k suboptimal states, all with policy actions, gives -(delta * (E_E[Q] - E_{s~E}[Q(s, pi)])
    + (1 - delta) * (E_E[Q] - E_{s~S}[Q(s, pi)])), computed here by hand in float64."""
    n = 8
    _, critic, target, expert, subopt, _ = tiny_setup(seed, n=n)
    actor = FixedActor()
    learner = rows_of(
        {k_: v[:k] for k_, v in expert.items()}, {k_: v[: n - k] for k_, v in subopt.items()}
    )
    learner["actions"] = actor.sample(learner["observations"])[0]
    terms, _ = irmirl.critic_loss_terms(
        critic, target, actor, expert, learner, tiny_args("--td-weight", "0", "--gp-weight", "0")
    )
    with torch.no_grad():
        q_expert = critic(expert["observations"], expert["actions"]).mean(1)  # per head
        s_e, s_s = expert["observations"][:k], subopt["observations"][: n - k]
        bc = q_expert - (critic(s_e, actor.sample(s_e)[0]).mean(1) if k else 0)
        contrast = q_expert - (critic(s_s, actor.sample(s_s)[0]).mean(1) if k < n else 0)
        delta = k / n
        expected = -(delta * bc + (1 - delta) * contrast).mean()
    torch.testing.assert_close(terms["contrastive"], expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(terms["critic_total"], expected, rtol=1e-12, atol=1e-12)


@given(seed=st.integers(0, 1000), alpha=st.floats(0.05, 2.0))
@settings(max_examples=30)
def test_expert_state_term_is_behaviour_cloning_for_a_softmax_policy(seed, alpha):
    g = torch.Generator().manual_seed(seed)
    n_states, n_actions, n = 5, 4, 12
    q_table = torch.randn(n_states, n_actions, generator=g, dtype=f64) * 3
    log_pi = torch.log_softmax(q_table / alpha, -1)  # pi ∝ exp(Q / alpha)
    # V(s) = E_{a~pi}[Q(s,a) - alpha log pi(a|s)], the exact expectation over the discrete actions
    v = (log_pi.exp() * irmirl.soft_value(q_table, log_pi, alpha)).sum(-1)
    torch.testing.assert_close(
        v, alpha * torch.logsumexp(q_table / alpha, -1), rtol=1e-12, atol=1e-12
    )
    s = torch.randint(0, n_states, (n,), generator=g)
    a = torch.randint(0, n_actions, (n,), generator=g)
    # E_E[Q(s,a)] - E_{s~E}[V(s)]
    expert_state_term = -irmirl.contrastive_loss(q_table[s, a][None], v[s][None])
    torch.testing.assert_close(
        expert_state_term, alpha * log_pi[s, a].mean(), rtol=1e-12, atol=1e-12
    )


# ---------------------------------------------------------------- eq. 15: REINFORCE with baseline
A = torch.tensor([[1.0, 0.3, 0.0], [0.3, -0.5, 0.2], [0.0, 0.2, 2.0]], dtype=f64)
C = torch.tensor([0.2, -0.4, 1.0], dtype=f64)
MU = [0.5, -1.0, 0.3]
SIGMA = [0.8, 1.2, 0.5]
GAMMA = 0.99


def quadratic(x):
    return ((x @ A) * x).sum(-1) + x @ C


def reinforce_gradient(baseline, n=400_000, seed=0):
    """Estimate of grad_(mu, sigma) E_{s'~N(mu, sigma)}[gamma f(s')] through the ensemble's
    own log-likelihood (one Gaussian member) and irmirl's surrogate. Also returns the
    per-sample gradient contributions, for the standard error."""
    mu = torch.tensor(MU, dtype=f64, requires_grad=True)
    sigma = torch.tensor(SIGMA, dtype=f64, requires_grad=True)
    g = torch.Generator().manual_seed(seed)
    s_next = (mu + sigma * torch.randn(n, 3, generator=g, dtype=f64)).detach()
    logvar = (2 * sigma.log()).expand(1, n, 3)
    log_m = common.elite_log_likelihood(mu.expand(1, n, 3), logvar, s_next, torch.tensor([0]))
    advantage = irmirl.model_advantage(quadratic(s_next), baseline, GAMMA)
    grad = torch.autograd.grad(irmirl.reinforce_surrogate(log_m, advantage), (mu, sigma))
    score_mu = (s_next - mu) / sigma**2
    score_sigma = (s_next - mu) ** 2 / sigma**3 - 1 / sigma
    per_sample = torch.cat(
        [advantage[:, None] * score_mu, advantage[:, None] * score_sigma], 1
    ).detach()
    return torch.cat(grad), per_sample.std(0) / math.sqrt(n)


def analytic_gradient():
    # E[x^T A x + c^T x] = mu^T A mu + sum_i A_ii sigma_i^2 + c^T mu
    mu, sigma = torch.tensor(MU, dtype=f64), torch.tensor(SIGMA, dtype=f64)
    return GAMMA * torch.cat([(A + A.T) @ mu + C, 2 * torch.diagonal(A) * sigma])


@pytest.mark.parametrize("baseline", [0.0, 4.0, -25.0, "per-row"])
def test_reinforce_with_baseline_matches_the_analytic_gradient(baseline):
    if baseline == "per-row":
        # b(s, a) varies across rows but not with s' (here: any function of the row index)
        baseline = torch.linspace(-3, 9, 400_000, dtype=f64)
    estimate, standard_error = reinforce_gradient(baseline)
    error = (estimate - analytic_gradient()).abs()
    # stated tolerance: 0.06 absolute on gradient entries of size 0.3-3, and
    # within 5 standard errors
    assert (error < 0.06).all(), (estimate, analytic_gradient())
    assert (error < 5 * standard_error).all(), (error, standard_error)


def test_baseline_changes_the_variance_not_the_expectation():
    with_b, se_b = reinforce_gradient(20.0)
    without_b, se_0 = reinforce_gradient(0.0)
    # same samples: the difference is b * mean(grad log M(s')), zero in expectation
    assert ((with_b - without_b).abs() < 5 * torch.sqrt(se_b**2 + se_0**2)).all()
    assert (se_b > 2 * se_0).all()  # a baseline far from E[f] only adds variance


def test_normalised_advantage_is_standardised_and_clipped():
    adv = torch.cat([torch.zeros(99), torch.tensor([1000.0])])
    out = irmirl.normalise_advantage(adv, clip=3.0)
    assert out.max().item() == 3.0 and out.min().item() > -3.0
    out = irmirl.normalise_advantage(torch.randn(1000) * 50 + 7, clip=100.0)
    assert abs(out.mean().item()) < 1e-5 and abs(out.std().item() - 1) < 1e-4


# ---------------------------------------------------------------- networks and helpers
def test_critic_heads_are_independent_mlps_in_one_batched_matmul():
    torch.manual_seed(0)
    critic = irmirl.Critic(3, 2, heads=2).double()
    obs, act = torch.randn(5, 3, dtype=f64), torch.randn(5, 2, dtype=f64)
    q = critic(obs, act)
    assert q.shape == (2, 5)
    for h in range(2):
        x = torch.cat([obs, act], -1)
        for i, layer in enumerate(critic.layers):
            x = F.linear(x, layer.weight[h].T, layer.bias[h, 0])
            x = F.silu(x) if i < len(critic.layers) - 1 else x
        torch.testing.assert_close(q[h], x[:, 0], rtol=1e-12, atol=1e-12)
    assert (irmirl.Critic(3, 2, zero_init_last=True)(obs.float(), act.float()) == 0).all()


def test_gradient_penalty_is_differentiated_through_per_head():
    """The penalty is read off the critic's one forward (per-head copies of the inputs) and
    kept in the graph: its parameter gradient equals that of the same penalty computed
    independently, head by head, with plain double-backward autograd."""
    actor, critic, target, expert, rollout, _ = tiny_setup()
    args = tiny_args("--gp-target", "0.01", "--td-weight", "0")  # every row above the hinge
    terms, _ = irmirl.critic_loss_terms(critic, target, actor, expert, rollout, args)
    params = list(critic.parameters())

    def grads(loss):  # the last bias does not move an input gradient: zero, not None
        return [torch.zeros_like(p) if g is None else g for p, g in
                zip(params, torch.autograd.grad(loss, params, retain_graph=True,
                                                allow_unused=True))]  # fmt: skip

    ours = grads(terms["gradient_penalty"])
    norms = input_grad_norms(critic, rows_of(expert, rollout), create_graph=True)
    reference = (norms - 0.01).clamp_min(0).pow(2).mean()
    torch.testing.assert_close(terms["gradient_penalty"], reference, rtol=1e-12, atol=1e-14)
    for g, r in zip(ours, grads(reference)):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-12)
    assert any(g.abs().sum() > 0 for g in ours)
    assert irmirl.hinge_gradient_penalty(
        torch.tensor([0.5, 2.0, 4.0]), 1.0
    ).item() == pytest.approx((1 + 9) / 3)


@given(seed=st.integers(0, 1000), rows=st.integers(1, 6), shared=st.booleans())
@settings(max_examples=25, deadline=None)
def test_the_written_out_input_gradient_equals_autograds(seed, rows, shared):
    """critic_with_input_grad (the penalty's path under --compile) returns the same Q and,
    per head, the same dQ/d(s,a) at the first `rows` rows as double-backward autograd, and so the
    same parameter gradient of a loss on that input gradient."""
    actor, critic, target, expert, rollout, _ = tiny_setup(seed=seed)
    obs, act = expert["observations"], expert["actions"]
    if not shared:  # one slice of rows per head, as the eager penalty feeds it
        obs, act = (
            obs.expand(2, -1, -1) + 0.1 * torch.randn(2, *obs.shape, dtype=f64),
            act.expand(2, -1, -1),
        )
    q, grad = common.critic_with_input_grad(critic, obs, act, rows)
    heads = [o.clone().requires_grad_() for o in (obs.expand(2, -1, -1), act.expand(2, -1, -1))]
    q_ref = critic(*heads)
    reference = torch.cat(torch.autograd.grad(q_ref[:, :rows].sum(), heads, create_graph=True), -1)[
        :, :rows
    ]
    torch.testing.assert_close(q, q_ref, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(grad, reference, rtol=1e-10, atol=1e-14)
    params = list(critic.parameters())[:-1]  # the last bias moves no input gradient
    ours = torch.autograd.grad(grad.pow(2).sum() + q.sum(), params)
    theirs = torch.autograd.grad(reference.pow(2).sum() + q_ref.sum(), params)
    for g, r in zip(ours, theirs):
        torch.testing.assert_close(g, r, rtol=1e-9, atol=1e-12)


def test_compiled_losses_equal_the_eager_ones():
    """--compile: torch.compile'd critic_loss_terms (the written-out penalty gradient) and
    policy_loss_terms give the eager terms and parameter gradients, in float64, same noise."""
    actor, critic, target, expert, rollout, _ = tiny_setup()
    args = tiny_args("--gp-target", "0.005")
    params = list(critic.parameters())
    results = []
    for fn in (irmirl.critic_loss_terms, common.compiled(irmirl.critic_loss_terms, "default")):
        torch.manual_seed(5)
        with torch._inductor.config.patch(fallback_random=True):  # eager's random numbers
            terms, diagnostics = fn(critic, target, actor, expert, rollout, args)
        grads = torch.autograd.grad(terms["critic_total"], params, allow_unused=True)
        results.append((terms | diagnostics, grads))
    (eager, eager_grads), (ours, our_grads) = results
    assert set(eager) == set(ours) and eager["gradient_penalty"] > 0
    for k in eager:
        torch.testing.assert_close(ours[k], eager[k], rtol=1e-9, atol=1e-12, msg=k)
    for g, r in zip(our_grads, eager_grads):
        torch.testing.assert_close(g, r, rtol=1e-9, atol=1e-12)
    obs = expert["observations"]
    actor_losses = []
    for fn in (irmirl.policy_loss_terms, common.compiled(irmirl.policy_loss_terms, "default")):
        torch.manual_seed(6)
        with torch._inductor.config.patch(fallback_random=True):
            actor_losses.append(fn(actor, critic, obs, args)[0])
    torch.testing.assert_close(actor_losses[1], actor_losses[0], rtol=1e-9, atol=1e-12)


def test_critic_lr_cosine_schedule():
    args = tiny_args(
        "--critic-lr", "3e-4", "--critic-lr-min", "1e-5", "--critic-lr-anneal-epochs", "300"
    )
    t = 300 * 1000
    assert irmirl.critic_lr(0, args) == pytest.approx(3e-4)
    assert irmirl.critic_lr(t // 2, args) == pytest.approx((3e-4 + 1e-5) / 2)
    assert irmirl.critic_lr(t, args) == pytest.approx(1e-5) and irmirl.critic_lr(
        10 * t, args
    ) == pytest.approx(1e-5)
    lrs = [irmirl.critic_lr(s, args) for s in range(0, t, 1000)]
    assert all(a > b for a, b in zip(lrs, lrs[1:]))


@pytest.mark.parametrize("ratio", [0.0, 0.5, 1.0])
def test_rollout_start_states_follow_the_expert_ratio(ratio):
    torch.manual_seed(0)
    expert, subopt = torch.full((10, 2), 1.0), torch.full((30, 2), -1.0)
    starts = common.mixed_start_states(expert, subopt, 20_000, ratio)
    frac = (starts[:, 0] > 0).double().mean().item()
    assert frac == pytest.approx(ratio, abs=0.015)


@pytest.mark.parametrize("ratio,expected", [(0.0, 0.25), (0.5, 0.625), (1.0, 1.0)])
def test_release_expert_ratio_forces_floor_n_kappa_expert_starts_and_draws_the_rest_from_both(
    ratio, expected
):
    torch.manual_seed(0)
    expert, subopt = torch.full((10, 2), 1.0), torch.full((30, 2), -1.0)
    starts = common.mixed_start_states(expert, subopt, 20_000, ratio, mode="release")
    assert (starts[: int(20_000 * ratio), 0] > 0).all()
    assert (starts[:, 0] > 0).double().mean().item() == pytest.approx(expected, abs=0.015)


@pytest.fixture
def tiny_run(hopper_files, tmp_path):
    def make(*extra):
        args = smoke_args(hopper_files, tmp_path / "out", tmp_path / "cache", *extra)
        run = irmirl.setup(args)
        delta = run.model_data["next_observations"] - run.model_data["observations"]
        run.dynamics.delta_std.copy_(delta.std(0))
        return run, args

    return make


def test_train_step_moves_the_target_critic_by_tau_toward_the_updated_critic(tiny_run):
    run, args = tiny_run("--tau", "0.25")
    before = [p.detach().clone() for p in run.target_params]
    irmirl.train_step(run, args, 1, common.RunningMeans(0))
    for old, new, online in zip(before, run.target_params, run.critic_params):
        assert not torch.equal(online, old)  # the critic stepped first
        torch.testing.assert_close(new, 0.75 * old + 0.25 * online.detach(), rtol=1e-6, atol=1e-7)


def test_the_actor_step_reads_the_online_critic_just_updated(tiny_run, monkeypatch):
    """Algorithm 1 line 5: SAC's policy step follows the critic this step just updated, not the
    slow Polyak target: the critic the actor step reads must hold the parameters run.critic has
    after its update, and they must differ from the ones before the step."""
    run, args = tiny_run()
    before = [p.detach().clone() for p in run.critic_params]
    critic, params = critic_read_by_the_actor_step(
        irmirl, run, args, monkeypatch, common.RunningMeans(0)
    )
    seen = {"critic": critic, "params": params}
    assert seen["critic"] is run.critic, "the actor step read another critic than run.critic"
    assert all(torch.equal(s, p) for s, p in zip(seen["params"], run.critic_params))
    # after the critic's update
    assert all(not torch.equal(s, b) for s, b in zip(seen["params"], before))


def test_the_adversarial_phase_reads_the_online_critic(tiny_run, monkeypatch):
    """Eq. 14-15: the model is trained against the policy's current value, the online critic
    (the release's); the target critic lags it by the Polyak average."""
    run, args = tiny_run()
    for s in spy_adversarial_phase(irmirl, run, args, monkeypatch):
        assert s["critic"] is run.critic, (
            "the adversarial phase read another critic than run.critic"
        )


def test_the_model_step_descends_reinforce_plus_nll_plus_weight_decay(tiny_run, monkeypatch):
    """Eq. 14: each model step minimises the adversarial REINFORCE term + the supervised NLL on
    D^ES + the release's weight decay, each with weight one (1/lambda is inside the first), on
    every dynamics parameter. Without the NLL the model drifts from the data; without the
    adversarial term i-RMIRL is not robust (plain MBPO)."""
    run, args = tiny_run()
    for s in spy_adversarial_phase(irmirl, run, args, monkeypatch):
        assert len(s["params"]) == len(list(run.dynamics.parameters()))
        assert all(p is q for p, q in zip(s["params"], run.dynamics.parameters()))
        for name, grad in s["d_loss"].items():
            assert grad is not None and grad.item() == 1.0, (
                f"d model loss / d {name} = {grad}, not 1"
            )


def test_rollouts_sample_the_stochastic_policy_not_its_mean(tiny_run):
    """Algorithm 1 line 2: the rollout buffer (the learner pairs of the contrast) holds samples
    of pi(.|s), not the deterministic tanh(mean): the pre-tanh noise (atanh(a) - mean(s)) / std(s)
    of the stored actions is standard normal."""
    run, args = tiny_run()
    irmirl.refresh_rollouts(run, args)
    n = run.rollout_buffer.size
    obs, act = run.rollout_buffer.data["observations"][:n], run.rollout_buffer.data["actions"][:n]
    noise = pre_tanh_noise(run.actor, obs, act)
    assert noise.numel() > 300
    assert 0.8 < noise.std().item() < 1.2 and abs(noise.mean().item()) < 0.2, (
        noise.mean(),
        noise.std(),
    )


@pytest.mark.parametrize("ratio", ["0", "1"])
def test_rollouts_start_from_the_states_the_expert_ratio_names(tiny_run, ratio):
    run, args = tiny_run("--expert-ratio", ratio)
    starts = irmirl.start_states(run, args, 256)
    source = run.expert["observations"] if ratio == "1" else run.subopt["observations"]
    # every start is a row of that set
    assert (starts[:, None] == source[None]).all(-1).any(-1).all()


# ---------------------------------------------------------------- golden float64 values
def golden_values():
    """Every loss term of irmirl.py on a tiny fixed float64 batch."""
    values = {}
    actor, critic, target, expert, rollout, batch = tiny_setup(seed=0)
    td_batch = (batch(), batch())
    for name, extra, td in (
        ("paper", [], None),
        ("release", ["--bc-weight", "1", "--separate-td-batch"], td_batch),
        ("terminals", ["--use-terminals"], None),
    ):
        torch.manual_seed(1)
        args = tiny_args("--gp-target", "0.005", *extra)
        terms, diag = irmirl.critic_loss_terms(critic, target, actor, expert, rollout, args, td)
        values.update({f"critic_{name}/{k}": v.item() for k, v in {**terms, **diag}.items()})
    torch.manual_seed(2)
    loss, entropy = irmirl.policy_loss_terms(actor, critic, expert["observations"], tiny_args())
    values.update({"actor/loss": loss.item(), "actor/entropy": entropy.item()})
    torch.manual_seed(3)
    model = common.DynamicsEnsemble(3, 2, members=3, elites=2).double()
    model.elites.copy_(torch.tensor([2, 0]))
    for name, extra in (
        ("model", []),
        ("model_release", ["--adv-entropy", "--model-nll-members", "all"]),
    ):
        torch.manual_seed(3)
        terms, next_obs = irmirl.adversarial_loss_terms(
            model, actor, critic, rollout["observations"], expert, tiny_args(*extra)
        )
        values.update({f"{name}/{k}": v.item() for k, v in terms.items()})
        values[f"{name}/next_obs_sum"] = next_obs.sum().item()
    mean, logvar = model(expert["observations"], expert["actions"])
    target_z = model.target(expert["observations"], expert["next_observations"])
    values["model/elite_log_likelihood"] = (
        common.elite_log_likelihood(mean, logvar, target_z, model.elites).sum().item()
    )
    return values


def test_golden_values():
    values = golden_values()
    if os.environ.get("REGENERATE_GOLDEN"):
        os.makedirs(os.path.dirname(GOLDEN), exist_ok=True)
        with open(GOLDEN, "w") as f:
            json.dump(
                {
                    "regenerate": "REGENERATE_GOLDEN=1 pytest tests/test_irmirl.py -k golden",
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
    assert golden["critic_release/implicit_bc"] != 0 and golden["critic_paper/gradient_penalty"] > 0


# ---------------------------------------------------------------- script-specific runs
# (smoke, determinism, resume, bad shared flags, benchmark: tests/test_scripts.py, for every script)
TINY_FLAGS = [
    "--steps-per-epoch", "20", "--batch-size", "32", "--gp-target", "0.01",
    "--rollout-batch-size", "64", "--rollout-length", "3", "--rollout-every", "10",
    "--adv-every", "20", "--adv-steps", "3", "--adv-batch-size", "32", "--dynamics-max-epochs", "2",
    "--dynamics-epoch-steps", "0",
]  # fmt: skip
METRICS = (
    "losses/contrastive", "losses/td", "losses/critic_total", "losses/actor", "losses/model_nll",
    "losses/adversarial", "values/q_expert", "values/q_rollout", "values/implicit_reward_expert",
    "values/implicit_reward_rollout", "rollout/mean_length", "diagnostics/reward_correlation",
)  # fmt: skip


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")  # pretrained dynamics shared by the runs below


def smoke_args(files, out, cache, *extra):
    return irmirl.parse_args(argv("irmirl", files, out, cache, *extra))


def run_dir(out):
    (name,) = os.listdir(out)
    return os.path.join(out, name)


def test_smoke_default_flags_logs_every_term(hopper_files, tmp_path, cache_dir):
    metrics = irmirl.main(smoke_args(hopper_files, tmp_path / "runs", cache_dir))
    for key in METRICS + ("losses/gradient_penalty",):
        assert np.isfinite(metrics[key]), key
    assert metrics["losses/gradient_penalty"] > 0  # the tiny hinge target keeps it active
    assert os.listdir(cache_dir / "dynamics")  # pretrained once, cached for the next runs


SMOKE_BRANCHES = [
    ("no TD term", ["--td-weight", "0"]),
    ("rollouts from suboptimal states only", ["--expert-ratio", "0"]),
    ("rollouts from expert states only", ["--expert-ratio", "1"]),
    ("no gradient penalty", ["--gp-weight", "0"]),
    ("single Q", ["--num-q", "1"]),
    ("release options",
     ["--bc-weight", "1", "--separate-td-batch", "--zero-init-critic", "--grad-clip", "0",
      "--use-terminals", "--no-dynamics-expert-data", "--adv-steps", "4", "--adv-q-clip",
      "--actor-grad-clip", "1000"]),
    ("torch.compile", ["--compile", "default"]),
]  # fmt: skip


@pytest.mark.parametrize("name,extra", SMOKE_BRANCHES, ids=[name for name, _ in SMOKE_BRANCHES])
def test_smoke_non_default_branches(hopper_files, tmp_path, cache_dir, name, extra):
    metrics = irmirl.main(
        smoke_args(hopper_files, tmp_path, cache_dir, "--total-steps", "20", *extra)
    )
    for key in METRICS:
        assert np.isfinite(metrics[key]), (name, key)
    if "--td-weight" in extra:
        assert metrics["losses/td"] == 0.0
    if "--gp-weight" in extra:
        assert "losses/gradient_penalty" not in metrics
    if "--bc-weight" in extra:
        assert np.isfinite(metrics["losses/implicit_bc"])
    ckpt = torch.load(os.path.join(run_dir(tmp_path), "checkpoint.pt"), weights_only=False)
    assert ckpt["critic"]["layers.0.weight"].shape[0] == (1 if "--num-q" in extra else 2)


def test_dynamics_path_is_loaded_not_retrained(
    hopper_files, tmp_path, cache_dir, monkeypatch, capsys
):
    path = str(tmp_path / "model.pt")
    irmirl.main(
        smoke_args(
            hopper_files, tmp_path / "a", cache_dir, "--total-steps", "10", "--dynamics-path", path
        )
    )
    assert f"saved to {path}" in capsys.readouterr().out

    def no_training(*a, **k):
        raise AssertionError("retrained a cached dynamics model")

    monkeypatch.setattr(common, "train_dynamics", no_training)
    irmirl.main(
        smoke_args(
            hopper_files, tmp_path / "b", cache_dir, "--total-steps", "10", "--dynamics-path", path
        )
    )
    assert f"loaded {path}" in capsys.readouterr().out


def test_benchmark_runs_the_training_steps_of_main(hopper_files, tmp_path, cache_dir, monkeypatch):
    """--benchmark times train_step, the same Algorithm 1 iteration main runs, with its
    rollout refreshes and adversarial phases at their periods."""
    calls = []
    for phase in ("train_step", "refresh_rollouts", "adversarial_phase"):
        original = getattr(irmirl, phase)
        monkeypatch.setattr(
            irmirl, phase, lambda *a, _f=original, _n=phase, **k: calls.append(_n) or _f(*a, **k)
        )
    irmirl.main(smoke_args(hopper_files, tmp_path / "b", cache_dir, "--benchmark", "40"))
    # 50 warm-up + 40 timed steps, then one refresh and one adversarial phase alone
    assert calls.count("train_step") == 90
    assert calls.count("refresh_rollouts") == 5 + 4 + 1  # every 10 steps of each loop
    assert calls.count("adversarial_phase") == 2 + 2 + 1  # every 20 steps


def test_non_finite_loss_stops_with_its_name(hopper_files, tmp_path, cache_dir, monkeypatch):
    # a constant NaN: the logged term is non-finite while the gradients stay finite
    monkeypatch.setattr(
        irmirl, "td_regulariser", lambda q, v, gamma, beta: torch.tensor(float("nan"))
    )
    with pytest.raises(common.UserError, match="loss losses/td became non-finite at step 20"):
        irmirl.main(smoke_args(hopper_files, tmp_path, cache_dir, "--checkpoint-every", "10"))
    # the last good checkpoint (step 10) is kept
    assert (
        torch.load(os.path.join(run_dir(tmp_path), "checkpoint.pt"), weights_only=False)["step"]
        == 10
    )


# ---------------------------------------------------------------- bad input
BAD_FLAGS = [
    (["--expert-ratio", "1.5"], "--expert-ratio must be in [0, 1], got 1.5"),
    (["--td-weight", "-1"], "--td-weight must be in [0, inf], got -1.0"),
    (["--grad-clip", "-1"], "--grad-clip must be in [0, inf], got -1.0"),
    (["--num-elites", "8"], "--num-elites must be at most --num-members (7), got 8"),
    (["--rollout-length", "0"], "--rollout-length must be in (0, inf], got 0"),
    (["--gamma", "0"], "--gamma must be in (0, 1], got 0.0"),
    (["--num-q", "3"], "invalid choice: 3"),
]


@pytest.mark.parametrize("flags,message", BAD_FLAGS, ids=[" ".join(f) for f, _ in BAD_FLAGS])
def test_bad_flags_are_clear_one_line_errors(flags, message, capsys):
    with pytest.raises(SystemExit) as e:
        irmirl.parse_args(["--env", "hopper", *flags])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err


def test_the_adversarial_step_feeds_the_model_policy_samples_not_the_mean(tiny_run, monkeypatch):
    """Eq. 14-15: d_M^pi is the stochastic policy's state-action distribution, so the actions the
    adversarial step feeds the model at its rollout states are samples of pi(.|s): their pre-tanh
    noise (atanh(a) - mean(s)) / std(s) is standard normal (it is ~0 for the
    deterministic tanh(mean))."""
    run, args = tiny_run()
    obs = irmirl.start_states(run, args, 512)
    data = common.sample_batch(run.model_data, 64, run.generator)
    seen, forward = [], run.dynamics.forward
    monkeypatch.setattr(
        run.dynamics, "forward", lambda o, a, *m: seen.append(a[:512].detach()) or forward(o, a, *m)
    )
    irmirl.adversarial_loss_terms(run.dynamics, run.actor, run.critic, obs, data, args)
    noise = pre_tanh_noise(run.actor, obs, seen[0])
    assert 0.8 < noise.std().item() < 1.2 and abs(noise.mean().item()) < 0.2, (
        noise.mean(),
        noise.std(),
    )


def test_release_sets_every_switch_to_the_releases_value_and_a_given_flag_keeps_its_own():
    """--release (docs/irmirl.md's table): every switch of its group, and the adversarial steps,
    at the release's value; a flag given beside it wins; without it, every default stands."""
    parser = irmirl.build_parser()
    group = next(g for g in parser._action_groups if "--release" in g.title)
    switches = {a.dest for a in group._group_actions} - {"release"}
    assert switches == set(irmirl.RELEASE) - {"adv_steps"}
    assert len(switches) == 10
    plain = vars(parser.parse_flags([]))
    released = vars(irmirl.build_parser().parse_flags(["--release"]))
    assert {k: released[k] for k in irmirl.RELEASE} == irmirl.RELEASE
    # the release and the paper differ on these: a --release that set none of them would pass
    # the line above only if RELEASE held the defaults
    assert {k for k in irmirl.RELEASE if plain[k] != irmirl.RELEASE[k]} == {
        "expert_ratio_mode", "adv_q_clip", "adv_entropy", "bc_weight", "separate_td_batch",
        "zero_init_critic", "adv_steps",
    }  # fmt: skip
    assert {k: v for k, v in released.items() if k not in irmirl.RELEASE} == {
        k: v for k, v in plain.items() if k not in irmirl.RELEASE
    } | {"release": True}
    given = vars(
        irmirl.build_parser().parse_flags(["--release", "--bc-weight", "2", "--adv-st", "7"])
    )
    assert (given["bc_weight"], given["adv_steps"], given["adv_entropy"]) == (2.0, 7, True)
