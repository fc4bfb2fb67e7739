"""recoil.py: every critic term and the AWR loss against independent float64 (numpy)
computations, the relation of RECOIL's critic to i-RMIRL's (eq. 3), the absorbing state,
golden values and in-process runs of the non-default branches. The run contract (smoke,
determinism, resume, shared flags, benchmark) is tests/test_scripts.py's.

Golden values (tests/golden/recoil.json) are regenerated, after a deliberate change of
the math, with:

    REGENERATE_GOLDEN=1 pytest tests/test_recoil.py -k golden
"""

import json
import os

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_scripts import argv

import common
import irmirl
import recoil

# flags that make a run of a few dozen steps take seconds (tests/test_scripts.py)
TINY_FLAGS = ["--batch-size", "32"]

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GOLDEN = os.path.join(ROOT, "tests", "golden", "recoil.json")
f64 = torch.float64
OBS_DIM, ACT_DIM, N = 3, 2, 8


def tiny_args(*extra):
    return recoil.parse_args(["--env", "hopper", *extra])


def tiny_setup(seed=0, absorbing=True, heads=2, terminal_rows=True):
    """float64 actor, critic (obs + the absorbing flag), target critic, and an expert batch and
    an offline batch. With `terminal_rows` the offline batch holds one env termination (row 1)
    and one absorbing row (row 2, state and action 0 as recoil.add_absorbing_rows makes them)."""
    torch.manual_seed(seed)
    actor = recoil.Actor(OBS_DIM, ACT_DIM).double()
    critic = recoil.Critic(OBS_DIM + int(absorbing), ACT_DIM, heads).double()
    target = recoil.Critic(OBS_DIM + int(absorbing), ACT_DIM, heads).double()

    def batch():
        return {
            "observations": torch.randn(N, OBS_DIM, dtype=f64),
            "actions": torch.rand(N, ACT_DIM, dtype=f64) * 1.8 - 0.9,
            "next_observations": torch.randn(N, OBS_DIM, dtype=f64),
            "terminals": torch.zeros(N, dtype=f64),
            "absorbing": torch.zeros(N, dtype=f64),
        }

    expert, offline = batch(), batch()
    if terminal_rows:
        offline["terminals"][1] = 1
        for k in ("observations", "actions", "next_observations"):
            offline[k][2] = 0
        offline["terminals"][2] = offline["absorbing"][2] = 1
    return actor, critic, target, expert, offline


def np_(t):
    return t.detach().numpy().astype(np.float64)


def wide_np(obs, flag):
    """The critic's state input written out: [s, 0] for a real state, [0, ..., 0, 1]
    for the absorbing one."""
    obs, flag = np_(obs), np_(flag)
    return np.concatenate([np.where(flag[:, None] == 1, 0.0, obs), flag[:, None]], 1)


def q_np(critic, obs, act):
    with torch.no_grad():
        return np_(critic(torch.as_tensor(obs), act))


# ---------------------------------------------------------------- the critic's terms, one by one
@given(
    seed=st.integers(0, 10_000),
    heads=st.integers(1, 3),
    n=st.integers(1, 9),
    gamma=st.floats(0.5, 0.999),
)
@settings(max_examples=40)
def test_each_critic_term_matches_float64_numpy(seed, heads, n, gamma):
    g = torch.Generator().manual_seed(seed)
    q_e, q_pi, q_td = (torch.randn(heads, n, generator=g, dtype=f64) * 300 for _ in range(3))
    v = torch.randn(n, generator=g, dtype=f64) * 300
    d = (torch.rand(n, generator=g) < 0.3).double()
    e, p, t, v_, d_ = np_(q_e), np_(q_pi), np_(q_td), np_(v), np_(d)
    # per head means, then the head average
    assert recoil.contrastive_loss(q_e, q_pi).item() == pytest.approx(
        np.mean(p.mean(1) - e.mean(1)), rel=1e-12
    )
    y = gamma * (1 - d_) * v_
    torch.testing.assert_close(
        recoil.td_target(v, d, gamma), torch.as_tensor(y), rtol=1e-14, atol=1e-12
    )
    assert recoil.td_loss(q_td, torch.as_tensor(y)).item() == pytest.approx(
        np.mean((t - y) ** 2), rel=1e-12
    )
    assert recoil.expert_target_loss(q_e, 200.0).item() == pytest.approx(
        np.mean((e - 200) ** 2), rel=1e-12
    )
    # the release's hinge is -E[min(Q, -200)]; ours is that minus the constant 200
    release_hinge = -np.mean(np.minimum(p, -200.0))
    assert recoil.q_floor_loss(q_pi, 200.0).item() == pytest.approx(
        release_hinge - 200.0, rel=1e-12, abs=1e-9
    )
    assert recoil.soft_value(q_td[0], v, 0.1).numpy() == pytest.approx(t[0] - 0.1 * v_, rel=1e-14)


def test_q_floor_has_the_release_hinge_gradient_and_is_zero_when_inactive():
    q = torch.tensor([[-500.0, -199.0, 30.0, -250.0]], dtype=f64, requires_grad=True)
    (grad,) = torch.autograd.grad(recoil.q_floor_loss(q, 200.0), q)
    q2 = q.detach().clone().requires_grad_()
    (release,) = torch.autograd.grad(-torch.minimum(q2, torch.tensor(-200.0, dtype=f64)).mean(), q2)
    torch.testing.assert_close(grad, release)
    assert grad.tolist() == [[-0.25, 0.0, 0.0, -0.25]]  # values below -200 are pushed up, linearly
    assert recoil.q_floor_loss(torch.tensor([[-199.0, 5.0]]), 200.0).item() == 0.0


def reference_critic_terms(critic, target, actor, expert, offline, args, seed):
    """The critic objective of BASELINES.md section 2 written out in numpy float64, with the
    same random draws (a' ~ pi(s') for all rows, then a~ ~ pi(s_D)) as the script."""
    torch.manual_seed(seed)
    with torch.no_grad():
        next_obs = torch.cat([expert["next_observations"], offline["next_observations"]])
        next_act, next_logp = actor.sample(next_obs)
        policy_act = actor.sample(offline["observations"])[0]
    d = np.concatenate([np_(expert["absorbing"]), np_(offline["absorbing"])])
    d_next = torch.cat([expert["terminals"], offline["terminals"]])
    v = q_np(target, wide_np(next_obs, d_next), next_act).min(0) - args.alpha * np_(next_logp)
    y = args.gamma * (1 - d) * v
    q_e = q_np(critic, wide_np(expert["observations"], expert["absorbing"]), expert["actions"])
    q_d = q_np(critic, wide_np(offline["observations"], offline["absorbing"]), offline["actions"])
    q_pi = q_np(critic, wide_np(offline["observations"], offline["absorbing"]), policy_act)
    terms = {
        "contrastive": np.mean(q_pi.mean(1) - q_e.mean(1)),
        "td": np.mean((np.concatenate([q_e, q_d], 1) - y) ** 2),
        "expert_target": np.mean((q_e - args.expert_target) ** 2),
        "q_floor": -np.mean(np.minimum(q_pi, -args.q_floor)) - args.q_floor,
    }
    beta = args.td_weight
    terms["critic_total"] = (
        (1 - beta) * terms["contrastive"]
        + beta * terms["td"]
        + args.expert_target_weight * terms["expert_target"]
        + args.q_floor_weight * terms["q_floor"]
    )
    return terms, {"y": y, "q_pi": q_pi, "policy_act": policy_act}


# --q-floor / --expert-target of the size of a random network's Q, so both terms are active
SMALL_TARGETS = ("--q-floor", "0.02", "--expert-target", "0.5")


@pytest.mark.parametrize("beta", ["0.8", "0.3", "0", "1"])
def test_critic_loss_terms_match_the_float64_reference(beta):
    actor, critic, target, expert, offline = tiny_setup()
    args = tiny_args("--td-weight", beta, *SMALL_TARGETS)
    torch.manual_seed(7)
    terms, diag = recoil.critic_loss_terms(critic, target, actor, expert, offline, args)
    ref, extra = reference_critic_terms(critic, target, actor, expert, offline, args, seed=7)
    assert (extra["q_pi"] < -0.02).any() and (extra["q_pi"] > -0.02).any(), (
        "the hinge should be partly active"
    )
    assert set(terms) == set(ref)
    for k, v in ref.items():
        assert terms[k].item() == pytest.approx(v, rel=1e-10, abs=1e-13), k
    assert extra["y"][N + 2] == 0.0  # the absorbing row's target


def test_critic_gradient_reaches_the_online_critic_only():
    actor, critic, target, expert, offline = tiny_setup()
    args = tiny_args(*SMALL_TARGETS)
    torch.manual_seed(3)
    terms, _ = recoil.critic_loss_terms(critic, target, actor, expert, offline, args)
    terms["critic_total"].backward()
    # V(s') and the policy actions are constants: no gradient into the target critic or the actor
    assert all(p.grad is None for p in list(target.parameters()) + list(actor.parameters()))
    # and the online Q is not clipped: every critic parameter gets a gradient
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in critic.parameters())


def test_target_clip_acts_on_the_target_values_only():
    actor, critic, target, expert, offline = tiny_setup()
    with torch.no_grad():  # online and target values far beyond the clip
        for net in (critic, target):
            net.layers[-1].bias.add_(50.0)
    args = tiny_args("--q-clip", "10")
    torch.manual_seed(1)
    terms, diag = recoil.critic_loss_terms(critic, target, actor, expert, offline, args)
    assert diag["values/q_expert"].item() > 40  # the online Q is left as it is
    torch.manual_seed(1)
    with torch.no_grad():
        next_obs = torch.cat([expert["next_observations"], offline["next_observations"]])
        next_act, next_logp = actor.sample(next_obs)
    v = np.full(2 * N, 10.0) - 0.1 * np_(next_logp)  # every target value clipped to 10
    assert diag["values/v_next"].item() == pytest.approx(v.mean(), rel=1e-12)
    grads = torch.autograd.grad(terms["critic_total"], list(critic.parameters()))
    assert all(g.abs().sum() > 0 for g in grads)


def test_absorbing_rows_are_one_point_and_terminal_next_states_bootstrap_from_it():
    actor, critic, target, expert, offline = tiny_setup()
    args = tiny_args()
    d = offline["absorbing"]
    x = recoil.critic_obs(offline["observations"] + 5, d, args)  # any state behind the flag
    assert x[2].tolist() == [0.0, 0.0, 0.0, 1.0]
    real = torch.cat([offline["observations"] + 5, torch.zeros(N, 1, dtype=f64)], 1)
    assert torch.equal(x[d == 0], real[d == 0])
    # a terminal row's V(s') sees the absorbing state, whatever s' is (only
    # a' ~ pi(s') depends on it)
    moved = {k: v.clone() for k, v in offline.items()}
    moved["next_observations"][1] += 3.0
    with torch.no_grad():
        a = torch.zeros(N, ACT_DIM, dtype=f64)
        q0 = target(recoil.critic_obs(offline["next_observations"], offline["terminals"], args), a)
        q1 = target(recoil.critic_obs(moved["next_observations"], moved["terminals"], args), a)
    assert torch.equal(q0[:, 1], q1[:, 1]) and torch.equal(q0[:, 2], q1[:, 2])
    # without the absorbing state the critic input is the bare state and terminals are unused
    plain = tiny_args("--no-absorbing")
    assert torch.equal(
        recoil.critic_obs(offline["observations"], d, plain), offline["observations"]
    )


def test_critic_loss_without_absorbing_state_ignores_terminals():
    actor, critic, target, expert, offline = tiny_setup(absorbing=False, terminal_rows=False)
    args = tiny_args("--no-absorbing", *SMALL_TARGETS)
    flagged = {k: v.clone() for k, v in offline.items()}
    flagged["terminals"][:3] = 1
    torch.manual_seed(2)
    a = recoil.critic_loss_terms(critic, target, actor, expert, offline, args)[0]["critic_total"]
    torch.manual_seed(2)
    b = recoil.critic_loss_terms(critic, target, actor, expert, flagged, args)[0]["critic_total"]
    assert a.item() == b.item()


def test_gradient_penalty_is_the_hinge_on_interpolates_of_expert_and_policy_pairs():
    actor, critic, target, expert, offline = tiny_setup()
    args = tiny_args("--gp-weight", "10", "--gp-target", "0.005", *SMALL_TARGETS)
    torch.manual_seed(4)
    terms, diag = recoil.critic_loss_terms(critic, target, actor, expert, offline, args)
    ref, extra = reference_critic_terms(critic, target, actor, expert, offline, args, seed=4)
    u = torch.rand(N, 1, dtype=f64)  # the script's next draw after its two policy samples
    x_e = torch.as_tensor(wide_np(expert["observations"], expert["absorbing"]))
    x_d = torch.as_tensor(wide_np(offline["observations"], offline["absorbing"]))
    obs = (u * x_e + (1 - u) * x_d).requires_grad_()
    act = (u * expert["actions"] + (1 - u) * extra["policy_act"]).requires_grad_()
    norms = []
    for h in range(2):  # each head's own input gradient, L-inf over state, flag and action
        go, ga = torch.autograd.grad(critic(obs, act)[h].sum(), (obs, act))
        norms.append(np.abs(np_(torch.cat([go, ga], 1))).max(1))
    gp = np.mean(np.maximum(np.stack(norms) - 0.005, 0) ** 2)
    assert gp > 0
    assert terms["gradient_penalty"].item() == pytest.approx(gp, rel=1e-10)
    assert terms["critic_total"].item() == pytest.approx(ref["critic_total"] + 10 * gp, rel=1e-10)
    assert diag["values/grad_inf_norm"].item() == pytest.approx(np.mean(norms), rel=1e-10)
    # the penalty is differentiated through (double backward)
    grads = torch.autograd.grad(
        terms["gradient_penalty"], list(critic.parameters()), allow_unused=True
    )
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


# ---------------------------------------------------------------- RECOIL <-> i-RMIRL (eq. 3)
@given(seed=st.integers(0, 10_000), beta=st.floats(0.0, 0.99), gamma=st.floats(0.5, 0.999))
@settings(max_examples=40)
def test_recoil_critic_is_eq3_with_policy_actions_at_suboptimal_states_weighted_1_minus_beta(
    seed, beta, gamma
):
    """(1 - beta) contrast + beta TD = (1 - beta) x [eq. 3 with TD weight beta / (1 - beta)], where
    i-RMIRL's learner pairs are RECOIL's policy actions at suboptimal states and D^mix = E u D."""
    g = torch.Generator().manual_seed(seed)
    q_e, q_pi, q_td = (torch.randn(2, 7, generator=g, dtype=f64) * 50 for _ in range(3))
    v = torch.randn(7, generator=g, dtype=f64) * 50
    ours = (1 - beta) * recoil.contrastive_loss(q_e, q_pi) + beta * recoil.td_loss(
        q_td, recoil.td_target(v, torch.zeros(7, dtype=f64), gamma)
    )
    eq3 = irmirl.contrastive_loss(q_e, q_pi) + irmirl.td_regulariser(
        q_td, v, gamma, beta / (1 - beta)
    )
    torch.testing.assert_close(ours, (1 - beta) * eq3, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("beta", [0.8, 0.5, 0.1])
def test_recoil_and_irmirl_objectives_agree_on_the_same_batch(beta):
    """The script's whole critic loss, l2 and hinge off, against i-RMIRL's own eq. 3 functions
    evaluated with the same networks and random draws on the same (non-terminal) batch."""
    actor, critic, target, expert, offline = tiny_setup(terminal_rows=False)
    args = tiny_args(
        "--td-weight", str(beta), "--expert-target-weight", "0", "--q-floor-weight", "0"
    )
    torch.manual_seed(11)
    terms, _ = recoil.critic_loss_terms(critic, target, actor, expert, offline, args)
    torch.manual_seed(11)
    zero = torch.zeros(N, dtype=f64)
    with torch.no_grad():
        next_obs = torch.cat([expert["next_observations"], offline["next_observations"]])
        next_act, next_logp = actor.sample(next_obs)
        # RECOIL's learner: pi at suboptimal states
        policy_act = actor.sample(offline["observations"])[0]
        q_next = (
            target(recoil.critic_obs(next_obs, torch.cat([zero, zero]), args), next_act)
            .min(0)
            .values
        )
        v_next = irmirl.soft_value(q_next, next_logp, args.alpha)
    s_e = recoil.critic_obs(expert["observations"], zero, args)
    s_d = recoil.critic_obs(offline["observations"], zero, args)
    q_e, q_d, q_pi = (
        critic(s_e, expert["actions"]),
        critic(s_d, offline["actions"]),
        critic(s_d, policy_act),
    )
    eq3 = irmirl.contrastive_loss(q_e, q_pi) + irmirl.td_regulariser(
        torch.cat([q_e, q_d], 1), v_next, args.gamma, beta / (1 - beta)
    )
    torch.testing.assert_close(terms["critic_total"], (1 - beta) * eq3, rtol=1e-12, atol=1e-14)
    params = list(critic.parameters())
    for a, b in zip(
        torch.autograd.grad(terms["critic_total"], params),
        torch.autograd.grad((1 - beta) * eq3, params),
    ):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-14)


# ---------------------------------------------------------------- AWR (eq. 17)
@given(seed=st.integers(0, 10_000), alpha=st.floats(0.05, 2.0), cap=st.floats(1.5, 1e4))
@settings(max_examples=40)
def test_awr_weights_are_clipped_exponentiated_advantages(seed, alpha, cap):
    g = torch.Generator().manual_seed(seed)
    q, v = torch.randn(2, 30, generator=g, dtype=f64) * 3
    w = recoil.awr_weights(q, v, alpha, cap)
    ref = np.minimum(np.exp((np_(q) - np_(v)) / alpha), cap)
    np.testing.assert_allclose(np_(w), ref, rtol=1e-12)
    assert (np_(w) <= cap).all()


def test_awr_weights_overflow_to_exactly_the_cap():
    w = recoil.awr_weights(torch.tensor([1e4, 0.0, -1e4]), torch.zeros(3), 0.1, 100.0)
    assert w.tolist() == [100.0, 1.0, 0.0]


def test_awr_loss_weights_are_constants_and_absorbing_rows_are_dropped():
    logp = torch.tensor([-1.0, -2.0, 0.5, -0.3], dtype=f64, requires_grad=True)
    w = torch.tensor([2.0, 100.0, 0.5, 7.0], dtype=f64, requires_grad=True)
    keep = torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=f64)
    loss = recoil.awr_loss(w, logp, keep)
    assert loss.item() == pytest.approx(-(2 * -1 + 100 * -2 + 0.5 * 0.5) / 3, rel=1e-14)
    g_logp, g_w = torch.autograd.grad(loss, (logp, w), allow_unused=True)
    assert g_w is None  # no gradient through the weights
    assert g_logp.tolist() == pytest.approx([-2 / 3, -100 / 3, -0.5 / 3, 0.0], rel=1e-14)


def test_noisy_actions_touch_only_the_chosen_rows_and_stay_in_the_batch_range():
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(128, 3, generator=g, dtype=f64) * 1.6 - 0.8
    noisy, mask = recoil.noisy_actions(actions, 0.1, 0.5, torch.Generator().manual_seed(1))
    changed = (noisy != actions).any(1)
    assert mask.sum().item() == 64 and torch.equal(changed, mask.bool())  # 64 of 128 rows, all dims
    # the release's scalar batch range
    assert noisy.min() >= actions.min() and noisy.max() <= actions.max()
    assert recoil.noisy_actions(actions, 0.1, 0.0)[1].sum().item() == 0
    # the noise is N(0, 0.1^2) per dimension (a wide range so the clip almost never binds)
    wide = torch.zeros(20_000, 3, dtype=f64)
    wide[0], wide[1] = -1.0, 1.0
    noisy, mask = recoil.noisy_actions(wide, 0.1, 0.5, torch.Generator().manual_seed(2))
    delta = np_(noisy - wide)[np_(mask) == 1][2:]
    assert abs(delta.std() - 0.1) < 0.003 and abs(delta.mean()) < 0.002


def reference_policy_loss(actor, critic, expert, offline, args, seed, gen_seed):
    """Eq. 17 with the release's weights written out in numpy float64: the noise of
    noisy_actions' draws (randperm, then randn, from the generator), one a ~ pi(s) for V."""
    n = offline["observations"].shape[0]
    gen = torch.Generator().manual_seed(gen_seed)
    rows = torch.randperm(n, generator=gen)[: int(args.noise_fraction * n)].numpy()
    noise = torch.randn(len(rows), ACT_DIM, generator=gen, dtype=f64).numpy()
    a_d = np_(offline["actions"]).copy()
    a_d[rows] = np.clip(a_d[rows] + args.action_noise * noise, a_d.min(), a_d.max())
    act = torch.as_tensor(np.concatenate([np_(expert["actions"]), a_d]))
    obs = torch.cat([expert["observations"], offline["observations"]])
    torch.manual_seed(seed)
    with torch.no_grad():
        pi_act = actor.sample(obs)[0]
    flag0 = np.concatenate([np_(obs), np.zeros((2 * n, 1))], 1)  # the AWR critic input: flag 0
    adv = q_np(critic, flag0, act).min(0) - q_np(critic, flag0, pi_act).min(0)  # V(s): no entropy
    w = np.minimum(np.exp(adv / args.alpha), args.awr_weight_cap)
    keep = 1 - np.concatenate([np_(expert["absorbing"]), np_(offline["absorbing"])])
    loss = -(torch.as_tensor(w * keep) * actor.log_prob(obs, act)).sum() / keep.sum()
    return loss, w, keep, act


@pytest.mark.parametrize("cap", ["100", "1.5"])
def test_policy_loss_matches_the_float64_reference_and_its_gradient(cap):
    actor, critic, target, expert, offline = tiny_setup()
    with torch.no_grad():  # advantages of a few units, so weights exp(adv / 0.1) reach the cap
        critic.layers[-1].weight.mul_(100)
    args = tiny_args("--awr-weight-cap", cap)
    torch.manual_seed(5)
    loss, stats = recoil.policy_loss_terms(
        actor, critic, expert, offline, args, torch.Generator().manual_seed(9)
    )
    ref, w, keep, _ = reference_policy_loss(
        actor, critic, expert, offline, args, seed=5, gen_seed=9
    )
    clipped = (w == float(cap)) & (keep == 1)
    assert clipped.any() and (~clipped & (keep == 1)).any()  # some rows at the cap, some below
    assert loss.item() == pytest.approx(ref.item(), rel=1e-10)
    assert stats["awr/clipped_fraction"].item() == pytest.approx(
        clipped.sum() / keep.sum(), rel=1e-12
    )
    assert stats["awr/weight_mean"].item() == pytest.approx(
        (w * keep).sum() / keep.sum(), rel=1e-10
    )
    # the actor's gradient is that of -E[w log pi(a|s)] with w constant:
    # nothing flows through V's sample
    params = list(actor.parameters())
    for a, b in zip(torch.autograd.grad(loss, params), torch.autograd.grad(ref, params)):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
    assert all(p.grad is None for p in critic.parameters())


def test_policy_loss_regresses_onto_expert_actions_and_noisy_offline_actions(monkeypatch):
    actor, critic, target, expert, offline = tiny_setup()
    seen = []
    original = actor.log_prob
    monkeypatch.setattr(
        actor, "log_prob", lambda obs, act: seen.append((obs, act)) or original(obs, act)
    )
    args = tiny_args()
    recoil.policy_loss_terms(actor, critic, expert, offline, args, torch.Generator().manual_seed(3))
    ((obs, act),) = seen
    assert torch.equal(obs, torch.cat([expert["observations"], offline["observations"]]))
    assert torch.equal(act[:N], expert["actions"])  # expert actions get no noise
    changed = (act[N:] != offline["actions"]).any(1)
    assert changed.sum().item() == N // 2  # half of the offline rows, dataset actions + noise
    assert ((act[N:] - offline["actions"]).abs().max() < 0.6).item()


# ---------------------------------------------------------------- one iteration
def test_train_step_critic_then_awr_on_the_updated_critic_then_polyak(
    hopper_files, tmp_path, monkeypatch
):
    args = recoil.parse_args(argv("recoil", hopper_files, tmp_path, tmp_path / "cache"))
    run = recoil.setup(args)
    seen = {}
    original = recoil.policy_loss_terms

    def spy(actor, critic, *a, **k):
        seen["critic_at_actor_step"] = [p.detach().clone() for p in critic.parameters()]
        return original(actor, critic, *a, **k)

    monkeypatch.setattr(recoil, "policy_loss_terms", spy)
    nets = {"critic": run.critic, "target": run.critic_target, "actor": run.actor}
    before = {k: [p.detach().clone() for p in m.parameters()] for k, m in nets.items()}
    recoil.train_step(run, args, common.RunningMeans(0))
    after = [p.detach() for p in run.critic.parameters()]
    # the critic stepped...
    assert all(not torch.equal(a, b) for a, b in zip(after, before["critic"]))
    # ...before the AWR step
    assert all(torch.equal(a, b) for a, b in zip(after, seen["critic_at_actor_step"]))
    assert any(not torch.equal(a, b) for a, b in zip(run.actor.parameters(), before["actor"]))
    for new, old, online in zip(run.critic_target.parameters(), before["target"], after):
        # Polyak, rate tau
        torch.testing.assert_close(new, old + args.tau * (online - old), rtol=1e-6, atol=1e-7)


def test_train_step_draws_the_expert_batch_from_e_and_the_offline_batch_from_d(
    hopper_files, tmp_path, monkeypatch
):
    """Eq. 3 / the release: the critic's expert term and the AWR expert rows read E (the expert
    trajectories) and the suboptimal terms read D (offline + expert rows); swapped sources would
    push Q up on suboptimal pairs. D holds E, so a D batch must also hold rows that are not E's."""
    args = recoil.parse_args(argv("recoil", hopper_files, tmp_path, tmp_path / "cache"))
    run = recoil.setup(args)
    seen = []
    critic_loss_terms, policy_loss_terms = recoil.critic_loss_terms, recoil.policy_loss_terms

    def critic_spy(critic, target, actor, expert, offline, *a, **k):
        seen.append(("critic", expert, offline))
        return critic_loss_terms(critic, target, actor, expert, offline, *a, **k)

    def actor_spy(actor, critic, expert, offline, *a, **k):
        seen.append(("actor", expert, offline))
        return policy_loss_terms(actor, critic, expert, offline, *a, **k)

    monkeypatch.setattr(recoil, "critic_loss_terms", critic_spy)
    monkeypatch.setattr(recoil, "policy_loss_terms", actor_spy)
    recoil.train_step(run, args, common.RunningMeans(0))

    def rows_in(batch, data):  # per batch row: is it a (state, action, next state) row of `data`?
        keys = ("observations", "actions", "next_observations")
        row, pool = (torch.cat([d[k] for k in keys], 1) for d in (batch, data))
        return (row[:, None] == pool[None]).all(-1).any(1)

    assert [name for name, _, _ in seen] == ["critic", "actor"]
    for name, expert, offline in seen:
        assert rows_in(expert, run.expert).all(), f"{name} step: expert batch rows outside E"
        assert rows_in(offline, run.offline).all(), f"{name} step: offline batch rows outside D"
        assert not rows_in(offline, run.expert).all(), (
            f"{name} step: offline batch drawn from E only"
        )


def test_optimizer_step_clips_the_gradient_norm():
    w = torch.nn.Parameter(torch.zeros(4))
    opt = torch.optim.SGD([w], lr=1.0)
    common.optimizer_step(
        opt, (torch.tensor([300.0, 400.0, 0.0, 0.0]) * w).sum(), [w], max_grad_norm=5.0
    )
    torch.testing.assert_close(w.detach(), torch.tensor([-3.0, -4.0, 0.0, 0.0]))  # norm 500 -> 5
    common.optimizer_step(
        opt, (torch.tensor([3.0, 0.0, 0.0, 0.0]) * w).sum(), [w], max_grad_norm=0.0
    )
    torch.testing.assert_close(w.detach(), torch.tensor([-6.0, -4.0, 0.0, 0.0]))  # 0 = off


# ---------------------------------------------------------------- data
def test_setup_builds_d_with_expert_rows_and_one_absorbing_row_per_termination(
    hopper_files, tmp_path
):
    args = recoil.parse_args(argv("recoil", hopper_files, tmp_path, tmp_path / "cache"))
    run = recoil.setup(args)
    subopt = common.load_dataset("hopper", hopper_files["suboptimal"])
    n_sub, n_exp = len(subopt["observations"]), run.expert["observations"].shape[0]
    n_term = int(subopt["terminals"].sum()) + int(run.expert["terminals"].sum().item())
    assert n_term > 0
    assert run.offline["observations"].shape[0] == n_sub + n_exp + n_term
    assert torch.equal(
        run.offline["observations"][n_sub : n_sub + n_exp], run.expert["observations"]
    )
    tail = {k: v[n_sub + n_exp :] for k, v in run.offline.items()}
    assert (
        (tail["absorbing"] == 1).all()
        and (tail["terminals"] == 1).all()
        and (tail["observations"] == 0).all()
    )
    assert (run.offline["absorbing"][: n_sub + n_exp] == 0).all() and (
        run.expert["absorbing"] == 0
    ).all()
    assert run.critic.layers[0].weight.shape[1] == 11 + 1 + 3  # state, absorbing flag, action
    # statistics of expert + offline rows (release), the expert drawn at random with the seed
    expert_all = common.load_dataset("hopper", hopper_files["expert"])
    expert, _ = common.sample_expert_trajectories(expert_all, 10, args.seed)
    mean, std = common.obs_stats(expert, subopt)
    assert np.array_equal(run.obs_mean, mean) and np.array_equal(run.obs_std, std)
    flags = ("--no-absorbing", "--no-expert-in-offline")
    plain = recoil.setup(
        recoil.parse_args(argv("recoil", hopper_files, tmp_path, tmp_path / "c", *flags))
    )
    assert (
        plain.offline["observations"].shape[0] == n_sub
        and plain.critic.layers[0].weight.shape[1] == 14
    )


def test_defaults_are_the_paper_and_the_release():
    args = tiny_args()
    assert (args.batch_size, args.td_weight, args.alpha, args.tau, args.gamma) == (
        128,
        0.8,
        0.1,
        5e-3,
        0.99,
    )
    assert (args.awr_weight_cap, args.action_noise, args.noise_fraction) == (100.0, 0.1, 0.5)
    assert (args.expert_target, args.expert_target_weight, args.q_floor, args.q_floor_weight) == (
        200,
        1,
        200,
        1,
    )
    assert (args.gp_target, args.grad_clip, args.q_clip, args.num_q) == (100.0, 1000.0, None, 2)
    assert args.absorbing and args.expert_in_offline
    gp = {
        env: recoil.parse_args(["--env", env]).gp_weight
        for env in ("hopper", "halfcheetah", "walker2d")
    }
    assert gp == {"hopper": 0.0, "halfcheetah": 10.0, "walker2d": 0.0}
    assert recoil.parse_args(["--env", "halfcheetah", "--gp-weight", "0"]).gp_weight == 0.0


# ---------------------------------------------------------------- golden float64 values
def golden_values():
    """Every loss term and statistic of recoil.py on a tiny fixed float64 batch."""
    values = {}
    for name, extra in (
        ("release", SMALL_TARGETS),
        ("gp", ("--gp-weight", "10", "--gp-target", "0.005", *SMALL_TARGETS)),
        ("target_clip", ("--q-clip", "0.05", *SMALL_TARGETS)),
        ("no_absorbing", ("--no-absorbing", *SMALL_TARGETS)),
    ):
        absorbing = "--no-absorbing" not in extra  # without it there are no absorbing rows either
        actor, critic, target, expert, offline = tiny_setup(
            seed=0, absorbing=absorbing, terminal_rows=absorbing
        )
        torch.manual_seed(1)
        terms, diag = recoil.critic_loss_terms(
            critic, target, actor, expert, offline, tiny_args(*extra)
        )
        values.update({f"critic_{name}/{k}": v.item() for k, v in {**terms, **diag}.items()})
    actor, critic, target, expert, offline = tiny_setup(seed=0)
    with torch.no_grad():
        critic.layers[-1].weight.mul_(100)
    for name, cap in (("cap100", "100"), ("cap1.5", "1.5")):
        torch.manual_seed(2)
        loss, stats = recoil.policy_loss_terms(
            actor,
            critic,
            expert,
            offline,
            tiny_args("--awr-weight-cap", cap),
            torch.Generator().manual_seed(3),
        )
        values.update(
            {
                f"actor_{name}/loss": loss.item(),
                **{f"actor_{name}/{k}": v.item() for k, v in stats.items()},
            }
        )
    return values


def test_golden_values():
    values = golden_values()
    if os.environ.get("REGENERATE_GOLDEN"):
        os.makedirs(os.path.dirname(GOLDEN), exist_ok=True)
        with open(GOLDEN, "w") as f:
            json.dump(
                {
                    "regenerate": "REGENERATE_GOLDEN=1 pytest tests/test_recoil.py -k golden",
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
    assert golden["critic_gp/gradient_penalty"] > 0 and golden["critic_release/q_floor"] > 0
    assert 0 < golden["actor_cap1.5/awr/clipped_fraction"] < 1


# ---------------------------------------------------------------- script-specific runs
# (smoke, determinism, resume, bad shared flags, benchmark: tests/test_scripts.py, for every script)
METRICS = (
    "losses/contrastive", "losses/td", "losses/expert_target", "losses/q_floor",
    "losses/critic_total", "losses/actor", "values/q_expert", "values/q_offline", "values/q_policy",
    "values/v_next", "values/implicit_reward_expert", "values/implicit_reward_offline",
    "awr/weight_mean", "awr/clipped_fraction", "awr/advantage_mean", "charts/entropy",
    "diagnostics/reward_correlation", "diagnostics/heldout_expert_nll",
)  # fmt: skip


def run_recoil(files, out, *extra):
    return recoil.main(recoil.parse_args(argv("recoil", files, out, out / "cache", *extra)))


def run_dir(out):
    (name,) = [d for d in os.listdir(out) if d != "cache"]
    return os.path.join(out, name)


SMOKE_BRANCHES = [
    ("defaults", []),
    ("gradient penalty on", ["--gp-weight", "10", "--gp-target", "0.01"]),
    ("no absorbing state", ["--no-absorbing"]),
    ("single Q", ["--num-q", "1"]),
    ("offline data only, no clips",
     ["--no-expert-in-offline", "--grad-clip", "0", "--q-clip", "50"]),
    ("TD only", ["--td-weight", "1", "--expert-target-weight", "0", "--q-floor-weight", "0"]),
    ("contrast only, no noise", ["--td-weight", "0", "--action-noise", "0"]),
]  # fmt: skip


@pytest.mark.parametrize("name,extra", SMOKE_BRANCHES, ids=[name for name, _ in SMOKE_BRANCHES])
def test_smoke_branches_log_every_term(hopper_files, tmp_path, name, extra):
    metrics = run_recoil(hopper_files, tmp_path, "--total-steps", "20", *extra)
    for key in METRICS:
        assert np.isfinite(metrics[key]), (name, key)
    if "--gp-weight" in extra:
        assert metrics["losses/gradient_penalty"] > 0 and np.isfinite(
            metrics["values/grad_inf_norm"]
        )
    else:
        assert "losses/gradient_penalty" not in metrics
    ckpt = torch.load(os.path.join(run_dir(tmp_path), "checkpoint.pt"), weights_only=False)
    weight = ckpt["critic"]["layers.0.weight"]
    assert weight.shape[0] == (1 if "--num-q" in extra else 2)
    assert weight.shape[1] == 11 + 3 + (0 if "--no-absorbing" in extra else 1)


def test_non_finite_loss_stops_with_its_name(hopper_files, tmp_path, monkeypatch):
    monkeypatch.setattr(recoil, "td_loss", lambda q, target: torch.tensor(float("nan")))
    with pytest.raises(common.UserError, match="loss losses/td became non-finite at step 20"):
        run_recoil(hopper_files, tmp_path, "--checkpoint-every", "10")
    assert (
        torch.load(os.path.join(run_dir(tmp_path), "checkpoint.pt"), weights_only=False)["step"]
        == 10
    )


BAD_FLAGS = [
    (["--td-weight", "1.5"], "--td-weight must be in [0, 1], got 1.5"),
    (["--noise-fraction", "-0.1"], "--noise-fraction must be in [0, 1], got -0.1"),
    (["--awr-weight-cap", "0"], "--awr-weight-cap must be in (0, inf], got 0.0"),
    (["--alpha", "0"], "--alpha must be in (0, inf], got 0.0"),
    (["--batch-size", "0"], "--batch-size must be in (0, inf], got 0"),
    (["--gp-weight", "-1"], "--gp-weight must be in [0, inf], got -1.0"),
    (["--num-q", "3"], "invalid choice: 3"),
]


@pytest.mark.parametrize("flags,message", BAD_FLAGS, ids=[" ".join(f) for f, _ in BAD_FLAGS])
def test_bad_flags_are_clear_one_line_errors(flags, message, capsys):
    with pytest.raises(SystemExit) as e:
        recoil.parse_args(["--env", "hopper", *flags])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
