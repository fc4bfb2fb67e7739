"""bc.py: the tanh-Normal likelihood, an end-to-end run, determinism, resume, CLI errors."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import bc
import common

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
    torch.testing.assert_close(bc.bc_loss(actor, obs, action), -reference.mean(), rtol=1e-9, atol=1e-9)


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


# ---------------------------------------------------------------- end to end
def bc_args(hopper_files, tmp_path, *extra):
    return bc.parse_args(
        [
            "--env",
            "hopper",
            "--expert-dataset",
            hopper_files["expert"],
            "--num-expert-trajs",
            "10",
            "--total-steps",
            "60",
            "--eval-every",
            "30",
            "--log-every",
            "20",
            "--eval-episodes",
            "2",
            "--final-eval-episodes",
            "2",
            "--batch-size",
            "32",
            "--threads",
            "1",
            "--no-progress",
            "--out",
            str(tmp_path),
            *extra,
        ]
    )


def test_smoke_run_metrics_and_files(hopper_files, tmp_path):
    metrics = bc.main(bc_args(hopper_files, tmp_path, "--save-model"))
    for key in (
        "losses/bc_nll",
        "losses/heldout_bc_nll",
        "eval/return",
        "eval/normalized_score",
        "eval/d4rl_normalized_score",
        "charts/updates_per_second",
    ):
        assert np.isfinite(metrics[key]), key
    (run,) = os.listdir(tmp_path)
    files = set(os.listdir(tmp_path / run))
    assert {"metrics.jsonl", "checkpoint.pt", "model.pt", "args.json"} <= files
    logged = [json.loads(line) for line in open(tmp_path / run / "metrics.jsonl")]
    assert [r["step"] for r in logged if "eval/return" in r] == [30, 60]
    model = torch.load(tmp_path / run / "model.pt", weights_only=False)
    assert model["obs_mean"].shape == (11,) and model["obs_std"].shape == (11,)


def test_same_seed_same_metrics(hopper_files, tmp_path):
    a = bc.main(bc_args(hopper_files, tmp_path / "a"))
    b = bc.main(bc_args(hopper_files, tmp_path / "b"))
    a.pop("charts/updates_per_second"), b.pop("charts/updates_per_second")
    assert a == b
    c = bc.main(bc_args(hopper_files, tmp_path / "c", "--seed", "2"))
    assert c["losses/bc_nll"] != a["losses/bc_nll"]


def test_resume_equals_uninterrupted(hopper_files, tmp_path):
    bc.main(bc_args(hopper_files, tmp_path / "full", "--total-steps", "40", "--checkpoint-every", "20"))
    bc.main(bc_args(hopper_files, tmp_path / "half", "--total-steps", "20", "--checkpoint-every", "20"))
    (half,) = os.listdir(tmp_path / "half")
    ckpt = str(tmp_path / "half" / half / "checkpoint.pt")
    bc.main(
        bc_args(hopper_files, tmp_path / "half", "--total-steps", "40", "--checkpoint-every", "20", "--resume", ckpt)
    )
    (full,) = os.listdir(tmp_path / "full")
    p_full = torch.load(tmp_path / "full" / full / "checkpoint.pt", weights_only=False)
    p_half = torch.load(ckpt, weights_only=False)
    assert p_full["step"] == p_half["step"] == 40
    for k, v in p_full["actor"].items():
        assert torch.equal(v, p_half["actor"][k]), k


# ---------------------------------------------------------------- bad input on the command line
def run_cli(*args, env=None):
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, "bc.py"), *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        timeout=120,
    )


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory, hopper_files):
    from conftest import rollout_d4rl

    root = tmp_path_factory.mktemp("bad")
    nan = rollout_d4rl("hopper", 200, 5)
    nan["observations"][[1, 2]] = np.nan
    common.write_d4rl_hdf5(str(root / "nan.hdf5"), nan)
    common.write_d4rl_hdf5(str(root / "walker.hdf5"), rollout_d4rl("walker2d", 100, 5))
    return {"nan": str(root / "nan.hdf5"), "walker": str(root / "walker.hdf5"), "ok": hopper_files["expert"]}


@pytest.mark.parametrize(
    "case,args,message",
    [
        ("unknown env", ["--env", "ant"], "unknown env 'ant'; choose one of: hopper, halfcheetah, walker2d"),
        ("missing file", ["--expert-dataset", "/nonexistent/x.hdf5"], "does not exist"),
        ("unknown dataset", ["--expert-dataset", "expertt"], "unknown dataset 'expertt'"),
        ("dimension mismatch", ["--expert-dataset", "{walker}"], "do not match Hopper-v5"),
        ("nan rows", ["--expert-dataset", "{nan}"], "2 of 200 rows contain NaN or inf"),
        (
            "too few trajectories",
            ["--expert-dataset", "{ok}", "--num-expert-trajs", "5000"],
            "fewer than --num-expert-trajs 5000",
        ),
        ("steps <= 0", ["--total-steps", "0"], "--total-steps must be > 0"),
        ("negative lr", ["--actor-lr", "-1"], "--actor-lr must be in (0, inf]"),
        ("bad device", ["--device", "tpu"], "invalid choice: 'tpu'"),
        ("resume missing", ["--resume", "/nonexistent/checkpoint.pt"], "no such checkpoint file"),
    ],
)
def test_cli_bad_input_one_line(bad_files, tmp_path, case, args, message):
    args = [a.format(**bad_files) for a in args]
    r = run_cli(*args, "--out", str(tmp_path), "--no-progress")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert message in lines[0]
    assert os.listdir(tmp_path) == []  # nothing half-written
