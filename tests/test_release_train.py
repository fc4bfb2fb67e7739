"""The bridge to the authors' release (issue 46): its pretrained dynamics model converted into ours
(tools/bench/release_model.py), and tools/bench/release_train.py, which trains the release itself
on our data.

tests/golden/release_dynamics.pt holds a small ensemble of the release's own class and its
predictions; regenerate it with the release installed (tools/bench/release_train.py's docstring):
    /tmp/release-venv/bin/python tools/bench/release_train.py \
        --write-dynamics-fixture tests/golden/release_dynamics.pt
The end-to-end test runs when RELEASE_PYTHON names an interpreter that imports the release.
"""

import json
import os
import shutil
import subprocess
import sys

import pytest
import torch
from test_scripts import argv

import common
import irmirl
from tools.bench import release_model

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURE = os.path.join(ROOT, "tests", "golden", "release_dynamics.pt")
TOOL = os.path.join(ROOT, "tools", "bench", "release_train.py")
# this run's normalisation, unlike the release's (mean 1, -2, 0.5; std 2, 0.5, 3)
OUR_MEAN, OUR_STD = torch.tensor([0.8, -1.5, 0.3]), torch.tensor([2.2, 0.6, 2.5])


def converted():
    fixture = torch.load(FIXTURE, weights_only=True)
    model = common.DynamicsEnsemble(3, 2, members=7, elites=5, hidden=8)
    elites = release_model.load_release_dynamics(model, fixture["release_file"], OUR_MEAN, OUR_STD)
    return fixture, model, elites


def test_release_file_is_recognised_and_ours_is_not(tmp_path):
    fixture = torch.load(FIXTURE, weights_only=True)
    assert release_model.is_release_model(fixture["release_file"])
    ours = {"format": common.DYNAMICS_FORMAT, "state_dict": {}, "fingerprint": "x"}
    assert not release_model.is_release_model(ours)


def test_converted_model_predicts_the_releases_mean_and_variance():
    """Same raw inputs, each in its own normalisation: our z equals the release's predicted
    change (mean and log-variance, every member), and the next observation in raw units too."""
    fixture, model, elites = converted()
    raw_obs, act = fixture["raw_obs"], fixture["act"]
    x = (raw_obs - OUR_MEAN) / OUR_STD
    with torch.no_grad():
        mean, logvar = model(x, act)  # [members, batch, obs_dim]
    torch.testing.assert_close(mean, fixture["mean"].transpose(0, 1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(logvar, fixture["logvar"].transpose(0, 1), atol=1e-5, rtol=1e-5)
    release = fixture["release_file"]
    theirs = release["obs_mean"] + release["obs_std"] * (
        (raw_obs - release["obs_mean"]) / release["obs_std"] + fixture["mean"].transpose(0, 1)
    )
    ours = OUR_MEAN + OUR_STD * model.next_obs(x, mean)
    torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=1e-5)
    # the release samples from the members with positive selection weight
    assert elites == [0, 2, 3, 5, 6] and model.elites.tolist() == elites


def test_converted_model_variance_in_raw_units():
    """The predicted variance of the raw next observation is the release's: our z-variance
    scaled by (s delta_std)^2 equals its variance scaled by s_r^2."""
    fixture, model, _ = converted()
    x = (fixture["raw_obs"] - OUR_MEAN) / OUR_STD
    with torch.no_grad():
        _, logvar = model(x, fixture["act"])
    ours = logvar.exp() * (OUR_STD * model.delta_std) ** 2
    theirs = fixture["logvar"].transpose(0, 1).exp() * fixture["release_file"]["obs_std"] ** 2
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-4)


def test_release_model_refuses_other_dimensions():
    fixture = torch.load(FIXTURE, weights_only=True)
    model = common.DynamicsEnsemble(4, 2, members=7, elites=5, hidden=8)
    with pytest.raises(common.UserError, match="other dimensions"):
        release_model.load_release_dynamics(
            model, fixture["release_file"], torch.zeros(4), torch.ones(4)
        )


def release_file(obs_dim, act_dim, hidden, seed=0):
    """A release model.p of random weights for other dimensions, with the fixture's keys, shapes
    by role and file layout (the release's own class made the fixture)."""
    fixture = torch.load(FIXTURE, weights_only=True)["release_file"]
    g = torch.Generator().manual_seed(seed)
    members, inputs, out = 7, obs_dim + act_dim, 2 * (obs_dim + 1)
    linear = sorted({int(k.split(".")[2]) for k in fixture["dynamics"] if k.startswith("mlp.")})
    dims = [inputs] + [hidden] * (len(linear) - 1) + [out]
    state = {"topk_dist": torch.tensor([0.2, 0.2, 0, 0.2, 0.2, 0, 0.2]),
             "min_lv": -4 + 0.1 * torch.randn(obs_dim + 1, generator=g),
             "max_lv": 0.5 + 0.1 * torch.randn(obs_dim + 1, generator=g),
             "input_scaler.mean": 0.3 * torch.randn(inputs, generator=g),
             "input_scaler.variance": 0.5 + torch.rand(inputs, generator=g)}  # fmt: skip
    for i, n_in, n_out in zip(linear, dims[:-1], dims[1:]):
        state[f"mlp.layers.{i}.weight"] = torch.randn(members, n_in, n_out, generator=g) / n_in**0.5
        state[f"mlp.layers.{i}.bias"] = 0.1 * torch.randn(members, n_out, generator=g)
    assert state.keys() == fixture["dynamics"].keys()
    return {"dynamics": state, "obs_mean": torch.randn(obs_dim, generator=g),
            "obs_std": 0.5 + torch.rand(obs_dim, generator=g)}  # fmt: skip


def test_converted_file_is_the_release_model_in_the_run_it_was_made_for(
    hopper_files, tmp_path, capsys
):
    """release_model.py writes the release's model for one run's flags: that run loads it (no
    pretraining) as exactly load_release_dynamics in its normalisation gives it, with the
    release's held-out errors; a run with other data refuses it with one line."""
    path, out = tmp_path / "dynamics" / "model.p", tmp_path / "b-model.pt"
    path.parent.mkdir()
    torch.save(release_file(11, 3, 200), path)
    mse = [0.01 * (i + 1) for i in range(7)]
    (path.parent / "pretraining.json").write_text(json.dumps({"epochs": 33, "holdout_mse": mse}))
    flags = argv("irmirl", hopper_files, tmp_path / "runs", tmp_path / "cache", "--total-steps",
                 "10", "--dynamics-path", str(out))  # fmt: skip
    release_model.main(release_model.parse_args([str(path), str(out), "--", "irmirl.py", *flags]))
    args = irmirl.parse_args(flags)
    run = irmirl.setup(args)
    info = common.pretrain_dynamics(args, run.dynamics, run.model_data, run.device)
    assert info["loaded"] == str(out) and info["epochs"] == 33 and info["holdout_mse"] == mse
    direct = common.DynamicsEnsemble(11, 3)
    elites = release_model.load_release_dynamics(
        direct, torch.load(path, weights_only=True), run.obs_mean, run.obs_std
    )
    assert info["elites"] == elites == [0, 1, 3, 4, 6]
    for key, value in direct.state_dict().items():
        assert torch.equal(run.dynamics.state_dict()[key], value), key
    assert common.pretraining_metrics(info)["dynamics/holdout_mse_elites"] == pytest.approx(
        sum(mse[i] for i in elites) / 5
    )
    other = irmirl.parse_args(flags + ["--num-expert-trajs", "9"])
    run = irmirl.setup(other)
    with pytest.raises(common.UserError, match="other data or settings"):
        common.pretrain_dynamics(other, run.dynamics, run.model_data, run.device)


def test_a_release_model_p_given_to_a_script_names_the_converter(hopper_files, tmp_path):
    path = tmp_path / "model.p"
    torch.save(release_file(11, 3, 200), path)
    args = irmirl.parse_args(argv("irmirl", hopper_files, tmp_path / "runs", tmp_path / "cache",
                                  "--dynamics-path", str(path)))  # fmt: skip
    run = irmirl.setup(args)
    with pytest.raises(common.UserError, match="tools/bench/release_model.py"):
        common.pretrain_dynamics(args, run.dynamics, run.model_data, run.device)


def test_without_the_release_one_line_and_exit_2(tmp_path):
    """Under an interpreter that cannot import the release: one line naming the install recipe,
    exit 2, nothing written."""
    probe = subprocess.run([sys.executable, "-c", "import cleanil"], capture_output=True)
    if probe.returncode == 0:
        pytest.skip("the release is importable here")
    out = subprocess.run(
        [sys.executable, TOOL, "--out", str(tmp_path / "runs"), "--total-steps", "1000"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install" in lines[0] and "cleanil" in lines[0]
    assert not (tmp_path / "runs").exists()


def release_python():
    python = os.environ.get("RELEASE_PYTHON")
    if not python:
        return None
    probe = subprocess.run(
        [python, "-c", "import cleanil.il.rmirl_implicit, cleanil.il.rmirl"], capture_output=True
    )
    return python if probe.returncode == 0 else None


WATCHED = {  # what each trainer's run logs under our names
    "irmirl": ("losses/td", "values/q_expert", "values/q_rollout"),
    "rmirl": ("values/q_abs_max", "values/q_data", "values/q_rollout", "values/reward_expert",
              "values/reward_rollout_max", "losses/actor"),
}  # fmt: skip


@pytest.mark.skipif(release_python() is None, reason="RELEASE_PYTHON does not import the release")
@pytest.mark.parametrize("algo", sorted(WATCHED))
def test_release_trains_a_few_steps_on_our_data(tmp_path, algo):
    """The release's own pretraining and Trainer on small built datasets: a run folder in our
    layout, our metric names, its model beside it, the expert trajectories it chose."""
    data = tmp_path / "data"
    for dataset in ("expert", "medium-replay"):
        subprocess.run(
            [sys.executable, os.path.join(ROOT, "tools/collect.py"), "build", "--env", "hopper",
             "--dataset", dataset, "--size", "20000", "--data-dir", str(data), "--no-progress"],
            check=True, capture_output=True,
        )  # fmt: skip
    out = tmp_path / "out"
    subprocess.run(
        [release_python(), TOOL, "--env", "hopper", "--total-steps", "1000", "--eval-every",
         "1000", "--eval-episodes", "1", "--final-eval-episodes", "2", "--pretrain-epochs", "1",
         "--data-dir", str(data), "--out", str(out), "--algo", algo],
        check=True, capture_output=True, env=os.environ | {"TQDM_DISABLE": "1"},
    )  # fmt: skip
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    assert run.name.startswith(f"release-{algo}-hopper-medium-replay-s1-")
    rows = [json.loads(line) for line in open(run / "metrics.jsonl")]
    assert rows[0]["step"] == 0 and "dynamics/holdout_mse_elites" in rows[0]
    last = rows[-1]
    assert last["step"] == 1000
    for key in ("eval/d4rl_normalized_score", "eval/normalized_score", *WATCHED[algo]):
        assert key in last, key
    assert json.load(open(run / "args.json"))["release_commit"]
    assert json.load(open(out / "status.json"))["status"] == "finished"
    saved = torch.load(run / "dynamics" / "model.p", weights_only=True)
    assert release_model.is_release_model(saved)
    expert = common.read_d4rl_hdf5(str(run / "expert_episodes.hdf5"))
    assert len(common.split_trajectories(expert)) == 10  # the release's --num-expert-trajs


def fake_run(root, arm, seed, evals, final, total=50_000, algo="irmirl", **args):
    """A run folder of `arm` (args.json + metrics.jsonl) named as `algo`'s runs are (arm R: the
    release's): 10-episode evaluations `evals` (step -> score) and the final one at `total`."""
    name = f"{algo}-walker2d-medium-replay-s{seed}-20261225-000000"
    if arm.startswith("R"):
        name, args = "release-" + name, args | {"script": "release", "algo": algo}
    folder = root / arm / f"{algo}-s{seed}" / name
    folder.mkdir(parents=True)
    values = {"env": "walker2d", "dataset": "medium-replay", "seed": seed, "total_steps": total}
    (folder / "args.json").write_text(json.dumps(values | args))
    rows = [{"step": 0, "dynamics/holdout_mse_elites": 0.07}]
    rows += [{"step": s, "eval/d4rl_normalized_score": v} for s, v in sorted(evals.items())]
    if final is not None:  # None: a run still going
        scores = {"eval/d4rl_normalized_score": final, "eval/normalized_score": final}
        rows += [{"step": total, **scores, "values/q_expert": 1.0, "losses/td": 2.0}]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def ab_verdict(root, line="Verdict"):
    sys.path.insert(0, os.path.join(ROOT, "tools", "bench"))
    from tools.bench import release_ab_report

    release_ab_report.main(release_ab_report.parse_args([str(root), "--no-figures"]))
    return (root / "report" / "ab.md").read_text().split(f"{line}: ")[1].splitlines()[0]


def test_ab_verdict_follows_the_rule_fixed_in_issue_46(tmp_path):
    """Arm B's late mean (the 10-episode evaluations of the run's second half, over seeds) within
    max(10, the larger seed spread of R and B) of arm R's clears the loop; else bisect; without
    both arms finished, no verdict. The first half and the final evaluation do not count."""
    late = lambda v: {s: v for s in range(26_000, 50_000, 2000)} | {2000: -50.0}  # noqa: E731
    fake_run(tmp_path, "R", 1, late(80.0), final=0.0)
    assert ab_verdict(tmp_path).startswith("pending")
    fake_run(tmp_path, "R", 2, late(90.0), final=0.0)
    fake_run(tmp_path, "B", 1, late(70.0), final=100.0)
    fake_run(tmp_path, "B", 2, late(72.0), final=100.0)
    # R 85, B 71: gap -14 beyond max(10, spread 10)
    assert "not cleared" in ab_verdict(tmp_path)
    for seed, v in ((1, 60.0), (2, 90.0)):  # B 75 with a spread of 30
        shutil.rmtree(tmp_path / "B" / f"irmirl-s{seed}")
        fake_run(tmp_path, "B", seed, late(v), final=0.0)
    verdict = ab_verdict(tmp_path)
    assert "**cleared**" in verdict and "tolerance 30.0" in verdict
    fake_run(tmp_path, "R-models", 1, {}, final=0.0, pretrain_only=True)  # no arm
    assert ab_verdict(tmp_path) == verdict
    assert "R-models" not in (tmp_path / "report" / "ab.md").read_text()
    fake_run(tmp_path, "B", 3, late(0.0), final=None)  # still going: left out, and said
    assert ab_verdict(tmp_path) == verdict.replace("seeds)", "seeds; 1 unfinished left out)")


def test_ab_defaults_reading_follows_the_rules_second_part(tmp_path):
    """D against B on the seeds both finished, by the same tolerance, says what our defaults
    cost or gain; where they cost, arm F splits the gap into the flags' part (D - F) and the
    model's (F - B), on the seeds all three finished."""
    late = lambda v: {s: v for s in range(26_000, 50_000, 2000)}  # noqa: E731
    defaults = lambda: ab_verdict(tmp_path, "Defaults")  # noqa: E731
    fake_run(tmp_path, "B", 1, late(70.0), final=0.0)
    fake_run(tmp_path, "D", 2, late(10.0), final=0.0)  # no seed in common with B
    assert defaults().startswith("pending")
    fake_run(tmp_path, "D", 1, late(50.0), final=0.0)
    fake_run(tmp_path, "B", 2, late(20.0), final=None)  # unfinished: seed 2 is not compared
    text = defaults()
    assert text.startswith("D 50.0 vs B 70.0 (seed 1): gap -20.0, tolerance 10.0 -> our "
                           "defaults cost; run arm F")  # fmt: skip
    fake_run(tmp_path, "F", 1, late(65.0), final=0.0)
    assert defaults().endswith("F 65.0 (seed 1): the flags account for -15.0 (D - F), the "
                               "model and expert split for -5.0 (F - B)")  # fmt: skip
    shutil.rmtree(tmp_path / "D" / "irmirl-s1")
    fake_run(tmp_path, "D", 1, late(85.0), final=0.0)
    assert "-> our defaults gain;" in defaults()
    shutil.rmtree(tmp_path / "D" / "irmirl-s1")
    fake_run(tmp_path, "D", 1, late(75.0), final=0.0)
    assert "gap +5.0, tolerance 10.0 -> no measurable cost" in defaults()


def test_ab_report_keeps_rmirl_apart_with_its_own_columns(tmp_path):
    """RMIRL's arms (item 4) are a task of their own beside i-RMIRL's on the same data, their
    verdict by the same rule from their own runs, their table with Q and the learned reward."""
    late = lambda v: {s: v for s in range(26_000, 50_000, 2000)}  # noqa: E731
    fake_run(tmp_path, "R", 1, late(80.0), final=0.0)
    fake_run(tmp_path, "B", 1, late(75.0), final=0.0)
    fake_run(tmp_path, "R", 1, late(60.0), final=0.0, algo="rmirl")
    fake_run(tmp_path, "B", 1, late(10.0), final=0.0, algo="rmirl")
    ab_verdict(tmp_path)
    report = (tmp_path / "report" / "ab.md").read_text()
    irmirl_part, rmirl_part = report.split("### rmirl: walker2d medium-replay")
    assert "**cleared**" in irmirl_part.split("Verdict: ")[1] and "TD 10k" in irmirl_part
    assert "**not cleared**" in rmirl_part and "B 10.0 vs R 60.0" in rmirl_part
    assert "r expert 10k / 30k / 50k" in rmirl_part and "TD 10k" not in rmirl_part
