"""common.py's dynamics ensemble: the batched layer (common.EnsembleLinear), losses, rollouts,
pretraining, cache."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.stats
import torch
import torch.nn.functional as F
from conftest import rollout_d4rl
from hypothesis import given, settings
from hypothesis import strategies as st

import common


# ---------------------------------------------------------------- batched layer
@given(
    members=st.integers(1, 5),
    batch=st.integers(1, 9),
    n_in=st.integers(1, 7),
    n_out=st.integers(1, 6),
    seed=st.integers(0, 1000),
)
@settings(max_examples=25)
def test_ensemble_layer_equals_loop_of_independent_linear_layers(members, batch, n_in, n_out, seed):
    torch.manual_seed(seed)
    layer = common.EnsembleLinear(members, n_in, n_out).double()
    x = torch.randn(members, batch, n_in, dtype=torch.float64)
    shared = torch.randn(batch, n_in, dtype=torch.float64)
    out, out_shared = layer(x), layer(shared)
    for m in range(members):
        w, b = layer.weight[m].T, layer.bias[m, 0]  # member m as an nn.Linear would store it
        torch.testing.assert_close(out[m], F.linear(x[m], w, b), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(out_shared[m], F.linear(shared, w, b), rtol=1e-12, atol=1e-12)
    chosen = torch.tensor([members - 1, 0])[:members]
    sub = layer(x[: len(chosen)], chosen)
    for j, m in enumerate(chosen.tolist()):
        torch.testing.assert_close(
            sub[j], F.linear(x[j], layer.weight[m].T, layer.bias[m, 0]), rtol=1e-12, atol=1e-12
        )


def test_members_are_independent():
    torch.manual_seed(0)
    model = common.DynamicsEnsemble(4, 2, members=3, elites=2)
    obs, act = torch.randn(5, 4), torch.randn(5, 2)
    mean, logvar = model(obs, act)
    assert mean.shape == logvar.shape == (3, 5, 4)
    mean[1].sum().backward()
    grads = [model.layers[0].weight.grad[m].abs().sum().item() for m in range(3)]
    assert grads[1] > 0 and grads[0] == grads[2] == 0


def test_log_variance_stays_inside_the_learned_soft_bounds():
    model = common.DynamicsEnsemble(3, 1, members=2, elites=1)
    # the release's initial bounds: std 0.04 to 1.6
    torch.testing.assert_close(model.min_logvar.detach(), torch.full((3,), math.log(0.04**2)))
    torch.testing.assert_close(model.max_logvar.detach(), torch.full((3,), math.log(1.6**2)))
    with torch.no_grad():
        model.layers[-1].bias[0, 0, 3:] = 1e4  # raw log-variance far above max_logvar
        model.layers[-1].bias[1, 0, 3:] = -1e4  # and far below min_logvar
    _, logvar = model(torch.zeros(4, 3), torch.zeros(4, 1))
    assert torch.isfinite(logvar).all()
    # the two softplus clamps are soft: the lower one lifts the upper limit
    # by softplus(-(max - min))
    slack = F.softplus(-(model.max_logvar - model.min_logvar)).max().item()
    assert (logvar <= model.max_logvar + slack + 1e-6).all() and (
        logvar >= model.min_logvar - 1e-6
    ).all()
    torch.testing.assert_close(
        logvar[0], model.max_logvar.detach().expand(4, 3), atol=slack + 1e-6, rtol=0
    )
    torch.testing.assert_close(logvar[1], model.min_logvar.detach().expand(4, 3), atol=1e-4, rtol=0)


def test_decay_loss_is_the_releases_per_layer_l2_on_the_weights_only():
    model = common.DynamicsEnsemble(3, 1, members=2, elites=1).double()
    # the release's, output layer 7.5e-5
    assert common.DYNAMICS_WEIGHT_DECAYS == (2.5e-5, 5e-5, 7.5e-5, 7.5e-5)
    expected = sum(
        c * float((layer.weight.detach() ** 2).sum()) / 2
        for layer, c in zip(model.layers, (2.5e-5, 5e-5, 7.5e-5, 7.5e-5))
    )
    loss = model.decay_loss()
    assert loss.item() == pytest.approx(expected, rel=1e-12)
    loss.backward()
    for layer, c in zip(model.layers, common.DYNAMICS_WEIGHT_DECAYS):
        # d/dW c ||W||^2 / 2 = c W
        torch.testing.assert_close(layer.weight.grad, c * layer.weight.detach())
        assert layer.bias.grad is None
    assert model.max_logvar.grad is None and model.min_logvar.grad is None


def test_pretraining_minimises_the_member_mean_nll_plus_the_decay(monkeypatch):
    """The release's pretraining loss: the per-member NLL averaged over the members (not summed,
    which under Adam would weaken the decay 7-fold relative to it) + the weight decay. With the NLL
    zeroed, the gradient Adam sees is the decay's alone: c_l W_l on every
    weight, 0 on every bias."""
    obs, act, nxt = linear_system(600, 0)
    reduces, grads = [], []
    real_nll, real_step = common.dynamics_nll, torch.optim.Adam.step

    def zero_nll(mean, logvar, target, max_logvar, min_logvar, reduce="sum", **kw):
        reduces.append(reduce)
        return 0 * real_nll(mean, logvar, target, max_logvar, min_logvar, reduce, **kw)

    def record(self, *a, **k):
        grads.append(
            {
                id(p): p.grad.clone()
                for g in self.param_groups
                for p in g["params"]
                if p.grad is not None
            }
        )
        return real_step(self, *a, **k)

    monkeypatch.setattr(common, "dynamics_nll", zero_nll)
    monkeypatch.setattr(torch.optim.Adam, "step", record)
    torch.manual_seed(0)
    model = common.DynamicsEnsemble(3, 2, members=3, elites=2)
    weights = [layer.weight.detach().clone() for layer in model.layers]
    common.train_dynamics(model, obs, act, nxt, batch_size=128, max_epochs=1, disable_progress=True)
    assert reduces and set(reduces) == {"mean"}
    first = grads[0]
    for layer, w, c in zip(model.layers, weights, common.DYNAMICS_WEIGHT_DECAYS):
        torch.testing.assert_close(first[id(layer.weight)], c * w)
        assert first[id(layer.bias)].abs().max() == 0


# ---------------------------------------------------------------- losses
def test_dynamics_nll_hand_computed():
    # member 0: (1 - 0)^2 * e^0 + 0 = 1; member 1: 0 + log 2; bound penalty 0.001 *
    # (0.5 - (-10)) (the release's)
    mean = torch.tensor([[[1.0]], [[0.0]]], dtype=torch.float64)
    logvar = torch.tensor([[[0.0]], [[math.log(2)]]], dtype=torch.float64)
    target = torch.zeros(2, 1, 1, dtype=torch.float64)
    bounds = torch.tensor([0.5], dtype=torch.float64), torch.tensor([-10.0], dtype=torch.float64)
    assert common.dynamics_nll(mean, logvar, target, *bounds).item() == pytest.approx(
        1 + math.log(2) + 0.0105
    )
    # the adversarial update averages its members (the elites) instead of summing them
    averaged = common.dynamics_nll(mean, logvar, target, *bounds, reduce="mean").item()
    assert averaged == pytest.approx((1 + math.log(2)) / 2 + 0.0105, rel=1e-12)
    assert common.dynamics_nll(
        mean, logvar, target, *bounds, bound_weight=0.01
    ).item() == pytest.approx(1 + math.log(2) + 0.105, rel=1e-12)


@given(seed=st.integers(0, 10_000), spread=st.floats(0.1, 30.0))
@settings(max_examples=30)
def test_elite_mixture_log_likelihood_equals_float64_reference(seed, spread):
    rng = np.random.default_rng(seed)
    members, batch, dim = 6, 5, 11
    mean = rng.normal(0, spread, (members, batch, dim))
    logvar = rng.uniform(-6, 1, (members, batch, dim))
    target = rng.normal(0, spread, (batch, dim))
    elites = np.sort(rng.choice(members, 4, replace=False))
    # reference: float64 log of the mean of the elites' densities, via scipy
    log_density = scipy.stats.norm.logpdf(
        target[None], mean[elites], np.exp(0.5 * logvar[elites])
    ).sum(-1)
    shift = log_density.max(0)
    reference = np.log(np.exp(log_density - shift).mean(0)) + shift
    got = common.elite_log_likelihood(
        torch.tensor(mean, dtype=torch.float32),
        torch.tensor(logvar, dtype=torch.float32),
        torch.tensor(target, dtype=torch.float32),
        torch.tensor(elites),
    )
    np.testing.assert_allclose(got.numpy(), reference, rtol=2e-5, atol=2e-3)


def test_mixture_log_likelihood_survives_where_float32_mean_of_exps_underflows():
    torch.manual_seed(0)
    mean = torch.zeros(3, 4, 11)
    logvar = torch.full((3, 4, 11), -4.0)
    # ~ -1800 nats per member: exp underflows in float32 and float64
    target = torch.full((4, 11), 3.0)
    elites = torch.tensor([0, 2])
    naive = torch.log(
        torch.exp(
            -0.5
            * (
                (target - mean[elites]) ** 2 * torch.exp(-logvar[elites])
                + logvar[elites]
                + math.log(2 * math.pi)
            ).sum(-1)
        ).mean(0)
    )
    assert torch.isinf(naive).all()  # what this function must not do
    got = common.elite_log_likelihood(mean, logvar, target, elites)
    # identical members: log K cancels
    expected = -0.5 * 11 * (9 * math.exp(4.0) - 4.0 + math.log(2 * math.pi))
    torch.testing.assert_close(got, torch.full((4,), expected), rtol=1e-6, atol=0)


def test_non_elites_do_not_enter_the_mixture():
    mean = torch.zeros(3, 2, 1)
    mean[1] = 5.0  # the non-elite member sits right on the target
    logvar = torch.zeros(3, 2, 1)
    target = torch.full((2, 1), 5.0)
    got = common.elite_log_likelihood(mean, logvar, target, torch.tensor([0, 2]))
    torch.testing.assert_close(got, torch.full((2,), -12.5 - 0.5 * math.log(2 * math.pi)))


# ---------------------------------------------------------------- model steps and rollouts
def constant_step_model(obs_dim, act_dim, step, members=3, elites=2):
    """A real ensemble whose weights are set so that every member moves the state by
    `step` with (numerically) no noise: next = obs + step."""
    model = common.DynamicsEnsemble(obs_dim, act_dim, members=members, elites=elites)
    with torch.no_grad():
        for layer in model.layers:
            layer.weight.zero_()
            layer.bias.zero_()
        model.layers[-1].bias[:, 0, :obs_dim] = torch.as_tensor(step, dtype=torch.float32)
        model.min_logvar.fill_(-40.0)
        model.layers[-1].bias[:, 0, obs_dim:] = -40.0
    return model


def test_sample_next_sends_each_row_through_one_elite_in_equal_shares():
    torch.manual_seed(1)
    model = common.DynamicsEnsemble(2, 1, members=4, elites=3)
    with torch.no_grad():
        model.min_logvar.fill_(-40.0)
        model.layers[-1].bias[:, 0, 2:] = -60.0  # noise ~ e^-20: each sample is its member's mean
    model.elites.copy_(torch.tensor([3, 0, 2]))
    obs, act = torch.randn(10, 2), torch.randn(10, 1)
    mean, _ = model(obs, act)
    nxt = model.sample_next(obs, act)
    which = []
    for i in range(10):
        dist = [(model.next_obs(obs[i], mean[m, i]) - nxt[i]).abs().max().item() for m in range(4)]
        which.append(int(np.argmin(dist)))
        assert min(dist) < 1e-5
    counts = np.bincount(which, minlength=4)
    # 10 rows in shares of ceil(10/3)
    assert counts[1] == 0 and sorted(counts[[0, 2, 3]].tolist()) == [2, 4, 4]


def test_rollouts_stop_at_the_obs_limit_and_refill():
    model = constant_step_model(2, 1, [7.0, 0.0])
    starts = []

    def start_states(n):
        starts.append(n)
        return torch.zeros(n, 2)

    out = common.model_rollout(
        model,
        lambda o: torch.zeros(o.shape[0], 1),
        start_states,
        batch_size=6,
        horizon=10,
        obs_limit=30.0,
    )
    # 0 -> 7 -> 14 -> 21 -> 28 are kept; the step to 35 crosses the limit:
    # dropped, row restarts at 0
    assert out["next_observations"].abs().max().item() <= 30.0
    torch.testing.assert_close(
        torch.unique(out["next_observations"][:, 0]), torch.tensor([7.0, 14.0, 21.0, 28.0])
    )
    assert out["observations"].shape[0] == 6 * 8  # two trajectories of 4 stored steps per row
    assert out["mean_length"].item() == pytest.approx(4.0)  # 48 transitions / (6 + 6 restarts)
    assert not out["terminals"].any()


def test_rollout_terminal_flags_only_when_asked():
    model = constant_step_model(2, 1, [0.0, 1.0])
    policy = lambda o: torch.zeros(o.shape[0], 1)  # noqa: E731
    free = common.model_rollout(model, policy, lambda n: torch.zeros(n, 2), 4, 5)
    assert free["observations"].shape[0] == 20 and free["mean_length"].item() == 5
    done = common.model_rollout(
        model, policy, lambda n: torch.zeros(n, 2), 4, 5, terminal_fn=lambda o: o[:, 1] >= 2
    )
    # steps to 1 and 2 are stored, the second flagged terminal; then the row restarts
    assert done["observations"].shape[0] == 4 * 2 + 4 * 2 + 4 * 1
    assert done["terminals"].sum().item() == 8


@pytest.mark.parametrize("env", ["hopper", "walker2d"])
def test_termination_fn_matches_the_real_env(env):
    data = rollout_d4rl(env, 400, seed=7, max_episode_steps=1000)
    assert data["terminals"].sum() >= 3
    mean = data["observations"].mean(0)
    std = data["observations"].std(0) + 1e-3
    fn = common.termination_fn(env, mean, std)
    flags = fn(torch.as_tensor((data["next_observations"] - mean) / std))
    np.testing.assert_array_equal(flags.numpy(), data["terminals"])
    assert common.termination_fn("halfcheetah", mean, std) is None


def test_transition_buffer_keeps_the_latest_rows():
    buf = common.TransitionBuffer(5, 1, 1, torch.device("cpu"))

    def batch(lo, hi):
        x = torch.arange(lo, hi, dtype=torch.float32)[:, None]
        return {"observations": x, "actions": x, "next_observations": x, "terminals": x[:, 0] * 0}

    buf.add(batch(0, 3))
    buf.add(batch(3, 7))
    assert buf.size == 5 and sorted(buf.data["observations"][:, 0].tolist()) == [2, 3, 4, 5, 6]
    buf.add(batch(7, 20))  # more than the capacity at once: the last 5
    assert sorted(buf.data["observations"][:, 0].tolist()) == [15, 16, 17, 18, 19]
    other = common.TransitionBuffer(5, 1, 1, torch.device("cpu"))
    other.load_state_dict(buf.state_dict())
    assert (
        torch.equal(other.data["observations"], buf.data["observations"]) and other.ptr == buf.ptr
    )
    assert set(buf.sample(50)["observations"][:, 0].tolist()) <= set(range(15, 20))


# ---------------------------------------------------------------- pretraining and cache
def linear_system(n, seed):
    g = torch.Generator().manual_seed(seed)
    obs, act = torch.randn(n, 3, generator=g), torch.rand(n, 2, generator=g) * 2 - 1
    nxt = (
        obs
        + 0.3 * act @ torch.tensor([[1.0, 0.0, -1.0], [0.5, 0.5, 0.0]])
        + 0.01 * torch.randn(n, 3, generator=g)
    )
    return obs, act, nxt


def test_pretraining_learns_stops_early_and_picks_the_best_members():
    torch.manual_seed(0)
    obs, act, nxt = linear_system(1500, 0)
    model = common.DynamicsEnsemble(3, 2, members=4, elites=2)
    info = common.train_dynamics(
        model,
        obs,
        act,
        nxt,
        batch_size=128,
        patience=2,
        min_improvement=0.5,
        max_epochs=50,
        disable_progress=True,
    )
    # a 50% relative-gain requirement cannot be met for long: stops well before the cap
    assert 2 < info["epochs"] < 50
    mse = np.array(info["holdout_mse"])
    assert set(info["elites"]) == set(np.argsort(mse)[:2].tolist())
    # the standardised delta has unit variance: the model explains most of it
    assert mse.max() < 0.5
    torch.testing.assert_close(model.delta_mean, (nxt - obs)[:].mean(0), atol=0.05, rtol=0)


def test_pretraining_history_time_budget_and_cosine_annealing(monkeypatch):
    obs, act, nxt = linear_system(1500, 0)
    torch.manual_seed(0)
    info = common.train_dynamics(
        common.DynamicsEnsemble(3, 2, members=3, elites=2), obs, act, nxt, batch_size=128,
        max_epochs=6, patience=100, disable_progress=True,
    )  # fmt: skip
    assert [h[0] for h in info["history"]] == list(range(1, 7))
    errors = [h[2] for h in info["history"]]
    assert errors[-1] == pytest.approx(float(np.mean(sorted(info["holdout_mse"])[:2])))
    assert all(b <= a for a, b in zip(errors, errors[1:]))  # the elites keep their best parameters
    # a time budget of ~0 s stops after the first epoch
    torch.manual_seed(0)
    info = common.train_dynamics(
        common.DynamicsEnsemble(3, 2, members=3, elites=2), obs, act, nxt, batch_size=128,
        max_epochs=6, patience=100, disable_progress=True, time_budget=1e-9,
    )  # fmt: skip
    assert info["epochs"] == 1
    # the learning rate of each epoch follows the cosine from lr to final_lr over max_epochs
    seen = []
    original = torch.optim.Adam.step

    def record(self, *a, **k):
        seen.append(self.param_groups[0]["lr"])
        return original(self, *a, **k)

    monkeypatch.setattr(torch.optim.Adam, "step", record)
    common.train_dynamics(
        common.DynamicsEnsemble(3, 2, members=3, elites=2), obs, act, nxt, batch_size=600,
        max_epochs=4, patience=100, disable_progress=True, lr=1e-2, final_lr=1e-3,
    )  # fmt: skip
    per_epoch = seen[::2]  # 1200 training rows / 600: two steps per epoch
    expected = [1e-3 + 0.5 * 9e-3 * (1 + math.cos(math.pi * e / 4)) for e in range(4)]
    assert per_epoch == pytest.approx(expected)


def test_pretrained_dynamics_cache_roundtrip_and_mismatch(tmp_path, monkeypatch):
    torch.manual_seed(0)
    obs, act, nxt = linear_system(600, 1)
    config = {"env": "toy", "members": 3}
    kwargs = {"batch_size": 128, "max_epochs": 2, "disable_progress": True}
    path = str(tmp_path / "dyn.pt")
    trained = common.DynamicsEnsemble(3, 2, members=3, elites=2)
    info = common.pretrained_dynamics(path, trained, obs, act, nxt, config, kwargs)
    assert info["saved"] == path

    def no_training(*a, **k):
        raise AssertionError("a cached model must not be retrained")

    monkeypatch.setattr(common, "train_dynamics", no_training)
    loaded = common.DynamicsEnsemble(3, 2, members=3, elites=2)
    assert common.pretrained_dynamics(path, loaded, obs, act, nxt, config, kwargs)["loaded"] == path
    for (k, v), w in zip(trained.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(v, w), k
    with pytest.raises(common.UserError, match="trained on other data or settings"):
        common.pretrained_dynamics(path, loaded, obs + 1, act, nxt, config, kwargs)
    with pytest.raises(common.UserError, match="trained on other data or settings"):
        common.pretrained_dynamics(path, loaded, obs, act, nxt, {**config, "members": 4}, kwargs)
    with open(path, "wb") as f:
        f.write(b"not a torch file")
    with pytest.raises(common.UserError, match="cannot read dynamics model"):
        common.pretrained_dynamics(path, loaded, obs, act, nxt, config, kwargs)


def test_pretraining_draws_from_the_seed_not_from_the_rng_the_script_left(tmp_path):
    """pretrain_dynamics's model is a function of its cache key (data, seed, flags): two runs
    that reach it with different torch RNG states and differently initialised models (irmirl.py
    and rmirl.py build other networks first) pretrain the same weights, and leave the caller's
    RNG where it was; another seed pretrains other weights."""
    obs, act, nxt = linear_system(600, 1)
    data = {"observations": obs, "actions": act, "next_observations": nxt}
    args = SimpleNamespace(
        env="toy", dataset="toy", expert_dataset="toy", seed=3, num_expert_trajs=1,
        num_members=3, num_elites=2, dynamics_pretrain_lr=1e-3, dynamics_batch_size=128,
        dynamics_patience=5, dynamics_max_epochs=2, dynamics_final_lr=None,
        dynamics_time_budget=None, dynamics_epoch_steps=20, data_dir=None, no_progress=True,
    )  # fmt: skip

    def pretrain(rng_seed, seed, name):
        torch.manual_seed(rng_seed)
        model = common.DynamicsEnsemble(3, 2, members=3, elites=2)
        after_init = torch.random.get_rng_state()
        run = SimpleNamespace(**{**vars(args), "seed": seed})
        run.dynamics_path = str(tmp_path / name)
        common.pretrain_dynamics(run, model, data, torch.device("cpu"))
        assert torch.equal(torch.random.get_rng_state(), after_init)  # the script's RNG is forked
        return model.state_dict()

    first, second, other_seed = (
        pretrain(0, 3, "a.pt"),
        pretrain(1, 3, "b.pt"),
        pretrain(0, 4, "c.pt"),
    )
    for key in first:
        assert torch.equal(first[key], second[key]), key
    assert not torch.equal(first["layers.0.weight"], other_seed["layers.0.weight"])
    torch.manual_seed(5)  # and a reset ensemble is a fresh one, drawn the same way
    fresh, reset = (common.DynamicsEnsemble(3, 2, members=3, elites=2) for _ in range(2))
    torch.manual_seed(5)
    reset.reset_parameters()
    for (key, value), again in zip(fresh.state_dict().items(), reset.state_dict().values()):
        assert torch.equal(value, again), key


def test_runs_sharing_a_model_path_pretrain_it_once(tmp_path, monkeypatch):
    """Two runs that start together and need the same model: the second waits on the lock and
    loads what the first trained, instead of racing it into the same cache file."""
    import threading
    import time

    torch.manual_seed(0)
    obs, act, nxt = linear_system(600, 1)
    config, kwargs = (
        {"env": "toy", "members": 3},
        {"batch_size": 128, "max_epochs": 1, "disable_progress": True},
    )
    path, calls, real_train = str(tmp_path / "dyn.pt"), [], common.train_dynamics

    def slow_train(*a, **k):
        calls.append(threading.current_thread().name)
        time.sleep(0.5)  # long enough for the other thread to arrive while this one trains
        return real_train(*a, **k)

    monkeypatch.setattr(common, "train_dynamics", slow_train)
    models = [common.DynamicsEnsemble(3, 2, members=3, elites=2) for _ in range(2)]
    infos = [None, None]

    def worker(i):
        infos[i] = common.pretrained_dynamics(path, models[i], obs, act, nxt, config, kwargs)

    threads = [threading.Thread(target=worker, args=(i,), name=f"run{i}") for i in range(2)]
    for t in threads:
        t.start()
        time.sleep(0.1)
    for t in threads:
        t.join()
    assert len(calls) == 1
    assert sorted(k for info in infos for k in ("saved", "loaded") if k in info) == [
        "loaded",
        "saved",
    ]
    for v, w in zip(models[0].state_dict().values(), models[1].state_dict().values()):
        assert torch.equal(v, w)


def test_an_epoch_is_a_fixed_number_of_steps_whatever_the_rows(monkeypatch):
    """--dynamics-epoch-steps: pretraining costs epochs x steps, not epochs x rows / batch; the
    members' shuffles carry on across epochs (every training row is seen once per pass,
    in each member's order)."""
    steps = []
    real_step = torch.optim.Adam.step
    monkeypatch.setattr(
        torch.optim.Adam, "step", lambda self, *a, **k: steps.append(1) or real_step(self, *a, **k)
    )
    for rows, epoch_steps, expected in ((600, 7, 3 * 7), (3000, 7, 3 * 7), (600, None, 3 * 4)):
        steps.clear()
        obs, act, nxt = linear_system(rows, 0)  # 600 rows: 480 train / 128 -> 4 steps per pass
        common.train_dynamics(
            common.DynamicsEnsemble(3, 2, members=2, elites=1), obs, act, nxt, batch_size=128,
            max_epochs=3, patience=100, disable_progress=True, epoch_steps=epoch_steps,
        )  # fmt: skip
        assert len(steps) == expected, (rows, epoch_steps)
    batches = common.batches_of_shuffles(torch.arange(10), members=3, batch_size=4)
    first_pass = torch.cat([next(batches) for _ in range(3)], 1)  # 4 + 4 + 2 rows
    assert all(sorted(row.tolist()) == list(range(10)) for row in first_pass)
    assert not torch.equal(first_pass[0], first_pass[1])  # each member its own order
    assert next(batches).shape == (3, 4)  # and then a fresh shuffle
