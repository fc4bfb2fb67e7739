"""bc.py: the tanh-Normal likelihood. The runs themselves (smoke, determinism, resume, bad
flags, benchmark) are checked for every script by tests/test_scripts.py."""

import os

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import bc

# flags that make a run of a few dozen steps take seconds (tests/test_scripts.py)
TINY_FLAGS = ["--batch-size", "32"]

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------- loss math
@settings(max_examples=25)
@given(st.integers(0, 2**31 - 1), st.integers(1, 8))
def test_log_prob_matches_torch_distributions(seed, batch):
    """Our closed form of the tanh-Normal density vs torch's TransformedDistribution."""
    torch.manual_seed(seed)
    actor = bc.Actor(5, 2, hidden=16).double()
    obs = torch.randn(batch, 5, dtype=torch.float64)
    action = torch.rand(batch, 2, dtype=torch.float64) * 1.98 - 0.99
    mean, log_std = actor(obs)
    reference = (
        torch.distributions.TransformedDistribution(
            torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform()]
        )
        .log_prob(action)
        .sum(-1)
    )
    torch.testing.assert_close(actor.log_prob(obs, action), reference, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(
        bc.bc_loss(actor, obs, action), -reference.mean(), rtol=1e-9, atol=1e-9
    )


def test_sample_log_prob_is_the_density_of_the_sample():
    torch.manual_seed(0)
    actor = bc.Actor(5, 3, hidden=32).double()
    obs = torch.randn(64, 5, dtype=torch.float64)
    action, logp = actor.sample(obs, torch.Generator().manual_seed(1))
    assert action.abs().max() < 1
    torch.testing.assert_close(logp, actor.log_prob(obs, action), rtol=1e-6, atol=1e-6)


def test_log_std_is_bounded_and_bound_actions_are_finite():
    actor = bc.Actor(3, 2, hidden=8)
    with torch.no_grad():
        actor.head.bias.fill_(1e4)
    _, log_std = actor(torch.zeros(4, 3))
    assert (log_std <= bc.LOG_STD_MAX).all() and (log_std >= bc.LOG_STD_MIN).all()
    assert torch.isfinite(actor.log_prob(torch.zeros(4, 3), torch.ones(4, 2))).all()


def test_nll_minimum_is_at_the_expert_action():
    """Training on one (s, a) pair drives the deterministic action to a."""
    torch.manual_seed(0)
    actor = bc.Actor(4, 2, hidden=32)
    opt = torch.optim.Adam(actor.parameters(), lr=3e-3)
    obs, target = torch.randn(1, 4), torch.tensor([[0.5, -0.3]])
    for _ in range(400):
        loss = bc.bc_loss(actor, obs, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    torch.testing.assert_close(actor.act(obs), target, atol=1e-2, rtol=0)


def test_actor_std_range_and_mean_clip_are_the_releases():
    """The authors' release bounds the std to [1e-3, 3] (a fresh policy starts at
    sqrt(3e-3) ~ 0.055) and clips the pre-tanh mean at atanh(1 - 1e-6); the log-std bound stays
    soft (a gradient at the edge)."""
    actor = bc.Actor(3, 2, hidden=8)
    obs = torch.zeros(4, 3)
    with torch.no_grad():
        actor.head.weight.zero_()
        actor.head.bias.zero_()
    mean, log_std = actor(obs)
    torch.testing.assert_close(log_std.exp(), torch.full((4, 2), 3e-3**0.5))
    for sign in (1.0, -1.0):
        with torch.no_grad():
            actor.head.bias.fill_(sign * 20.0)  # far beyond both bounds
        mean, log_std = actor(obs)
        assert torch.allclose(mean, torch.full_like(mean, sign * bc.MEAN_BOUND))
        # float32 tanh of the clipped mean is still inside (-1, 1)
        assert (actor.act(obs).abs() < 1).all()
        torch.testing.assert_close(
            log_std.exp(), torch.full((4, 2), 3.0 if sign > 0 else 1e-3), rtol=1e-5, atol=0
        )
    assert bc.MEAN_BOUND == pytest.approx(7.2543, abs=1e-4)
    actor.head.bias.data[2:].fill_(3.0)  # log-std head saturated, but not dead
    log_std = actor(obs)[1]
    log_std.sum().backward()
    assert (actor.head.bias.grad[2:] > 0).all()
