"""tools/transfer.py: each learned reward is what its script trains on, the shifted dynamics are
the MuJoCo fields named, bad input is one line, and a seconds-long run end to end.

The reward tests compare tools/transfer.py's reward functions with the training code of irmirl.py,
rmirl.py and recoil.py on the same batch and the same a' ~ pi(.|s') samples (the same seed):
the training code's own diagnostics give the reward of each row of a one-row batch."""

import json
import os

import mujoco
import numpy as np
import pytest
import torch
from test_scripts import SHARED_FLAGS, only_run_dir
from test_scripts import run as run_script

import common
import irmirl
import recoil
import rmirl
from tools import datasets, transfer

f64 = torch.float64
OBS, ACT = 3, 2
# the flags of a seconds-long SAC run
TINY_FLAGS = [
    "--total-steps", "60", "--learning-starts", "20", "--batch-size", "16", "--eval-every", "30",
    "--log-every", "30", "--eval-episodes", "1", "--final-eval-episodes", "2", "--threads", "1",
    "--no-progress",
]  # fmt: skip


def rows(n, seed, terminal_rows=()):
    g = torch.Generator().manual_seed(seed)
    batch = {
        "observations": torch.randn(n, OBS, generator=g, dtype=f64),
        "actions": torch.rand(n, ACT, generator=g, dtype=f64) * 1.8 - 0.9,
        "next_observations": torch.randn(n, OBS, generator=g, dtype=f64),
        "terminals": torch.zeros(n, dtype=f64),
    }
    batch["terminals"][list(terminal_rows)] = 1
    return batch


def row(batch, i):
    return {k: v[i : i + 1] for k, v in batch.items()}


def nets(module, critic_in=OBS, heads=2, seed=0):
    """float64 actor, critic and target critic of `module`, the critics' rewards away from zero."""
    torch.manual_seed(seed)
    actor = module.Actor(OBS, ACT).double()
    critic, target = (module.Critic(critic_in, ACT, heads).double() for _ in range(2))
    with torch.no_grad():
        critic.layers[-1].bias.add_(torch.tensor([[[0.7]], [[-0.4]]])[:heads])
    return actor, critic, target


# ---------------------------------------------------------------- rewards = the training code's
@pytest.mark.parametrize("extra", [[], ["--use-terminals"], ["--q-clip", "0.05", "--num-q", "1"]])
def test_irmirl_reward_is_the_implicit_reward_of_its_td_term(extra):
    """irmirl.critic_loss_terms reports, per batch part, the implicit reward Q - gamma V(s') of
    its TD term (heads averaged); with one expert row and one rollout row that is each row's."""
    args = irmirl.parse_args(["--env", "hopper", "--gamma", "0.9", "--alpha", "0.3", *extra])
    actor, critic, target = nets(irmirl, heads=args.num_q)
    expert, rollout = rows(4, 1, terminal_rows=[2]), rows(4, 2, terminal_rows=[0])
    for i in range(4):
        torch.manual_seed(10 + i)
        _, diag = irmirl.critic_loss_terms(
            critic, target, actor, row(expert, i), row(rollout, i), args
        )
        both = {k: torch.cat([expert[k][i : i + 1], rollout[k][i : i + 1]]) for k in expert}
        torch.manual_seed(10 + i)  # the same a' ~ pi(.|s')
        r = transfer.irmirl_reward(
            critic, target, actor, both["observations"], both["actions"], both["next_observations"],
            both["terminals"], args,
        )  # fmt: skip
        training = torch.stack(
            [diag["values/implicit_reward_expert"], diag["values/implicit_reward_rollout"]]
        )
        torch.testing.assert_close(r, training, rtol=1e-12, atol=1e-12)
    assert r.abs().min() > 1e-3  # a reward away from zero: the comparison means something


@pytest.mark.parametrize("extra", [[], ["--reward-clip", "0.05"]])
def test_rmirl_reward_is_the_reward_its_critic_is_trained_on(extra):
    """rmirl.critic_loss_terms reports the mean learned reward of its policy batch; of a one-row
    batch, that row's."""
    args = rmirl.parse_args(["--env", "hopper", *extra])
    actor, critic, target = nets(rmirl)
    torch.manual_seed(3)
    reward_net = rmirl.Critic(OBS, ACT, heads=1).double()
    with torch.no_grad():
        reward_net.layers[-1].bias.fill_(0.3)
    batch = rows(5, 4, terminal_rows=[1])
    r = transfer.rmirl_reward(reward_net, batch["observations"], batch["actions"], args)
    for i in range(5):
        b = row(batch, i) | {"n_data": 1}
        _, diag = rmirl.critic_loss_terms(
            critic, target, actor, reward_net, b, args, torch.tensor(0.1, dtype=f64)
        )
        torch.testing.assert_close(r[i], diag["values/reward_policy_batch"], rtol=1e-12, atol=1e-12)
    if extra:
        assert (r.abs() == 0.05).all()  # the clip binds, as in training


@pytest.mark.parametrize("extra", [[], ["--no-absorbing"], ["--q-clip", "0.05"]])
def test_recoil_reward_is_the_implicit_reward_of_its_td_term(extra):
    """recoil.critic_loss_terms reports the implicit reward Q - gamma (1-d) V(s') of its expert
    and offline rows (heads averaged); with one row each, each row's. A terminated s' is the
    absorbing state of the critic's input."""
    args = recoil.parse_args(["--env", "hopper", "--gamma", "0.9", *extra])
    actor, critic, target = nets(recoil, critic_in=OBS + int(args.absorbing))
    expert, offline = rows(4, 5, terminal_rows=[1]), rows(4, 6, terminal_rows=[0, 3])
    for b in (expert, offline):
        b["absorbing"] = torch.zeros(4, dtype=f64)
    for i in range(4):
        torch.manual_seed(20 + i)
        _, diag = recoil.critic_loss_terms(
            critic, target, actor, row(expert, i), row(offline, i), args
        )
        both = {k: torch.cat([expert[k][i : i + 1], offline[k][i : i + 1]]) for k in expert}
        torch.manual_seed(20 + i)
        r = transfer.recoil_reward(
            critic, target, actor, both["observations"], both["actions"], both["next_observations"],
            both["terminals"], args,
        )  # fmt: skip
        training = torch.stack(
            [diag["values/implicit_reward_expert"], diag["values/implicit_reward_offline"]]
        )
        torch.testing.assert_close(r, training, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- shifts
def test_parse_shift_reads_name_and_positive_factor():
    assert transfer.parse_shift("torso-mass=1.5") == ("torso-mass", 1.5)
    assert transfer.parse_shift("Gravity=0.8") == ("gravity", 0.8)
    for bad in (
        "torso-mass",
        "torso-mass=",
        "=1.5",
        "friction=abc",
        "friction=0",
        "friction=-1",
        "gravity=inf",
    ):
        with pytest.raises(Exception, match="NAME=FACTOR"):
            transfer.parse_shift(bad)


def test_hopper_offers_its_bodies_masses_and_the_global_fields():
    env = common.make_env("hopper")
    names = transfer.shift_names(env.unwrapped.model)
    assert names == [
        "torso-mass",
        "thigh-mass",
        "leg-mass",
        "foot-mass",
        "friction",
        "gravity",
        "damping",
        "gear",
    ]


def test_each_shift_scales_its_model_fields_and_nothing_else():
    base = common.make_env("hopper").unwrapped.model
    torso = mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_BODY, "torso")
    shifts = [
        ("torso-mass", 1.5),
        ("friction", 0.5),
        ("gravity", 0.8),
        ("damping", 2.0),
        ("gear", 0.7),
    ]
    model = transfer.make_shifted_env("hopper", shifts).unwrapped.model
    expected_mass = base.body_mass.copy()
    expected_mass[torso] *= 1.5
    np.testing.assert_array_equal(model.body_mass, expected_mass)
    np.testing.assert_array_equal(model.body_inertia[torso], 1.5 * base.body_inertia[torso])
    np.testing.assert_allclose(
        model.body_subtreemass[0], base.body_subtreemass[0] + 0.5 * base.body_mass[torso]
    )
    np.testing.assert_array_equal(model.geom_friction[:, 0], 0.5 * base.geom_friction[:, 0])
    # torsional, rolling
    np.testing.assert_array_equal(model.geom_friction[:, 1:], base.geom_friction[:, 1:])
    np.testing.assert_array_equal(model.opt.gravity, 0.8 * base.opt.gravity)
    np.testing.assert_array_equal(model.dof_damping, 2.0 * base.dof_damping)
    np.testing.assert_array_equal(model.actuator_gear[:, 0], 0.7 * base.actuator_gear[:, 0])
    # a fresh env is untouched: every env has its own model
    np.testing.assert_array_equal(
        common.make_env("hopper").unwrapped.model.body_mass, base.body_mass
    )


def trajectory(shifts, steps=100):
    env = transfer.make_shifted_env("hopper", shifts)
    obs, _ = env.reset(seed=3)
    rng, out = np.random.default_rng(0), [obs]
    for _ in range(steps):
        obs, _, term, _, _ = env.step(rng.uniform(-1, 1, 3))
        out.append(obs)
        if term:
            break
    return np.array(out)


def test_a_factor_of_one_is_the_unshifted_env_and_a_shift_changes_the_dynamics():
    plain = trajectory([])
    assert np.array_equal(
        trajectory([("torso-mass", 1.0), ("friction", 1.0), ("gravity", 1.0)]), plain
    )
    for shift in (("torso-mass", 1.5), ("friction", 0.5), ("gravity", 0.8), ("gear", 0.5)):
        shifted = trajectory([shift])
        n = min(len(shifted), len(plain))
        assert not np.allclose(shifted[:n], plain[:n]), shift


def test_evaluation_without_a_shift_is_the_projects_evaluation():
    """transfer.evaluate (shifted envs, raw observations) with no shift returns what
    common.evaluate (the scripts' evaluation, normalised observations) returns on the same seeds."""
    torch.manual_seed(0)
    actor = irmirl.Actor(11, 3)
    mean, std = (
        np.linspace(-1, 1, 11).astype(np.float32),
        np.linspace(0.5, 2, 11).astype(np.float32),
    )
    expected = common.evaluate(actor.act, "hopper", 3, 77, mean, std, torch.device("cpu"))[
        "returns"
    ]
    returns, _ = transfer.evaluate(
        transfer.policy_fn(actor, mean, std, torch.device("cpu")), "hopper", [], 3, 77
    )
    np.testing.assert_array_equal(returns, expected)


# ---------------------------------------------------------------- runs to transfer, end to end
@pytest.fixture(scope="module")
def irl_runs(hopper_files, tmp_path_factory):
    """Seconds-long runs of the three IRL scripts and of bc.py with --save-model (the
    contract's tiny runs)."""
    root, cache = tmp_path_factory.mktemp("irl-runs"), tmp_path_factory.mktemp("irl-cache")
    runs = {}
    for name in ("irmirl", "rmirl", "recoil", "bc"):
        run_script(name, hopper_files, root / name, cache, "--save-model")
        runs[name] = only_run_dir(root / name)
    return runs


def transfer_run(*flags):
    return transfer.main(transfer.parse_args([*TINY_FLAGS, *flags]))


@pytest.mark.parametrize("script", ["irmirl", "rmirl", "recoil"])
def test_save_model_stores_what_the_reward_needs(script, irl_runs):
    model = torch.load(os.path.join(irl_runs[script], "model.pt"), weights_only=False)
    assert model["script"] == script
    assert set(transfer.REWARD_NETS[script]) | {"actor", "obs_mean", "obs_std", "args"} <= set(
        model
    )
    run = transfer.load_irl_run(irl_runs[script], torch.device("cpu"))
    assert run.script == script and run.args.env == "hopper"


@pytest.mark.parametrize("script", ["irmirl", "rmirl", "recoil"])
def test_smoke_run_on_a_learned_reward(script, irl_runs, tmp_path):
    metrics = transfer_run("--run", irl_runs[script], "--shift", "torso-mass=1.5",
                           "--bc-run", irl_runs["bc"], "--out", str(tmp_path),
                           "--save-model")  # fmt: skip
    for name in ("eval", "zero_shot/expert", f"zero_shot/{script}", "zero_shot/bc"):
        for key in ("return", "normalized_score", "d4rl_normalized_score"):
            assert np.isfinite(metrics[f"{name}/{key}"]), (name, key)
    for key in (
        "losses/qf",
        "losses/actor",
        "losses/alpha",
        "charts/updates_per_second",
        "eval/reward_return",
    ):
        assert np.isfinite(metrics[key]), key
    folder = only_run_dir(tmp_path)
    assert os.path.basename(folder).startswith(f"transfer-hopper-{script}-torso-mass1.5-s1-")
    assert {"args.json", "metrics.jsonl", "shift.json", "model.pt"} <= set(os.listdir(folder))
    with open(os.path.join(folder, "shift.json")) as f:
        assert json.load(f)["shift"] == {"torso-mass": 1.5}
    logged = [json.loads(line) for line in open(os.path.join(folder, "metrics.jsonl"))]
    assert [r["step"] for r in logged if "eval/return" in r] == [30, 60]
    # the SAC actor, in the snapshot format
    _, meta = datasets.load_snapshot(os.path.join(folder, "model.pt"))
    assert meta["env"] == "hopper" and meta["step"] == 60


@pytest.mark.parametrize("reward", ["learned", "alive", "true"])
def test_sac_stores_the_reward_it_maximises(reward, irl_runs):
    """The replay buffer holds, for each (s, a, s') the shifted env produced, the run's learned
    reward of that transition, the constant bonus, or the env's own reward."""
    args = transfer.parse_args(
        [*TINY_FLAGS, "--reward", reward, "--run", irl_runs["irmirl"], "--alive-bonus", "2"]
    )
    run = transfer.setup(args)
    seen, real_step, real_reward = {"true": [], "calls": []}, run.env.step, run.reward_fn

    def step(action):
        out = real_step(action)
        seen["true"].append(out[1])
        return out

    def reward_fn(*inputs):
        seen["calls"].append((inputs, real_reward(*inputs)))
        return seen["calls"][-1][1]

    run.env.step, run.reward_fn = step, (reward_fn if real_reward else None)
    for t in range(30):
        transfer.train_step(run, args, t)
    buf = {k: v[:30].numpy() for k, v in run.sac.buf.items()}
    if reward == "true":
        np.testing.assert_array_equal(buf["rewards"], np.float32(seen["true"]))
        return
    assert len(seen["calls"]) == 30
    for t, ((obs, act, next_obs, terminated), r) in enumerate(seen["calls"]):
        np.testing.assert_array_equal(np.float32(obs[0]), buf["obs"][t])
        np.testing.assert_array_equal(np.float32(act[0]), buf["actions"][t])
        np.testing.assert_array_equal(np.float32(next_obs[0]), buf["next_obs"][t])
        assert terminated[0] == buf["terminals"][t] and np.float32(r[0]) == buf["rewards"][t]
    if reward == "alive":
        assert (buf["rewards"] == 2).all()


@pytest.mark.parametrize("script", ["irmirl", "rmirl", "recoil"])
def test_learned_reward_fn_is_the_kinds_reward_on_the_runs_normalised_observations(
    script, irl_runs
):
    """learned_reward_fn (raw env arrays) = the kind's reward function on observations
    normalised with the run's statistics, with the run's own flags and networks."""
    run = transfer.load_irl_run(irl_runs[script], torch.device("cpu"))
    rng = np.random.default_rng(9)
    obs, next_obs = rng.normal(0, 2, (2, 6, 11))  # raw hopper observations
    act, terminals = rng.uniform(-1, 1, (6, 3)), np.float32([0, 0, 1, 0, 0, 0])
    torch.manual_seed(0)
    got = transfer.learned_reward_fn(run, torch.device("cpu"))(obs, act, next_obs, terminals)
    mean, std = torch.as_tensor(run.obs_mean), torch.as_tensor(run.obs_std)
    o, o2 = ((torch.as_tensor(x, dtype=torch.float32) - mean) / std for x in (obs, next_obs))
    a, d = torch.as_tensor(act, dtype=torch.float32), torch.as_tensor(terminals)
    torch.manual_seed(0)
    if script == "rmirl":
        expected = transfer.rmirl_reward(run.reward, o, a, run.args)
    else:
        fn = transfer.irmirl_reward if script == "irmirl" else transfer.recoil_reward
        expected = fn(run.critic, run.critic_target, run.actor, o, a, o2, d, run.args)
    np.testing.assert_array_equal(got, expected.numpy())


def test_same_seed_same_metrics(irl_runs, tmp_path):
    a = transfer_run(
        "--run", irl_runs["recoil"], "--shift", "friction=0.5", "--out", str(tmp_path / "a")
    )
    b = transfer_run(
        "--run", irl_runs["recoil"], "--shift", "friction=0.5", "--out", str(tmp_path / "b")
    )
    for m in (a, b):
        m.pop("charts/updates_per_second")
    assert a == b


def test_resume_continues_from_the_checkpoint_with_the_same_flags(irl_runs, tmp_path, capsys):
    """--resume restores SAC, its buffer and the zero-shot metrics and runs on to --total-steps in
    the same folder (a new episode starts there: not bit-identical to an uninterrupted run);
    other flags are refused in one line."""
    flags = ("--run", irl_runs["rmirl"], "--shift", "gear=0.75", "--out", str(tmp_path / "out"))
    first = transfer_run(*flags, "--total-steps", "30")
    folder = only_run_dir(tmp_path / "out")
    checkpoint = os.path.join(folder, "checkpoint.pt")
    at30 = torch.load(checkpoint, weights_only=False)
    assert at30["step"] == 30 and at30["buffer"]["obs"].shape == (30, 11)
    with pytest.raises(SystemExit) as exit_:
        common.run_cli(
            transfer.main,
            transfer.parse_args,
            [*TINY_FLAGS, *flags[:3], "gear=0.5", "--resume", checkpoint],
        )
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(
        f"error: --resume {checkpoint}: the run was trained with other settings (--shift "
    )
    with pytest.raises(SystemExit):
        common.run_cli(
            transfer.main,
            transfer.parse_args,
            [*TINY_FLAGS, *flags, "--resume", folder, "--total-steps", "20"],
        )
    assert "is at step 30, past --total-steps 20" in capsys.readouterr().err
    final = transfer_run(*flags, "--resume", checkpoint)
    assert only_run_dir(tmp_path / "out") == folder
    at60 = torch.load(checkpoint, weights_only=False)
    assert at60["step"] == 60
    for k, v in at30["buffer"].items():
        assert torch.equal(at60["buffer"][k][:30], v), k
    assert {k: v for k, v in final.items() if k.startswith("zero_shot/")} == at30["zero_shot"]
    assert final["zero_shot/expert/return"] == first["zero_shot/expert/return"]
    logged = [json.loads(line) for line in open(os.path.join(folder, "metrics.jsonl"))]
    assert [r["step"] for r in logged if "eval/return" in r] == [30, 60]
    assert [r["step"] for r in logged if "zero_shot/expert/return" in r] == [0, 30, 60]


def test_zero_shot_only_and_the_baselines(irl_runs, tmp_path):
    none = transfer_run("--reward", "none", "--run", irl_runs["irmirl"], "--shift", "gravity=0.8",
                        "--out", str(tmp_path / "none"))  # fmt: skip
    assert set(none) == {
        f"zero_shot/{p}/{k}"
        for p in ("expert", "irmirl")
        for k in ("return", "normalized_score", "d4rl_normalized_score")
    }
    alive = transfer_run(
        "--reward", "alive", "--shift", "gravity=0.8", "--out", str(tmp_path / "alive")
    )
    assert np.isfinite(alive["eval/return"]) and "zero_shot/expert/return" in alive
    assert os.path.basename(only_run_dir(tmp_path / "alive")).startswith(
        "transfer-hopper-alive-gravity0.8-s1-"
    )


def test_benchmark_prints_updates_per_second_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    metrics = transfer_run("--reward", "true", "--benchmark", "5", "--out", str(out))
    assert metrics["charts/updates_per_second"] > 0
    assert "updates/s" in capsys.readouterr().out
    assert not out.exists()


def test_shared_flags_have_the_other_scripts_names_and_defaults():
    """tools/transfer.py has the shared flags that apply to it (no data flags: it reads no dataset),
    with the same defaults; --env defaults to the run's, --total-steps to SAC's env steps."""
    args = vars(transfer.parse_args([]))
    not_here = {
        "dataset",
        "expert_dataset",
        "num_expert_trajs",
        "allow_terminated_demos",
        "data_dir",
    }
    for flag in not_here:
        assert flag not in args, flag
    for flag, default in SHARED_FLAGS.items():
        if flag not in not_here | {"env", "total_steps"}:
            assert args[flag] == default, (flag, args[flag], default)
    assert args["env"] is None and args["reward"] == "true"


# ----------------------------------------------------- bad input: one line, exit 2, nothing written
def bad_input_cases(runs):
    bc_model = os.path.join(runs["bc"], "model.pt")
    return [
        (
            ["--shift", "foo=1.5"],
            "--shift foo: unknown for this env; choose from: torso-mass, thigh-mass",
        ),
        (["--shift", "thigh_left-mass=2"], "--shift thigh_left-mass: unknown for this env"),
        (
            ["--shift", "torso-mass=abc"],
            "'torso-mass=abc' is not NAME=FACTOR with a positive factor",
        ),
        (["--shift", "torso-mass=0"], "'torso-mass=0' is not NAME=FACTOR"),
        (["--shift", "torso-mass"], "'torso-mass' is not NAME=FACTOR"),
        (["--shift", "gravity=0.8", "--shift", "gravity=0.9"], "--shift gravity is given twice"),
        (["--reward", "learned"], "--reward learned needs --run RUN"),
        (
            ["--run", "/nonexistent/run"],
            "--run /nonexistent/run: no model.pt there; train the run with --save-model",
        ),
        (["--run", bc_model], "is not from irmirl.py, rmirl.py or recoil.py --save-model"),
        (["--run", runs["irmirl"], "--env", "walker2d"], "--env walker2d: the run"),
        (["--bc-run", "/nonexistent/bc"], "--bc-run /nonexistent/bc: no model.pt there"),
        (["--bc-run", os.path.join(runs["rmirl"], "args.json")], "--bc-run"),
        (
            ["--env", "walker2d", "--bc-run", runs["bc"]],
            f"--bc-run {runs['bc']}: BC learned hopper, not walker2d",
        ),
        (["--total-steps", "0"], "--total-steps must be in (0, inf], got 0"),
        (["--seed", "-1"], "--seed must be in [0, 4294967295], got -1"),
        (
            ["--resume", runs["bc"]],
            "checkpoint.pt is not a tools/transfer.py checkpoint; give one of its run folders",
        ),
        (["--resume", runs["bc"] + "/model.pt"], "is not a tools/transfer.py checkpoint"),
        (["--reward", "sparse"], "invalid choice: 'sparse'"),
    ]


def test_bad_input_is_one_line_exit_2_nothing_written(irl_runs, tmp_path, capsys):
    for i, (flags, message) in enumerate(bad_input_cases(irl_runs)):
        out = tmp_path / f"out{i}"
        with pytest.raises(SystemExit) as exit_:
            common.run_cli(
                transfer.main, transfer.parse_args, [*TINY_FLAGS, "--out", str(out), *flags]
            )
        assert exit_.value.code == 2, flags
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("error: ") and message in err, (
            flags,
            err,
        )
        assert not out.exists(), flags


def test_report_tables_each_reward_and_each_zero_shot_policy(irl_runs, tmp_path, capsys):
    """`tools/report.py transfer` puts each run's final true-reward scores in the row of the reward
    SAC maximised, beside the IRL run a learned reward came from, and every zero-shot policy's
    scores in the second table, beside the run of that policy, as the runs logged them."""
    from tools import report

    out = str(tmp_path / "runs")
    finals = {
        "i-RMIRL's implicit reward": transfer_run(
            "--run", irl_runs["irmirl"], "--bc-run", irl_runs["bc"], "--shift", "torso-mass=1.5",
            "--out", out,
        ),
        "the true reward (the ceiling)": transfer_run(
            "--reward", "true", "--shift", "torso-mass=1.5", "--out", out, "--seed", "2"
        ),
    }  # fmt: skip
    # a run that has not reached its --total-steps: no final scores, its last step shown
    transfer_run("--reward", "alive", "--shift", "torso-mass=1.5", "--out", out)
    folder = next(p for p in os.listdir(out) if "-alive-" in p)
    path = os.path.join(out, folder, "metrics.jsonl")
    kept = [line for line in open(path) if json.loads(line)["step"] <= 30]
    unfinished_at_30 = [json.loads(line) for line in kept if "eval/return" in line][-1][
        "eval/normalized_score"
    ]
    with open(path, "w") as f:
        f.writelines(kept)
    markdown = report.main(report.parse_args(["transfer", out, "--no-figures"]))
    assert os.path.isfile(os.path.join(out, "report", "transfer.md"))
    table = {}
    for line in markdown.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 12 and cells[0] == "hopper":
            table[cells[2]] = cells
    for label, final in finals.items():
        cells = table[label]
        assert cells[1] == "torso-mass=1.5" and cells[5] == "60"
        assert cells[6:9] == [f"{final[f'eval/{k}']:.1f}" for k in
                              ("return", "normalized_score", "d4rl_normalized_score")]  # fmt: skip
    learned = finals["i-RMIRL's implicit reward"]
    irl_run, bc_run = (os.path.basename(irl_runs[k]) for k in ("irmirl", "bc"))
    assert table["i-RMIRL's implicit reward"][3] == irl_run
    assert table["i-RMIRL's implicit reward"][10] == f"{learned['eval/reward_return']:.1f}"
    assert table["the true reward (the ceiling)"][3] == "-"  # no IRL run's reward
    assert table["the true reward (the ceiling)"][10] == "-"  # SAC maximised the true return
    assert table["the true reward (the ceiling)"][4] == "2"
    alive = table["a constant alive bonus (the floor)"]
    assert alive[5] == "60 (at 30)" and alive[6:9] == ["-", "-", "-"]
    assert alive[9] == f"{unfinished_at_30:.1f} (30)"  # its periodic evaluation stays
    zero = {}
    for line in markdown.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 8 and cells[0] == "hopper":
            zero[(cells[2], cells[4])] = cells[3:4] + cells[5:]
    for policy, name, run in (
        ("the shipped expert", "expert", "data/hopper"), ("i-RMIRL", "irmirl", irl_run),
        ("BC", "bc", bc_run),
    ):  # fmt: skip
        assert zero[(policy, "1")] == [run] + [
            f"{learned[f'zero_shot/{name}/{k}']:.1f}"
            for k in ("return", "normalized_score", "d4rl_normalized_score")
        ]
    assert ("the shipped expert", "2") in zero and ("BC", "2") not in zero


def test_transfer_curve_labels_name_the_shift_where_the_runs_differ_in_it():
    """A control run without the shift beside the shifted runs of the same reward gets its own
    label in transfer.png; where every run shares env, shift and seed, the label is the reward."""
    from tools import report

    shifted = dict(label="recoil", env="hopper", shift={"torso-mass": 1.5}, seed=1)
    control = dict(shifted, shift={"torso-mass": 1.0})
    ceiling = dict(shifted, label="true")
    runs = [shifted, control, ceiling]
    assert [report.transfer_curve_label(r, runs) for r in runs] == [
        "RECOIL's implicit reward (torso-mass=1.5)",
        "RECOIL's implicit reward (torso-mass=1)",
        "the true reward (the ceiling) (torso-mass=1.5)",
    ]
    assert report.transfer_curve_label(shifted, [shifted, ceiling]) == "RECOIL's implicit reward"
    other_seed = dict(ceiling, seed=2)
    assert report.transfer_curve_label(other_seed, [shifted, other_seed]).endswith("(seed 2)")


def test_the_committed_transfer_report_regenerates_and_is_the_docs():
    """results/transfer-hopper's runs give its committed transfer.md again, and docs/transfer.md
    quotes it verbatim (docs/results.md its SAC table): no number there drifts from the runs."""
    from tools import report

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    folder = os.path.join(root, "results", "transfer-hopper")
    with open(os.path.join(folder, "report", "transfer.md")) as f:
        committed = f.read().strip()
    assert report.transfer_markdown(report.transfer_runs(folder)).strip() == committed
    with open(os.path.join(root, "docs", "transfer.md")) as f:
        assert committed in f.read()
    sac_table = committed.split("\n\n")[0]  # docs/results.md quotes the SAC rows
    with open(os.path.join(root, "docs", "results.md")) as f:
        assert sac_table.count("| hopper |") >= 4 and sac_table in f.read()
