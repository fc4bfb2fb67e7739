"""ibc.py: the info-NCE energy step, its negatives and gradient penalty, the SAC sampler,
eq. 16's link between the energy contrast and behaviour cloning, golden values, and smoke
runs of the non-default branches. The shared run contract (smoke, determinism, resume, bad
shared flags, benchmark) is tests/test_scripts.py's.

Golden values (tests/golden/ibc.json) are regenerated, after a deliberate change of the
math, with:

    REGENERATE_GOLDEN=1 pytest tests/test_ibc.py -k golden
"""

import json
import math
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import descends
from hypothesis import given, settings
from hypothesis import strategies as st
from test_scripts import argv

import common
import ibc

# flags that make a run of a few dozen steps take seconds (tests/test_scripts.py)
TINY_FLAGS = ["--batch-size", "32"]

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GOLDEN = os.path.join(ROOT, "tests", "golden", "ibc.json")
f64 = torch.float64


def tiny_args(*extra):
    return ibc.parse_args(["--env", "hopper", *extra])


def tiny_setup(seed=0, obs_dim=3, act_dim=2, n=6):
    """float64 actor, single-head energy, an expert batch and the [-1, 1] action box."""
    torch.manual_seed(seed)
    actor = ibc.Actor(obs_dim, act_dim, hidden=32).double()
    net = ibc.Critic(obs_dim, act_dim, heads=1, hidden=32).double()
    batch = {
        "observations": torch.randn(n, obs_dim, dtype=f64),
        "actions": torch.rand(n, act_dim, dtype=f64) * 1.6 - 0.8,
    }
    bounds = (-torch.ones(act_dim, dtype=f64), torch.ones(act_dim, dtype=f64))
    return actor, net, batch, bounds


def independent_energy(net, obs, act, args):
    """E(s,a) of one (state, action) row at a time, with no batching to get wrong."""
    return torch.stack([ibc.energy(net, o[None], a[None], args)[0] for o, a in zip(obs, act)])


# ---------------------------------------------------------------- info-NCE
@settings(max_examples=40)
@given(
    seed=st.integers(0, 10_000),
    batch=st.integers(1, 9),
    k=st.integers(1, 6),
    temperature=st.floats(0.05, 5.0),
)
def test_info_nce_equals_cross_entropy_over_stacked_logits(seed, batch, k, temperature):
    g = torch.Generator().manual_seed(seed)
    expert = torch.randn(batch, generator=g, dtype=f64) * 3
    negatives = [torch.randn(batch, generator=g, dtype=f64) * 3 for _ in range(k)]
    logits = torch.stack([expert, *negatives], 1)  # the positive is class 0 of the partition
    reference = F.cross_entropy(logits / temperature, torch.zeros(batch, dtype=torch.long))
    torch.testing.assert_close(
        ibc.info_nce_loss(logits, temperature), reference, rtol=1e-12, atol=1e-12
    )


def test_energy_step_info_nce_is_cross_entropy_of_independent_energies():
    """Through energy_loss_terms: the same negatives (same generator), each logit recomputed
    one row at a time, stacked by hand, at a temperature other than 1."""
    actor, net, batch, bounds = tiny_setup()
    args = tiny_args("--gp-weight", "0", "--temperature", "0.7")
    terms, diag = ibc.energy_loss_terms(
        net, actor, batch, bounds, args, torch.Generator().manual_seed(5)
    )
    negatives = ibc.sample_negatives(
        actor, batch["observations"], *bounds, args, torch.Generator().manual_seed(5)
    )
    assert negatives.shape == (4, 6, 2)
    obs = batch["observations"]
    columns = [independent_energy(net, obs, batch["actions"], args)]
    columns += [independent_energy(net, obs, negatives[j], args) for j in range(4)]
    logits = torch.stack(columns, 1)
    reference = F.cross_entropy(logits / 0.7, torch.zeros(6, dtype=torch.long))
    torch.testing.assert_close(terms["info_nce"], reference, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(terms["energy_total"], reference, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        ibc.energy_logits(net, obs, batch["actions"], negatives, args), logits
    )
    torch.testing.assert_close(diag["values/energy_expert"], logits[:, 0].mean())
    torch.testing.assert_close(diag["values/energy_policy"], logits[:, 1].mean())
    torch.testing.assert_close(diag["values/energy_uniform"], logits[:, 2:].mean())
    accuracy = (logits.argmax(1) == 0).double().mean()
    torch.testing.assert_close(diag["charts/nce_accuracy"], accuracy)


@settings(max_examples=40)
@given(seed=st.integers(0, 10_000), k=st.integers(1, 6), delta=st.floats(0.01, 5.0))
def test_info_nce_is_minimised_by_the_expert_energy_above_every_negative(seed, k, delta):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(5, 1 + k, generator=g, dtype=f64) * 2
    loss = ibc.info_nce_loss(logits)
    raised = logits.clone()
    raised[:, 0] += delta
    lowered = logits.clone()
    lowered[:, 1:] -= delta
    assert ibc.info_nce_loss(raised) < loss and ibc.info_nce_loss(lowered) < loss
    # its gradient raises the expert logit and lowers every negative
    x = logits.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(ibc.info_nce_loss(x), x)
    assert (grad[:, 0] < 0).all() and (grad[:, 1:] > 0).all()
    # a row whose expert logit is not the largest costs at least log 2; the infimum 0 is approached
    # only by putting the expert above every negative by a growing margin
    below = logits.clone()
    below[:, 0] = below[:, 1:].amax(1) - delta
    assert ibc.info_nce_loss(below) >= math.log(2)
    margins = [ibc.info_nce_loss(
                   torch.cat([m + logits[:, 1:].amax(1, keepdim=True), logits[:, 1:]], 1))
               for m in (0.0, 1.0, 5.0, 20.0)]  # fmt: skip
    assert all(a > b for a, b in zip(margins, margins[1:])) and 0 < margins[-1] < 1e-7
    assert (
        ibc.info_nce_accuracy(raised + torch.tensor([100.0] + [0.0] * k, dtype=f64)).item() == 1.0
    )


def test_temperature_one_leaves_the_logits_alone():
    logits = torch.tensor([[2.0, 1.0, -1.0], [0.0, 3.0, 0.5]], dtype=f64)
    expected = -(
        2
        - math.log(math.exp(2) + math.exp(1) + math.exp(-1))
        + 0
        - math.log(1 + math.exp(3) + math.exp(0.5))
    )
    assert ibc.info_nce_loss(logits).item() == pytest.approx(expected / 2, rel=1e-14)
    assert ibc.info_nce_accuracy(logits).item() == 0.5


# ---------------------------------------------------------------- negatives
def saturated_actor(act_dim, value):
    actor = ibc.Actor(3, act_dim, hidden=8).double()
    with torch.no_grad():
        actor.head.bias[:act_dim].fill_(value)  # tanh(mean) at the sign of `value`
    return actor


def test_uniform_negatives_lie_in_the_action_bounds_and_ignore_the_policy():
    args = tiny_args("--num-policy-negatives", "1", "--num-uniform-negatives", "3")
    obs = torch.randn(4000, 3, dtype=f64)
    low, high = -torch.ones(2, dtype=f64), torch.ones(2, dtype=f64)
    a = ibc.sample_negatives(
        saturated_actor(2, 8.0), obs, low, high, args, torch.Generator().manual_seed(0)
    )
    b = ibc.sample_negatives(
        saturated_actor(2, -8.0), obs, low, high, args, torch.Generator().manual_seed(0)
    )
    assert a.shape == (4, 4000, 2)
    assert (a[0] > 0.9).all() and (b[0] < -0.9).all()  # the policy rows follow the policy ...
    assert torch.equal(a[1:], b[1:])  # ... the uniform rows do not
    uniform = a[1:].reshape(-1, 2)
    assert (uniform >= -1).all() and (uniform <= 1).all()
    # uniform over the whole box: mean 0, variance 1/3, reaching both edges, per dimension
    assert uniform.mean(0).abs().max() < 0.02 and (uniform.var(0) - 1 / 3).abs().max() < 0.01
    assert (uniform.amin(0) < -0.999).all() and (uniform.amax(0) > 0.999).all()


def test_release_uniform_negatives_span_the_batch_expert_action_range():
    """--uniform-from-batch: the energy step draws its uniform negatives between the batch's
    per-dimension expert action min and max (same generator draws as sample_negatives)."""
    actor, net, batch, bounds = tiny_setup(n=64)
    batch["actions"] = batch["actions"] * torch.tensor([0.2, 0.5], dtype=f64) + torch.tensor(
        [0.3, -0.1], dtype=f64
    )
    args = tiny_args("--uniform-from-batch", "--num-uniform-negatives", "200", "--gp-weight", "0")
    terms, _ = ibc.energy_loss_terms(
        net, actor, batch, bounds, args, torch.Generator().manual_seed(3)
    )
    low, high = batch["actions"].min(0).values, batch["actions"].max(0).values
    negatives = ibc.sample_negatives(
        actor, batch["observations"], low, high, args, torch.Generator().manual_seed(3)
    )
    logits = ibc.energy_logits(net, batch["observations"], batch["actions"], negatives, args)
    torch.testing.assert_close(terms["info_nce"], ibc.info_nce_loss(logits), rtol=1e-12, atol=1e-12)
    uniform = negatives[1:].reshape(-1, 2)
    assert (uniform >= low).all() and (uniform <= high).all()
    span = high - low
    assert ((uniform.amin(0) - low) < 0.01 * span).all() and (
        (high - uniform.amax(0)) < 0.01 * span
    ).all()


def test_train_step_uniform_negatives_span_the_action_box_setup_builds(
    hopper_files, tmp_path, monkeypatch
):
    """Paper (Appendix C): the uniform negatives of a run cover the whole action box of the task,
    [-1, 1]^d for hopper, the policy's own range: the box setup builds (run.bounds) must be the
    env's, and train_step must draw from it (a narrower box, or the batch's expert range, leaves
    the energy untrained on actions the policy can take)."""
    args = smoke_args(
        hopper_files,
        tmp_path,
        tmp_path / "cache",
        "--num-uniform-negatives",
        "32",
        "--gp-weight",
        "0",
    )
    run = ibc.setup(args)
    space = common.make_env(args.env).action_space
    for bound, edge in zip(run.bounds, (space.low, space.high)):
        assert bound.tolist() == edge.tolist()
    seen, original = [], ibc.sample_negatives

    def spy(*a, **k):
        seen.append(original(*a, **k))
        return seen[-1]

    monkeypatch.setattr(ibc, "sample_negatives", spy)
    ibc.train_step(run, args, common.RunningMeans(0))
    (negatives,) = seen
    uniform = negatives[args.num_policy_negatives :].reshape(-1, negatives.shape[-1])
    low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
    assert (uniform >= low).all() and (uniform <= high).all()
    # 1024 draws per dimension: both edges of the box within 1% of its width
    assert ((uniform.amin(0) - low) < 0.01 * (high - low)).all(), uniform.amin(0)
    assert ((high - uniform.amax(0)) < 0.01 * (high - low)).all(), uniform.amax(0)


# ---------------------------------------------------------------- gradient penalty
def test_hinge_penalty_is_zero_below_the_target_and_quadratic_above():
    norms = torch.tensor([0.0, 0.5, 1.0, 1.5, 3.0], dtype=f64)
    assert ibc.hinge_gradient_penalty(norms[:3], 1.0).item() == 0.0
    assert ibc.hinge_gradient_penalty(norms, 1.0).item() == pytest.approx(
        (0.25 + 4.0) / 5, rel=1e-14
    )
    for excess in (0.1, 0.7, 2.0):  # quadratic: doubling the excess quadruples the penalty
        p1 = ibc.hinge_gradient_penalty(torch.tensor([1.0 + excess], dtype=f64), 1.0)
        p2 = ibc.hinge_gradient_penalty(torch.tensor([1.0 + 2 * excess], dtype=f64), 1.0)
        assert p2.item() == pytest.approx(4 * p1.item(), rel=1e-12)


def test_interpolations_join_each_positive_to_each_of_its_negatives():
    expert = torch.tensor([[0.5, -0.5], [0.0, 1.0]], dtype=f64)
    # [K=2, B=2, A=2]
    negatives = torch.tensor([[[-1.0, 1.0], [1.0, 1.0]], [[0.0, 0.0], [-1.0, -1.0]]], dtype=f64)
    u = torch.tensor([[[1.0], [0.0]], [[0.25], [0.5]]], dtype=f64)
    points = ibc.interpolate_actions(expert, negatives, u)
    assert torch.equal(points[0, 0], expert[0]) and torch.equal(points[0, 1], negatives[0, 1])
    torch.testing.assert_close(points[1, 0], 0.25 * expert[0] + 0.75 * negatives[1, 0])
    torch.testing.assert_close(points[1, 1], 0.5 * expert[1] + 0.5 * negatives[1, 1])


def test_energy_step_gradient_penalty_equals_an_independent_computation():
    """Same negatives and interpolation weights (same generator draws, in energy_loss_terms's
    order: negatives, then u), each point's input gradient taken one row at a time over the
    state and the action; only the action is interpolated."""
    actor, net, batch, bounds = tiny_setup()
    args = tiny_args("--gp-target", "0.01")
    terms, diag = ibc.energy_loss_terms(
        net, actor, batch, bounds, args, torch.Generator().manual_seed(9)
    )
    g = torch.Generator().manual_seed(9)
    negatives = ibc.sample_negatives(actor, batch["observations"], *bounds, args, g)
    u = torch.rand(4, 6, 1, generator=g, dtype=f64)
    norms = []
    for k in range(4):
        for b in range(6):
            s = batch["observations"][b].clone().requires_grad_(True)
            a = (u[k, b] * batch["actions"][b] + (1 - u[k, b]) * negatives[k, b]).requires_grad_(
                True
            )
            gs, ga = torch.autograd.grad(ibc.energy(net, s[None], a[None], args).sum(), (s, a))
            norms.append(torch.cat([gs, ga]).abs().max())
    norms = torch.stack(norms)
    penalty = (norms - 0.01).clamp_min(0).pow(2).mean()
    torch.testing.assert_close(terms["gradient_penalty"], penalty, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(diag["values/grad_inf_norm"], norms.mean(), rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(
        terms["energy_total"], terms["info_nce"] + 10.0 * penalty, rtol=1e-10, atol=1e-14
    )


def test_gradient_penalty_gradient_flows_and_matches_finite_differences():
    """The penalty is minimised through the input gradient (double backward): its parameter
    gradient is that of the function it computes, checked by central differences."""
    actor, net, batch, _ = tiny_setup()
    args = tiny_args("--gp-target", "0.01")
    obs, act = batch["observations"], batch["actions"]
    norm = ibc.energy_grad_inf_norm(net, obs, act, args)
    assert norm.requires_grad
    weight = net.layers[0].weight
    (grad,) = torch.autograd.grad(ibc.hinge_gradient_penalty(norm, 0.01), weight)
    assert grad.abs().max() > 0
    eps = 1e-6
    for idx in [(0, 0, 0), (0, 3, 5), (0, 4, 17)]:
        values = []
        for sign in (1, -1):
            with torch.no_grad():
                weight[idx] += sign * eps
            values.append(
                ibc.hinge_gradient_penalty(
                    ibc.energy_grad_inf_norm(net, obs, act, args), 0.01
                ).item()
            )
            with torch.no_grad():
                weight[idx] -= sign * eps
        assert grad[idx].item() == pytest.approx(
            (values[0] - values[1]) / (2 * eps), rel=1e-5, abs=1e-9
        )


# ---------------------------------------------------------------- which parameters each step moves
def test_energy_step_moves_the_energy_only():
    actor, net, batch, bounds = tiny_setup()
    terms, _ = ibc.energy_loss_terms(
        net, actor, batch, bounds, tiny_args(), torch.Generator().manual_seed(0)
    )
    terms["energy_total"].backward()  # everything the graph reaches
    assert all(p.grad is None for p in actor.parameters())  # policy negatives are constants
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_actor_step_raises_the_energy_of_its_samples():
    actor, net, batch, _ = tiny_setup()
    args = tiny_args()
    loss, logp = ibc.policy_loss_terms(
        actor, net, batch["observations"], 0.1, args, torch.Generator().manual_seed(0)
    )
    actions, logp2 = actor.sample(batch["observations"], torch.Generator().manual_seed(0))
    expected = (0.1 * logp2 - independent_energy(net, batch["observations"], actions, args)).mean()
    torch.testing.assert_close(loss, expected, rtol=1e-12, atol=1e-12)
    assert torch.equal(logp, logp2)
    assert ibc.actor_loss(
        torch.tensor([1.0, 3.0]), torch.tensor([-2.0, 0.0]), 0.5
    ).item() == pytest.approx(-2.5)


def test_actor_gradient_flows_through_the_energy_into_the_sampled_action():
    """The SAC sampler improves by moving its reparameterised action uphill in E: the gradient
    must reach the actor through E(s, a(theta)), not only through alpha log pi. With alpha = 0
    the entropy term carries no gradient, so a detached action leaves the actor with none."""
    actor, net, batch, _ = tiny_setup()
    args = tiny_args()

    def loss_at_fixed_noise():  # -mean E(s, a), a ~ pi(.|s) with the same noise each call
        return ibc.policy_loss_terms(
            actor, net, batch["observations"], 0.0, args, torch.Generator().manual_seed(0)
        )[0]

    reaches, lowered = descends(loss_at_fixed_noise, list(actor.parameters()))
    assert reaches, "no gradient reaches the actor through the energy"
    assert lowered  # the step raised the energy of the same-noise samples


def test_auto_alpha_tunes_toward_the_target_entropy_minus_the_action_dimension(
    hopper_files, tmp_path, monkeypatch
):
    """--auto-alpha (release): SAC's target entropy -|A| (-3 for hopper), the value the
    temperature step of train_step reads; a larger target keeps the sampler wider than SAC's."""
    args = smoke_args(hopper_files, tmp_path, tmp_path / "cache", "--auto-alpha")
    run = ibc.setup(args)
    seen, original = [], ibc.alpha_loss

    def spy(log_alpha, logp, target_entropy):
        seen.append(target_entropy)
        return original(log_alpha, logp, target_entropy)

    monkeypatch.setattr(ibc, "alpha_loss", spy)
    ibc.train_step(run, args, common.RunningMeans(0))
    act_dim = run.expert["actions"].shape[1]
    assert act_dim == 3 and seen == [-3.0]


def test_alpha_grows_when_the_entropy_is_below_the_target():
    log_alpha = torch.tensor(math.log(0.2), requires_grad=True)
    logp = torch.tensor([1.0, 2.0], requires_grad=True)  # entropy -1.5, below the target -|A| = -1
    loss = ibc.alpha_loss(log_alpha, logp, target_entropy=-1.0)
    assert loss.item() == pytest.approx(-0.2 * 0.5)
    grad_alpha, grad_logp = torch.autograd.grad(loss, (log_alpha, logp), allow_unused=True)
    # gradient descent raises alpha; the policy is untouched
    assert grad_alpha < 0 and grad_logp is None
    # entropy 2.5 > -1
    loss = ibc.alpha_loss(log_alpha, torch.tensor([-3.0, -2.0]), target_entropy=-1.0)
    assert torch.autograd.grad(loss, log_alpha)[0] > 0


# ---------------------------------------------------------------- eq. 16 and the SAC sampler
@settings(max_examples=30)
@given(seed=st.integers(0, 10_000), alpha=st.floats(0.05, 2.0))
def test_energy_contrast_is_alpha_times_bc_log_likelihood_plus_entropy(seed, alpha):
    """Eq. 16 on a finite action set: with the soft-optimal sampler pi ∝ exp(E/alpha),
    E_E[E(s,a_E)] - E_{s~E,a~pi}[E(s,a)] = alpha (E_E[log pi(a_E|s)] + E_{s~E}[H(pi(.|s))]).
    The left side is computed from the energy table; on the right, E_E[log pi(a_E|s)] is
    minus ibc.py's info-NCE over the whole action set at temperature alpha, and alpha H is
    read off ibc.py's SAC objective, E_pi[alpha log pi - E] = -alpha H - E_pi[E]."""
    g = torch.Generator().manual_seed(seed)
    n_states, n_actions, n = 5, 6, 40
    table = torch.randn(n_states, n_actions, generator=g, dtype=f64) * 2
    s = torch.randint(0, n_states, (n,), generator=g)
    a = torch.randint(0, n_actions, (n,), generator=g)
    pi = torch.softmax(table / alpha, -1)
    e_policy = (pi * table).sum(-1)[s]  # E_{a~pi}[E(s,a)], exact over the finite set
    contrast = ibc.energy_contrast(table[s, a], e_policy)
    torch.testing.assert_close(
        contrast, table[s, a].mean() - e_policy.mean(), rtol=1e-12, atol=1e-12
    )
    # info-NCE with the expert action first and every other action as a negative
    others = torch.stack([torch.cat([row[:j], row[j + 1 :]]) for row, j in zip(table[s], a)])
    bc_log_likelihood = -ibc.info_nce_loss(
        torch.cat([table[s, a][:, None], others], 1), temperature=alpha
    )
    log_pi = torch.log_softmax(table / alpha, -1)
    torch.testing.assert_close(bc_log_likelihood, log_pi[s, a].mean(), rtol=1e-12, atol=1e-12)
    sac = ibc.actor_loss(e_policy, (pi * log_pi).sum(-1)[s], alpha)  # exact expectation per state
    alpha_entropy = -sac - e_policy.mean()
    entropy = -(pi * log_pi).sum(-1)[s].mean()
    torch.testing.assert_close(alpha_entropy, alpha * entropy, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(
        contrast, alpha * (bc_log_likelihood + entropy), rtol=1e-10, atol=1e-12
    )


@settings(max_examples=20)
@given(seed=st.integers(0, 10_000), alpha=st.floats(0.05, 2.0))
def test_sac_objective_is_minimised_by_the_energy_models_distribution(seed, alpha):
    """Why a SAC policy can stand in for IBC's Langevin sampler: E_pi[alpha log pi - E] is
    minimised by pi ∝ exp(E/alpha), with value -alpha log sum_a exp(E/alpha)."""
    g = torch.Generator().manual_seed(seed)
    table = torch.randn(4, 5, generator=g, dtype=f64) * 2

    def objective(log_pi):
        pi = log_pi.exp()
        return ibc.actor_loss((pi * table).sum(-1), (pi * log_pi).sum(-1), alpha)

    optimum = torch.log_softmax(table / alpha, -1)
    expected = -alpha * torch.logsumexp(table / alpha, -1).mean()
    torch.testing.assert_close(objective(optimum), expected, rtol=1e-12, atol=1e-12)
    for _ in range(5):
        # a policy 30% away from the optimum: the objective rises by alpha KL(other || optimum) > 0
        mixture = 0.7 * optimum.exp() + 0.3 * torch.softmax(
            torch.randn(4, 5, generator=g, dtype=f64), -1
        )
        assert objective(mixture.log()) > objective(optimum) + 1e-6 * alpha


# ---------------------------------------------------------------- the energy bound
def test_energy_bound_keeps_a_gradient_and_the_release_clamp_does_not():
    raw = torch.tensor([-500.0, -50.0, 0.0, 5.0, 150.0], dtype=f64, requires_grad=True)
    soft = ibc.clip_energy(raw, 100.0)
    assert (soft.abs() < 100).all()
    assert abs(soft[3].item() - 5.0) < 5e-3  # nearly the identity well inside the bound
    (grad,) = torch.autograd.grad(soft.sum(), raw)
    assert (grad > 0).all()
    hard = ibc.clip_energy(raw, 100.0, hard=True)
    assert hard.tolist() == [-100.0, -50.0, 0.0, 5.0, 100.0]
    (grad,) = torch.autograd.grad(hard.sum(), raw)
    assert grad.tolist() == [0.0, 1.0, 1.0, 1.0, 0.0]


# ---------------------------------------------------------------- golden float64 values
def golden_values():
    """Every loss term and diagnostic of ibc.py on a tiny fixed float64 batch."""
    values = {}
    actor, net, batch, bounds = tiny_setup(seed=0)
    for name, extra in (
        ("paper", ["--gp-target", "0.001"]),
        (
            "release",
            [
                "--gp-target",
                "0.001",
                "--uniform-from-batch",
                "--hard-energy-clip",
                "--energy-clip",
                "0.055",
            ],
        ),
    ):
        args = tiny_args(*extra)
        terms, diag = ibc.energy_loss_terms(
            net, actor, batch, bounds, args, torch.Generator().manual_seed(1)
        )
        values.update({f"energy_{name}/{k}": v.item() for k, v in {**terms, **diag}.items()})
    loss, logp = ibc.policy_loss_terms(
        actor, net, batch["observations"], 0.1, tiny_args(), torch.Generator().manual_seed(2)
    )
    values.update({"actor/loss": loss.item(), "actor/entropy": -logp.mean().item()})
    values["alpha/loss"] = ibc.alpha_loss(torch.tensor(math.log(0.2), dtype=f64), logp, -2.0).item()
    return values


def test_golden_values():
    values = golden_values()
    if os.environ.get("REGENERATE_GOLDEN"):
        os.makedirs(os.path.dirname(GOLDEN), exist_ok=True)
        with open(GOLDEN, "w") as f:
            json.dump(
                {
                    "regenerate": "REGENERATE_GOLDEN=1 pytest tests/test_ibc.py -k golden",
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
    assert (
        golden["energy_paper/gradient_penalty"] > 0
        and golden["energy_release/gradient_penalty"] > 0
    )


# ---------------------------------------------------------------- script-specific runs
METRICS = (
    "losses/info_nce", "losses/gradient_penalty", "losses/energy_total", "losses/actor",
    "values/energy_expert", "values/energy_policy", "values/energy_uniform",
    "values/energy_contrast", "values/grad_inf_norm", "charts/nce_accuracy", "charts/entropy",
    "charts/alpha", "charts/actor_grad_norm", "charts/energy_grad_norm",
    "diagnostics/heldout_policy_nll",
)  # fmt: skip


def smoke_args(files, out, cache, *extra):
    return ibc.parse_args(argv("ibc", files, out, cache, *extra))


def test_smoke_default_flags_logs_every_term(hopper_files, tmp_path):
    metrics = ibc.main(
        smoke_args(hopper_files, tmp_path / "runs", tmp_path / "cache", "--total-steps", "20")
    )
    for key in METRICS:
        assert np.isfinite(metrics[key]), key
    assert metrics["charts/alpha"] == pytest.approx(0.1)
    assert 0 <= metrics["charts/nce_accuracy"] <= 1


SMOKE_BRANCHES = [
    (
        "release options",
        ["--auto-alpha", "--uniform-from-batch", "--hard-energy-clip", "--grad-clip", "0"],
    ),
    ("no gradient penalty", ["--gp-weight", "0"]),
    ("uniform negatives only", ["--num-policy-negatives", "0"]),
    ("policy negatives only", ["--num-policy-negatives", "2", "--num-uniform-negatives", "0"]),
]


@pytest.mark.parametrize("name,extra", SMOKE_BRANCHES, ids=[name for name, _ in SMOKE_BRANCHES])
def test_smoke_non_default_branches(hopper_files, tmp_path, name, extra):
    metrics = ibc.main(
        smoke_args(hopper_files, tmp_path, tmp_path / "cache", "--total-steps", "20", *extra)
    )
    losses = {k: v for k, v in metrics.items() if k.startswith("losses/")}
    assert losses and all(np.isfinite(v) for v in losses.values()), losses
    if "--auto-alpha" in extra:
        assert np.isfinite(metrics["losses/alpha"]) and metrics["charts/alpha"] != pytest.approx(
            0.2, abs=1e-9
        )
    if "--gp-weight" in extra:
        assert "losses/gradient_penalty" not in metrics
    if (
        "--num-policy-negatives" in extra
        and "0" == extra[extra.index("--num-policy-negatives") + 1]
    ):
        assert "values/energy_policy" not in metrics
    if "--num-uniform-negatives" in extra:
        assert "values/energy_uniform" not in metrics


def test_train_step_is_the_actor_step_then_the_energy_step_on_a_fresh_batch(
    hopper_files, tmp_path, monkeypatch
):
    """The release's order: the actor (SAC on the energy) first; then the energy step, on a new
    expert batch, with its policy negatives drawn from the actor just updated."""
    args = smoke_args(hopper_files, tmp_path, tmp_path / "cache")
    run = ibc.setup(args)
    initial = [p.detach().clone() for p in run.actor.parameters()]
    calls = []
    policy_loss_terms, energy_loss_terms = ibc.policy_loss_terms, ibc.energy_loss_terms

    def actor_step(actor, net, obs, *a, **k):
        calls.append(("actor", obs.clone(), [p.detach().clone() for p in actor.parameters()]))
        return policy_loss_terms(actor, net, obs, *a, **k)

    def energy_step(net, actor, batch, *a, **k):
        calls.append(
            (
                "energy",
                batch["observations"].clone(),
                [p.detach().clone() for p in actor.parameters()],
            )
        )
        return energy_loss_terms(net, actor, batch, *a, **k)

    monkeypatch.setattr(ibc, "policy_loss_terms", actor_step)
    monkeypatch.setattr(ibc, "energy_loss_terms", energy_step)
    ibc.train_step(run, args, common.RunningMeans(0))
    assert [c[0] for c in calls] == ["actor", "energy"]
    (_, actor_obs, before), (_, energy_obs, after) = calls
    assert not torch.equal(actor_obs, energy_obs)  # a fresh batch
    assert all(torch.equal(a, b) for a, b in zip(initial, before))
    # negatives from the updated policy
    assert not all(torch.equal(a, b) for a, b in zip(initial, after))


def test_dataset_flag_is_ignored_and_says_so(hopper_files, tmp_path, capsys):
    with pytest.raises(SystemExit):
        ibc.parse_args(["--help"])
    assert "ignored: IBC learns from the expert trajectories only" in " ".join(
        capsys.readouterr().out.split()
    )
    a = ibc.main(
        smoke_args(hopper_files, tmp_path / "a", tmp_path / "cache", "--total-steps", "10")
    )
    b = ibc.main(smoke_args(hopper_files, tmp_path / "b", tmp_path / "cache", "--total-steps", "10",
                            "--dataset", "/nonexistent/never-read.hdf5"))  # fmt: skip
    a.pop("charts/updates_per_second"), b.pop("charts/updates_per_second")
    assert a == b


def test_no_negatives_is_a_one_line_error(capsys):
    with pytest.raises(SystemExit) as exit_:
        ibc.parse_args(["--num-policy-negatives", "0", "--num-uniform-negatives", "0"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "at least one negative" in err
