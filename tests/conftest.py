"""Shared fixtures: tiny D4RL-layout datasets made from real MuJoCo steps, hypothesis
profiles (`HYPOTHESIS_PROFILE=ci` = derandomised, no database), and no internet."""

import ipaddress
import os
import socket

import numpy as np
import pytest
import torch
from hypothesis import settings

import common
from tools import datasets

settings.register_profile("ci", derandomize=True, database=None, deadline=None, print_blob=True)
settings.register_profile("dev", deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))

# Tests compare numbers bit for bit; one thread keeps CPU reductions in a fixed order
# and leaves the second core to whatever else runs.
torch.set_num_threads(1)


class NoInternet(OSError):
    """A test process tried to reach a host off this machine."""


def _is_local(host):
    try:
        return ipaddress.ip_address(host.split("%")[0]).is_loopback
    except ValueError:
        return host == "localhost"


@pytest.fixture(autouse=True)
def no_internet(monkeypatch):
    """The product promises data and runs with no download (SPEC): every test runs with
    connections off the machine refused, so code that fetches a dataset, a model or a
    package at run time fails here rather than on a user's offline cluster. Loopback and
    Unix sockets stay open (a local Ray instance talks over them)."""
    connect, connect_ex = socket.socket.connect, socket.socket.connect_ex

    def guarded(method):
        def call(self, address):
            if self.family in (socket.AF_INET, socket.AF_INET6) and not _is_local(address[0]):
                raise NoInternet(f"tests run offline: connection to {address!r} refused")
            return method(self, address)

        return call

    monkeypatch.setattr(socket.socket, "connect", guarded(connect))
    monkeypatch.setattr(socket.socket, "connect_ex", guarded(connect_ex))


def rollout_d4rl(env_name, steps, seed, max_episode_steps=60):
    """`steps` transitions of a uniform-random policy in the real env, D4RL layout.

    Episodes are cut at `max_episode_steps` (a timeout) so even a short file
    holds many complete trajectories; terminated -> terminals, truncated -> timeouts."""
    env = common.make_env(env_name)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = {k: [] for k in common.D4RL_KEYS}
    t, ep = 0, 0
    low, high = env.action_space.low, env.action_space.high
    for _ in range(steps):
        action = rng.uniform(low, high).astype(np.float32)
        nxt, reward, term, trunc, _ = env.step(action)
        t += 1
        trunc = trunc or t >= max_episode_steps
        for k, v in zip(common.D4RL_KEYS, (obs, action, reward, nxt, term, trunc and not term)):
            out[k].append(v)
        obs = nxt
        if term or trunc:
            ep += 1
            obs, _ = env.reset(seed=seed + ep)
            t = 0
    env.close()
    data = {k: np.asarray(v) for k, v in out.items()}
    data["observations"] = data["observations"].astype(np.float32)
    data["next_observations"] = data["next_observations"].astype(np.float32)
    data["actions"] = data["actions"].astype(np.float32)
    data["rewards"] = data["rewards"].astype(np.float32)
    return data


@pytest.fixture(scope="session")
def hopper_files(tmp_path_factory):
    """Two small hopper files in D4RL layout: 'expert' and 'suboptimal' (both random-policy
    data from the real env; enough for smoke runs, not for learning)."""
    root = tmp_path_factory.mktemp("data")
    paths = {}
    for name, steps, seed in (("expert", 1500, 0), ("suboptimal", 1500, 100)):
        paths[name] = str(root / f"hopper-{name}.hdf5")
        # 12-step episodes: random actions rarely fall that early, so most episodes end in a
        # timeout and count as full-length demonstrations
        datasets.write_d4rl_hdf5(
            paths[name], rollout_d4rl("hopper", steps, seed, max_episode_steps=12)
        )
    return paths


def spy_adversarial_phase(script, run, args, monkeypatch, *phase_args):
    """Run one adversarial phase of `script` (irmirl or rmirl), recording each model step: the
    critic adversarial_loss_terms was handed, its terms, and the loss and parameters given to
    the optimizer of the model (as d loss / d term, for each of its three terms)."""
    steps, loss_terms, step = [], script.adversarial_loss_terms, common.optimizer_step

    def terms_spy(dynamics, actor, critic, *a, **k):
        terms, next_obs = loss_terms(dynamics, actor, critic, *a, **k)
        steps.append({"critic": critic, "terms": terms})
        return terms, next_obs

    def step_spy(optimizer, loss, params, *a, **k):
        if optimizer is run.dynamics_opt:
            terms = steps[-1]["terms"]
            names = ("adversarial", "model_nll", "model_decay")
            grads = torch.autograd.grad(
                loss, [terms[n] for n in names], retain_graph=True, allow_unused=True
            )
            steps[-1] |= {"params": params, "d_loss": dict(zip(names, grads))}
        return step(optimizer, loss, params, *a, **k)

    monkeypatch.setattr(script, "adversarial_loss_terms", terms_spy)
    monkeypatch.setattr(common, "optimizer_step", step_spy)
    script.adversarial_phase(run, args, *phase_args)
    monkeypatch.undo()
    assert len(steps) == args.adv_steps
    return steps


def critic_read_by_the_actor_step(script, run, args, monkeypatch, *step_args):
    """One train_step of `script`, spying on its policy_loss_terms: (the critic the actor step was
    handed, that critic's parameters at that moment)."""
    seen, original = {}, script.policy_loss_terms

    def spy(actor, critic, *a, **k):
        seen["critic"], seen["params"] = critic, [p.detach().clone() for p in critic.parameters()]
        return original(actor, critic, *a, **k)

    monkeypatch.setattr(script, "policy_loss_terms", spy)
    script.train_step(run, args, 1, *step_args)
    monkeypatch.undo()
    return seen["critic"], seen["params"]


def pre_tanh_noise(actor, obs, act):
    """(atanh(a) - mean(s)) / std(s) of the tanh-Normal `actor`, in float64: standard normal for
    samples of pi(.|s), ~0 for its deterministic tanh(mean)."""
    with torch.no_grad():
        mean, log_std = actor(obs)
    return (torch.atanh(act.double()) - mean.double()) / log_std.double().exp()


def descends(loss_fn, params, lr=1e-3):
    """(the gradient of loss_fn() reaches `params`, one plain gradient step lowers loss_fn())."""
    before = loss_fn()
    grads = torch.autograd.grad(before, params)
    reaches = sum(g.abs().sum() for g in grads) > 0
    with torch.no_grad():
        for p, g in zip(params, grads):
            p -= lr * g
    return reaches, loss_fn() < before
