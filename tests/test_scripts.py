"""The script contract: one parametrised file over every algorithm script present.

Every script (bc.py, irmirl.py, rmirl.py, recoil.py, ibc.py) is picked up as soon as
it exists and must pass all of these. A script's own file `tests/test_<script>.py`
holds only its math and golden values, plus `TINY_FLAGS`: the script-specific flags
that make a run of a few dozen steps take seconds (small batches, short rollouts).
"""

import importlib
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import common
from tools import datasets

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ALGORITHMS = ("bc", "irmirl", "rmirl", "recoil", "ibc")
PRESENT = [name for name in ALGORITHMS if os.path.exists(os.path.join(ROOT, f"{name}.py"))]

# The shared flag vocabulary (SPEC): the same names in every script, the same defaults, or
# the paper's per-algorithm value where it differs (Appendix C: 10 expert trajectories for
# the model-based methods, 20 for the others; training lengths of Table 2 / Appendix C).
SHARED_FLAGS = {
    "env": "hopper",
    "dataset": "medium-replay",
    "expert_dataset": "expert",
    "num_expert_trajs": {"irmirl": 10, "rmirl": 10, "recoil": 20, "ibc": 20, "bc": 20},
    "allow_terminated_demos": False,
    "seed": 1,
    "total_steps": {
        "irmirl": 1_000_000,
        "rmirl": 1_000_000,
        "recoil": 500_000,
        "ibc": 500_000,
        "bc": 200_000,
    },
    "eval_every": 10_000,
    "eval_episodes": 10,
    "final_eval_episodes": 30,
    "device": "auto",
    "threads": 2,
    "data_dir": None,
    "out": "runs",
    "save_model": False,
    "resume": None,
    "checkpoint_every": None,
    "log_every": 1000,
    "benchmark": 0,
    "track": False,
    "no_progress": False,
}
COMMON_METRICS = (
    "eval/return",
    "eval/normalized_score",
    "eval/d4rl_normalized_score",
    "charts/updates_per_second",
)


def script(name):
    return importlib.import_module(name)


def tiny_flags(name):
    """The script's own speed flags, from tests/test_<name>.py (TINY_FLAGS)."""
    module = importlib.import_module(f"test_{name}")
    assert hasattr(module, "TINY_FLAGS"), (
        f"tests/test_{name}.py must define TINY_FLAGS (flags for a seconds-long run)"
    )
    return list(module.TINY_FLAGS)


def argv(name, files, out, cache, *extra):
    return [
        "--env", "hopper", "--dataset", files["suboptimal"], "--expert-dataset", files["expert"],
        "--num-expert-trajs", "10", "--total-steps", "40", "--eval-every", "20",
        "--log-every", "20", "--eval-episodes", "1", "--final-eval-episodes", "2", "--threads", "1",
        "--no-progress", "--out", str(out), "--data-dir", str(cache), *tiny_flags(name), *extra,
    ]  # fmt: skip


def run(name, files, out, cache, *extra):
    module = script(name)
    return module.main(module.parse_args(argv(name, files, out, cache, *extra)))


def only_run_dir(out):
    (folder,) = os.listdir(out)
    return os.path.join(out, folder)


def assert_same_state(a, b, path="checkpoint"):
    """Bit-identical nested state: tensors with torch.equal, everything else with ==."""
    if torch.is_tensor(a):
        assert torch.is_tensor(b) and a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert set(a) == set(b), (path, set(a) ^ set(b))
        for k in a:
            assert_same_state(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_state(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), path
    else:
        assert a == b, path


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """Data cache shared by the runs of this file (irmirl's pretrained dynamics land here once)."""
    return tmp_path_factory.mktemp("cache")


def test_every_algorithm_script_is_covered():
    assert {"bc", "irmirl"} <= set(PRESENT)


@pytest.mark.parametrize("name", PRESENT)
def test_shared_flags_have_one_name_and_default(name):
    args = vars(script(name).parse_args([]))
    for flag, default in SHARED_FLAGS.items():
        assert flag in args, f"{name}.py lacks the shared flag --{flag.replace('_', '-')}"
        expected = default[name] if isinstance(default, dict) else default
        assert args[flag] == expected, (name, flag, args[flag], expected)


@pytest.mark.parametrize("name", PRESENT)
def test_parse_args_is_build_parser_and_parse_flags_leaves_the_disk_alone(name, tmp_path):
    """parse_args(argv) is build_parser().parse_args(argv); parse_flags (tools/sweep.py's) runs the
    checks across flags and the env's defaults, not what a run checks on its disk."""
    parser = script(name).build_parser()
    argv = ["--env", "walker2d", "--out", str(tmp_path)]
    assert vars(parser.parse_args(argv)) == vars(script(name).parse_args(argv))
    assert vars(parser.parse_flags(argv)) == vars(script(name).parse_args(argv))
    assert (
        parser.option("--total-steps").default
        == parser.get_default("total_steps")
        == SHARED_FLAGS["total_steps"][name]
    )
    assert parser.option("--no-such-flag") is None
    (tmp_path / "file").write_text("")
    unwritable = ["--out", str(tmp_path / "file" / "runs")]
    assert parser.parse_flags(unwritable).out == unwritable[1]
    with pytest.raises(common.UserError, match="--out"):
        parser.parse_args(unwritable)


@pytest.mark.parametrize("name", PRESENT)
def test_smoke_run_finite_losses_common_metrics_and_files(name, hopper_files, tmp_path, cache):
    metrics = run(name, hopper_files, tmp_path, cache, "--save-model")
    losses = {k: v for k, v in metrics.items() if k.startswith("losses/")}
    assert losses, f"{name}.main returned no losses/... metric"
    for key, value in {**losses, **{k: metrics[k] for k in COMMON_METRICS}}.items():
        assert np.isfinite(value), (name, key, value)
    assert metrics["charts/updates_per_second"] > 0
    folder = only_run_dir(tmp_path)
    assert {"metrics.jsonl", "checkpoint.pt", "model.pt", "args.json"} <= set(os.listdir(folder))
    logged = [json.loads(line) for line in open(os.path.join(folder, "metrics.jsonl"))]
    assert [r["step"] for r in logged if "eval/return" in r] == [20, 40]
    assert all(np.isfinite(v) for r in logged for v in r.values())
    model = torch.load(os.path.join(folder, "model.pt"), weights_only=False)
    assert model["obs_mean"].shape == (11,) and model["obs_std"].shape == (11,) and "actor" in model


@pytest.mark.parametrize("name", PRESENT)
def test_the_last_steps_are_logged_when_total_steps_is_no_multiple_of_log_every(
    name, hopper_files, tmp_path, cache
):
    """--total-steps 30 with --log-every 20: steps 21-30 are a log period of their own (their
    means, not step 20's again, in the final row), evaluated and checkpointed at 30."""
    run(name, hopper_files, tmp_path, cache, "--total-steps", "30")
    folder = only_run_dir(tmp_path)
    rows = [json.loads(line) for line in open(os.path.join(folder, "metrics.jsonl"))]
    losses = {}
    for r in rows:
        losses.setdefault(r["step"], []).append({k: v for k, v in r.items() if "losses/" in k})
    (at_20,) = [x for x in losses[20] if x]  # the eval row has none
    assert all(x.keys() == at_20.keys() and x != at_20 for x in losses[30])
    assert [r["step"] for r in rows if "eval/return" in r] == [20, 30]
    ckpt = torch.load(os.path.join(folder, "checkpoint.pt"), weights_only=False)
    assert ckpt["step"] == 30


@pytest.mark.parametrize("name", PRESENT)
def test_updates_per_second_leaves_out_evaluation_and_checkpoints(
    name, hopper_files, tmp_path, cache, monkeypatch
):
    """charts/updates_per_second is training throughput (tools/sweep.py prices the full Table 1
    with it): the evaluation and the checkpoint at step 20 stay out of the period (20, 40].
    On a clock that moves only while they run (1000 s each), that period took no time at all;
    counted in, its 20 updates would log 20 / 2000 s = 0.01 updates/s. The clock is the test's
    own, so that the machine's speed and load have no say in the result."""
    clock = [0.0]
    monkeypatch.setattr(time, "perf_counter", lambda: clock[0])

    def slow(real):
        def call(*args, **kwargs):
            clock[0] += 1000.0
            return real(*args, **kwargs)

        return call

    for fn in ("evaluate", "save_training_state"):
        monkeypatch.setattr(common, fn, slow(getattr(common, fn)))
    run(name, hopper_files, tmp_path, cache)
    logged = [
        json.loads(line) for line in open(os.path.join(only_run_dir(tmp_path), "metrics.jsonl"))
    ]
    speed = {
        r["step"]: r["charts/updates_per_second"]
        for r in logged
        if "charts/updates_per_second" in r
    }
    # 20 updates over the 1e-9 s floor of a zero period
    assert clock[0] >= 2000 and speed[40] > 1e6, speed


@pytest.mark.parametrize("name", PRESENT)
def test_same_seed_same_metrics(name, hopper_files, tmp_path):
    # a fresh cache: the first run pretrains what it pretrains, the second loads it
    cache = tmp_path / "cache"
    a = run(name, hopper_files, tmp_path / "a", cache, "--total-steps", "20")
    b = run(name, hopper_files, tmp_path / "b", cache, "--total-steps", "20")
    c = run(name, hopper_files, tmp_path / "c", cache, "--total-steps", "20", "--seed", "2")
    for m in (a, b, c):
        m.pop("charts/updates_per_second")
    assert a == b
    assert any(a[k] != c[k] for k in a if k.startswith("losses/")), "--seed changes nothing"


@pytest.mark.parametrize("name", PRESENT)
def test_resume_is_bit_identical_to_an_uninterrupted_run(name, hopper_files, tmp_path, cache):
    extra = ("--checkpoint-every", "20", "--eval-every", "40")
    run(name, hopper_files, tmp_path / "full", cache, *extra)
    run(name, hopper_files, tmp_path / "half", cache, "--total-steps", "20", *extra)
    checkpoint = os.path.join(only_run_dir(tmp_path / "half"), "checkpoint.pt")
    shutil.copy(checkpoint, tmp_path / "at20.pt")
    run(name, hopper_files, tmp_path / "half", cache, "--resume", checkpoint, *extra)
    # as if that run had been killed after its checkpoint at 20 and resumed from it: the steps
    # it logged past 20 are logged again, and must then appear once
    shutil.copy(tmp_path / "at20.pt", checkpoint)
    run(name, hopper_files, tmp_path / "half", cache, "--resume", checkpoint, *extra)
    full = torch.load(
        os.path.join(only_run_dir(tmp_path / "full"), "checkpoint.pt"), weights_only=False
    )
    resumed = torch.load(checkpoint, weights_only=False)
    assert full["step"] == resumed["step"] == 40
    full.pop("args"), resumed.pop("args")  # differ by --resume only
    assert_same_state(full, resumed)

    def logged(out):  # every metric but the wall-clock ones
        with open(os.path.join(only_run_dir(out), "metrics.jsonl")) as f:
            rows = [json.loads(line) for line in f]
        return [{k: v for k, v in r.items() if "per_second" not in k} for r in rows]

    # (the 20-step run also evaluated its last step, 20, which the uninterrupted run did not)
    after_20 = [[r for r in logged(tmp_path / out) if r["step"] > 20] for out in ("half", "full")]
    assert after_20[0] == after_20[1]


@pytest.mark.parametrize("name", PRESENT)
def test_a_run_records_its_datas_sha256_and_a_resume_refuses_other_bytes(
    name, hopper_files, tmp_path, cache
):
    """args.json names the bytes of each dataset the run loaded; a resume on a file of the same
    name and dimensions but other contents (another env's, a rebuild that came out different)
    is refused before anything is written."""
    files = {}
    for role, path in hopper_files.items():
        files[role] = str(tmp_path / os.path.basename(path))
        shutil.copy(path, files[role])
    extra = ("--total-steps", "20", "--checkpoint-every", "20", "--eval-every", "20")
    run(name, files, tmp_path / "r", cache, *extra)
    folder = only_run_dir(tmp_path / "r")
    with open(os.path.join(folder, "args.json")) as f:
        recorded = json.load(f)["data_sha256"]
    expected = {"expert": common.array_fingerprint(common.read_d4rl_hdf5(files["expert"]))}
    if name not in ("bc", "ibc"):
        expected["suboptimal"] = common.array_fingerprint(
            common.read_d4rl_hdf5(files["suboptimal"])
        )
    assert recorded == expected
    data = common.read_d4rl_hdf5(files["expert"])
    data["observations"][3, 0] += 0.5
    datasets.write_d4rl_hdf5(files["expert"], data)
    before = open(os.path.join(folder, "metrics.jsonl")).read()
    checkpoint = os.path.join(folder, "checkpoint.pt")
    with pytest.raises(common.UserError, match="trained on other data \\(expert sha256"):
        run(name, files, tmp_path / "r", cache, "--resume", checkpoint, "--total-steps", "40")
    assert open(os.path.join(folder, "metrics.jsonl")).read() == before


KILLED_AFTER_CHECKPOINT = """
import os, sys
sys.path.insert(0, {root!r})
import common, {name} as script
save = common.save_training_state
def save_then_die(path, step, *a, **k):
    save(path, step, *a, **k)
    if step == {at}:
        os._exit(9)  # killed: no cleanup, no final row
common.save_training_state = save_then_die
script.main(script.parse_args({argv!r}))
"""


@pytest.mark.parametrize("name", PRESENT)
def test_a_run_killed_inside_a_log_period_resumes_to_the_uninterrupted_rows(
    name, hopper_files, tmp_path, cache
):
    """Killed at step 15, after its checkpoint and after the adversarial phase of step 10 (the
    model-based scripts), before the log row of step 20: resumed, its metrics.jsonl holds the
    uninterrupted run's rows, row for row (the speed columns aside): the open period's means
    and the last adversarial losses travel with the checkpoint."""
    extra = ("--checkpoint-every", "15", "--eval-every", "40", "--log-every", "20")
    if name in ("irmirl", "rmirl"):
        extra += ("--adv-every", "10")
    run(name, hopper_files, tmp_path / "full", cache, *extra)
    killed = argv(name, hopper_files, tmp_path / "half", cache, *extra)
    code = KILLED_AFTER_CHECKPOINT.format(root=ROOT, name=name, at=15, argv=killed)
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 9, done.stderr[-2000:]
    checkpoint = os.path.join(only_run_dir(tmp_path / "half"), "checkpoint.pt")
    assert torch.load(checkpoint, weights_only=False)["step"] == 15
    run(name, hopper_files, tmp_path / "half", cache, "--resume", checkpoint, *extra)

    def rows(out):
        with open(os.path.join(only_run_dir(out), "metrics.jsonl")) as f:
            return [
                {k: v for k, v in json.loads(line).items() if "per_second" not in k} for line in f
            ]

    assert rows(tmp_path / "half") == rows(tmp_path / "full")


BAD_FLAGS = [
    (["--total-steps", "0"], "--total-steps must be in (0, inf], got 0"),
    (["--eval-every", "-5"], "--eval-every must be in (0, inf], got -5"),
    (["--num-expert-trajs", "0"], "--num-expert-trajs must be in (0, inf], got 0"),
    (["--env", "ant"], "unknown env 'ant'; choose one of: hopper, halfcheetah, walker2d"),
    (["--seed", "x"], "invalid int value: 'x'"),
    (["--device", "tpu"], "invalid choice: 'tpu'"),
    (["--resume", "/nonexistent/checkpoint.pt"], "no such checkpoint file"),
    (["--benchmark", "-1"], "--benchmark must be in [0, inf], got -1"),
    (["--expert-dataset", "/nonexistent/expert.hdf5"], "does not exist"),
    (["--expert-dataset", "expertt"], "unknown dataset 'expertt'"),
    (["--num-expert-trajs", "5000"], "fewer than --num-expert-trajs 5000"),
]


@pytest.mark.parametrize("flags,message", BAD_FLAGS, ids=[" ".join(f) for f, _ in BAD_FLAGS])
@pytest.mark.parametrize("name", PRESENT)
def test_bad_input_is_one_line_exit_2_nothing_written(
    name, flags, message, hopper_files, tmp_path, capsys
):
    out, cache = tmp_path / "out", tmp_path / "cache"
    module = script(name)
    with pytest.raises(SystemExit) as exit_:
        common.run_cli(module.main, module.parse_args, argv(name, hopper_files, out, cache, *flags))
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and message in err, err
    assert not out.exists() or os.listdir(out) == []


@pytest.mark.parametrize("name", PRESENT)
def test_command_line_entry_point_errors_in_one_line(name, tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, f"{name}.py"),
            "--total-steps",
            "0",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert r.returncode == 2
    assert r.stderr.strip() == "error: --total-steps must be in (0, inf], got 0 (see --help)"
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("name", PRESENT)
def test_benchmark_prints_updates_per_second_and_writes_nothing(
    name, hopper_files, tmp_path, capsys
):
    out, cache = tmp_path / "out", tmp_path / "cache"
    metrics = run(name, hopper_files, out, cache, "--benchmark", "5")
    assert metrics["charts/updates_per_second"] > 0
    assert "updates/s" in capsys.readouterr().out
    assert not out.exists() and (not cache.exists() or os.listdir(cache) == [])


@pytest.mark.parametrize("name", PRESENT)
def test_demonstrations_are_full_length_unless_terminated_ones_are_allowed(name, tmp_path, capsys):
    """An expert file whose episodes all end in a termination has no full-length demonstration:
    every script refuses it in one line naming the flag, and runs with --allow-terminated-demos."""
    from conftest import rollout_d4rl

    # random actions: every episode falls
    falls = rollout_d4rl("hopper", 1500, 7, max_episode_steps=10_000)
    assert not falls["timeouts"].any()
    path = str(tmp_path / "falls.hdf5")
    datasets.write_d4rl_hdf5(path, falls)
    files = {"expert": path, "suboptimal": path}
    module = script(name)
    with pytest.raises(SystemExit):
        common.run_cli(
            module.main, module.parse_args, argv(name, files, tmp_path / "a", tmp_path / "cache")
        )
    assert "--allow-terminated-demos" in capsys.readouterr().err
    metrics = run(
        name,
        files,
        tmp_path / "b",
        tmp_path / "cache",
        "--allow-terminated-demos",
        "--total-steps",
        "20",
    )
    assert np.isfinite(metrics["eval/return"])


def test_the_gpu_benchmark_runs_every_script_on_the_cpu_fallback(tmp_path, monkeypatch):
    """tools/bench/gpu_bench.py (the GPU check's timing table) on the CPU: every script and i-RMIRL
    under --compile time a few steps and land in its table; without CUDA it refuses 'cuda'."""
    monkeypatch.syspath_prepend(
        os.path.join(ROOT, "tools", "bench")
    )  # tools/bench/ is not a package
    from tools.bench import gpu_bench

    out = tmp_path / "table.json"
    rows = gpu_bench.main(
        ["--device", "cpu", "--steps", "2", "--compile-modes", "default", "--out", str(out)]
    )
    assert [(r["script"], r["flags"]) for r in rows] == [(s, "") for s in gpu_bench.SCRIPTS] + [
        ("irmirl", "--compile default")
    ]
    assert all(r["updates_per_second"] > 0 for r in rows) and json.loads(out.read_text()) == rows
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit):
            gpu_bench.parse_args([])


def test_the_penalty_skip_ab_times_both_sides_and_restores_the_decision(monkeypatch):
    """tools/bench/penalty_skip_ab.py (docs/irmirl.md's flat-hinge timing) runs both sides of its
    A/B and leaves irmirl.py's own decision in place for whatever runs next."""
    monkeypatch.syspath_prepend(
        os.path.join(ROOT, "tools", "bench")
    )  # tools/bench/ is not a package
    from tools.bench import penalty_skip_ab

    decide = common.penalty_is_backpropagated
    speeds = penalty_skip_ab.main(["--rounds", "1", "--steps", "3", "--rows", "2000"])
    assert set(speeds) == {"always backpropagated", "left out while flat"}
    assert all(len(v) == 1 and v[0] > 0 for v in speeds.values())
    assert common.penalty_is_backpropagated is decide


def test_the_release_side_by_side_script_uses_real_flags_and_refuses_without_the_release(
    monkeypatch,
):
    """tools/bench/release_side_by_side.py: the flags it gives irmirl.py for the release's work per
    step are irmirl.py's and parse together; without the release installed, the driver and the
    worker each stop with one line naming the fix."""
    monkeypatch.syspath_prepend(
        os.path.join(ROOT, "tools", "bench")
    )  # tools/bench/ is not a package
    import irmirl
    from tools.bench import release_side_by_side as side

    args = irmirl.build_parser().parse_flags(side.RELEASE_WORK)
    assert args.separate_td_batch and args.zero_init_critic and args.adv_steps == 100
    script = os.path.join(ROOT, "tools", "bench", "release_side_by_side.py")
    for flags, said in (
        (["--release-python", sys.executable], "cannot import the release"),
        (["--release-python", "/no/such/python"], "cannot import the release"),
        (["--worker", "--dataset", "x", "--expert-dataset", "y"], "the release is not importable"),
    ):
        out = subprocess.run([sys.executable, script, *flags], capture_output=True, text=True)
        text = (out.stdout + out.stderr).strip()
        assert out.returncode != 0 and said in text and len(text.splitlines()) == 1, text
