"""tools/sweep.py: grid expansion and presets, the scheduler's shared preparations, kill and
restart, the Ray and Slurm (submitit) launchers, and the report, on tiny runs of the real scripts.

The real runs use the `hopper_files` fixture and each script's TINY_FLAGS (tests/test_<algo>.py):
40 steps, a few seconds each. One uninterrupted sweep (the `reference` fixture) is the yardstick
the killed-and-restarted sweep and the other launchers are compared with.
"""

import contextlib
import fcntl
import importlib
import importlib.util
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import Future

import numpy as np
import pytest
import torch
from test_scripts import assert_same_state

import common
from tools import report, sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# two share a dynamics model
REAL = [a for a in ("irmirl", "rmirl", "bc") if a in sweep.present_algos()]
# the report's tables need no matplotlib (an optional extra); where it is
# absent they are tested alone
NO_FIGURES_WITHOUT_MATPLOTLIB = [] if importlib.util.find_spec("matplotlib") else ["--no-figures"]


def tiny_sets(algos):
    """Each script's TINY_FLAGS as --set ALGO:FLAG=VALUE (switches as =true)."""
    sets = []
    for algo in algos:
        flags = list(importlib.import_module(f"test_{algo}").TINY_FLAGS)
        i = 0
        while i < len(flags):
            takes_value = i + 1 < len(flags) and not flags[i + 1].startswith("--")
            sets += ["--set", f"{algo}:{flags[i][2:]}={flags[i + 1] if takes_value else 'true'}"]
            i += 2 if takes_value else 1
    return sets


def grid(files, sweep_dir, cache, algos=REAL, *extra):
    return [
        "--algos", ",".join(algos), "--envs", "hopper", "--datasets", files["suboptimal"],
        "--seeds", "1", "--set", f"expert-dataset={files['expert']}",
        "--set", "num-expert-trajs=10", "--set", "total-steps=40", "--set", "eval-every=20",
        "--set", "log-every=20", "--set", "eval-episodes=1", "--set", "final-eval-episodes=2",
        *tiny_sets(algos), "--data-dir", str(cache), "--sweep-dir", str(sweep_dir), "--poll", "0.1",
        "--progress-every", "5", *extra,
    ]  # fmt: skip


def run_sweep(*argv):
    return sweep.main(sweep.parse_args(list(argv)))


def final_rows(sweep_dir):
    """{run key: {step: metrics}} of a sweep, without the timing metric."""
    out = {}
    for key in os.listdir(sweep_dir):
        folder = sweep.run_folder(os.path.join(sweep_dir, key))
        if folder:
            rows = common.read_metrics(folder)
            out[key] = {
                s: {k: v for k, v in r.items() if k != "charts/updates_per_second"}
                for s, r in rows.items()
            }
    return out


def checkpoint(sweep_dir, key):
    state = torch.load(
        os.path.join(sweep.run_folder(os.path.join(sweep_dir, key)), "checkpoint.pt"),
        weights_only=False,
    )
    state.pop("args")  # differs by --resume and --out
    return state


@pytest.fixture(scope="module")
def reference(hopper_files, tmp_path_factory):
    """One uninterrupted sweep of irmirl, rmirl and bc (2 at a time), with
    its own dynamics cache."""
    root = tmp_path_factory.mktemp("reference")
    started = time.time()
    results = run_sweep(*grid(hopper_files, root / "sweep", root / "cache", REAL, "--jobs", "2"))
    return {
        "dir": root / "sweep",
        "cache": root / "cache",
        "results": results,
        "seconds": time.time() - started,
    }


# ---------------------------------------------------------------- the grid
def args_for(*argv):
    return sweep.parse_args([*argv, "--sweep-dir", "/tmp/unused-sweep"])


def test_table1_preset_is_the_papers_grid():
    runs = sweep.expand(args_for("--preset", "table1"))
    by_algo = {a: [r for r in runs if r["algo"] == a] for a in sweep.present_algos()}
    for algo, mine in by_algo.items():
        # BC and IBC learn from the expert data only: one run per env and seed
        # fills both dataset rows
        assert len(mine) == (9 if algo in sweep.IGNORES_DATASET else 18), algo
        assert {r["env"] for r in mine} == {"hopper", "halfcheetah", "walker2d"}
        assert {r["seed"] for r in mine} == {1, 2, 3}
        # defaults
        assert all("--total-steps" not in r["argv"] and "--threads" in r["argv"] for r in mine)
    assert len({r["key"] for r in runs}) == len(runs)
    if "irmirl" in by_algo:
        keys = {r["key"] for r in by_algo["irmirl"]}
        assert (
            "irmirl-hopper-medium-expert-s2" in keys and "irmirl-walker2d-medium-replay-s3" in keys
        )
        # the model-based runs (1M steps) go first
        assert runs[0]["algo"] in ("irmirl", "rmirl")


def test_fig2_preset_and_its_default_cell_is_table1s_run():
    runs = sweep.expand(args_for("--preset", "fig2"))
    assert len(runs) == 3 * 3 * 3 * 3 and {r["algo"] for r in runs} == {"irmirl"}
    keys = {r["key"] for r in runs}
    assert "irmirl-hopper-medium-expert-s1-expert-ratio=0-td-weight=2" in keys
    assert "irmirl-hopper-medium-expert-s1" in keys  # td 0.5, ratio 0.5: the defaults
    table1 = {
        r["key"]: r for r in sweep.expand(args_for("--preset", "table1", "--algos", "irmirl"))
    }
    assert "irmirl-hopper-medium-expert-s1" in table1
    cell = next(r for r in runs if r["key"].endswith("medium-expert-s1-expert-ratio=1-td-weight=1"))
    argv = cell["argv"]
    assert (
        argv[argv.index("--td-weight") + 1] == "1" and argv[argv.index("--expert-ratio") + 1] == "1"
    )


def test_a_set_flag_replaces_the_presets_axis_for_it():
    runs = sweep.expand(args_for("--preset", "fig2", "--envs", "hopper", "--set", "td-weight=2"))
    # the preset's expert-ratio axis stays; its TD weights give way to the one given
    assert len(runs) == 3 * 3 and len({r["key"] for r in runs}) == len(runs)
    for r in runs:
        argv = r["argv"]
        assert argv.count("--td-weight") == 1 and argv[argv.index("--td-weight") + 1] == "2"
        assert argv.count("--expert-ratio") == 1
    assert {r["key"] for r in runs if r["seed"] == 1} == {
        "irmirl-hopper-medium-expert-s1",
        "irmirl-hopper-medium-expert-s1-expert-ratio=0",
        "irmirl-hopper-medium-expert-s1-expert-ratio=1",
    }


def test_dry_run_names_a_run_the_folder_holds_with_other_flags(tmp_path, capsys):
    sweep.write_manifest(
        str(tmp_path), sweep.expand(args_for("--algos", "bc", "--budget", "0.01")), []
    )
    for budget, state in (("0.01", "new"), ("0.02", "held with other flags")):
        run_sweep("--algos", "bc", "--budget", budget, "--sweep-dir", str(tmp_path), "--dry-run")
        line = capsys.readouterr().out.splitlines()[0]
        assert line.split()[0] == "bc-hopper-expert-s1" and f" {state} " in line, line


def test_explicit_flags_narrow_a_preset():
    runs = sweep.expand(
        args_for("--preset", "table1", "--envs", "hopper", "--seeds", "7", "--algos", "bc,irmirl")
    )
    assert sorted(r["key"] for r in runs) == [
        "bc-hopper-expert-s7", "irmirl-hopper-medium-expert-s7", "irmirl-hopper-medium-replay-s7",
    ]  # fmt: skip


def test_set_builds_axes_per_algorithm_and_scopes():
    runs = sweep.expand(
        args_for("--algos", "bc,irmirl", "--seeds", "1,2", "--set", "td-weight=1,2",
                 "--set", "bc:batch-size=64,128", "--set", "irmirl:use-terminals=true,false")
    )  # fmt: skip
    bc = [r for r in runs if r["algo"] == "bc"]
    irmirl = [r for r in runs if r["algo"] == "irmirl"]
    # td-weight is not bc's; batch-size is scoped to bc
    assert len(bc) == 2 * 2 and len(irmirl) == 2 * 2 * 2
    assert "bc-hopper-expert-s1-batch-size=64" in {r["key"] for r in bc}
    on = next(
        r
        for r in irmirl
        if r["key"] == "irmirl-hopper-medium-replay-s2-td-weight=2-use-terminals=true"
    )
    off = next(r for r in irmirl if r["key"] == "irmirl-hopper-medium-replay-s2-td-weight=2")
    assert "--use-terminals" in on["argv"] and "--use-terminals" not in off["argv"]


def test_budget_scales_steps_and_evaluations():
    runs = {
        r["algo"]: r
        for r in sweep.expand(args_for("--preset", "table1", "--budget", "0.01", "--seeds", "1"))
    }

    def flag(algo, name):
        argv = runs[algo]["argv"]
        return int(argv[argv.index(name) + 1]) if name in argv else None

    assert (flag("bc", "--total-steps"), flag("bc", "--eval-every"), flag("bc", "--log-every")) == (
        2000,
        100,
        100,
    )
    if "irmirl" in runs:  # 1M -> 10k steps; evaluations capped at MAX_EVALS
        assert (flag("irmirl", "--total-steps"), flag("irmirl", "--eval-every")) == (10_000, 500)
        assert runs["irmirl"]["total_steps"] == 10_000
        # the critic's anneal shrinks with the steps (300 -> 3 epochs); pretraining, a budget of
        # gradient steps that does not grow with the data, stays as it is
        assert (
            flag("irmirl", "--dynamics-max-epochs"),
            flag("irmirl", "--critic-lr-anneal-epochs"),
        ) == (None, 3)
        assert (
            flag("rmirl", "--dynamics-max-epochs") is None
            and flag("bc", "--critic-lr-anneal-epochs") is None
        )
        # RMIRL shares i-RMIRL's model at the same budget: one pretraining, not two
        model = {
            a: {r for r in runs[a]["resources"] if r.startswith("dynamics:")}
            for a in ("irmirl", "rmirl")
        }
        assert runs["irmirl"]["key"].replace("irmirl", "rmirl") == runs["rmirl"]["key"]
        assert model["irmirl"] == model["rmirl"] and len(model["irmirl"]) == 1
        kept = sweep.expand(
            args_for("--algos", "irmirl", "--budget", "0.01", "--set", "dynamics-max-epochs=60")
        )
        assert kept[0]["argv"].count("--dynamics-max-epochs") == 1
        assert kept[0]["argv"][kept[0]["argv"].index("--dynamics-max-epochs") + 1] == "60"
    big = {r["algo"]: r for r in sweep.expand(args_for("--algos", "bc", "--budget", "0.5"))}
    argv = big["bc"]["argv"]
    assert (
        argv[argv.index("--total-steps") + 1] == "100000"
        and argv[argv.index("--eval-every") + 1] == "5000"
    )
    assert "--log-every" not in argv  # 1000 divides 5000
    given = sweep.expand(args_for("--algos", "bc", "--budget", "0.5", "--set", "total-steps=300"))[
        0
    ]["argv"]
    assert given.count("--total-steps") == 1 and given[given.index("--total-steps") + 1] == "300"


BAD = [
    (["--algos", "bc", "--set", "td-weight=1"], "--set td-weight: no flag --td-weight in bc.py"),
    (["--algos", "bc", "--set", "seed=1,2"], "--set seed: the sweep sets --seed itself"),
    (["--algos", "bc", "--set", "batch-size=x"], "--set batch-size=x: invalid int value 'x'"),
    (["--algos", "bc", "--set", "batch-size"], "write --set [algo:]flag=v1,v2"),
    (["--algos", "bc", "--set", "irmirl:td-weight=1"], "irmirl is not among --algos"),
    (
        ["--algos", "irmirl", "--set", "td-weight=1", "--set", "irmirl:td-weight=2"],
        "--set td-weight is given twice for irmirl.py; give its values once",
    ),
    (
        ["--algos", "bc", "--set", "total-steps=0"],
        "--set total-steps=0: must be in (0, inf], got 0",
    ),
    (
        ["--algos", "bc", "--set", "device=tpu"],
        "bc.py rejects a flag of the sweep: argument --device: invalid choice",
    ),
    (["--algos", "bc", "--envs", "ant"], "unknown env 'ant'"),
    (["--algos", "sac"], "sac.py is not in this checkout"),
    (["--seeds", "1"], "give --algos"),
    (["--algos", "bc", "--budget", "0"], "--budget must be in (0, inf], got 0.0"),
]


@pytest.mark.parametrize("argv,message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_line_exit_2_nothing_written(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        common.run_cli(sweep.main, sweep.parse_args, [*argv, "--sweep-dir", str(tmp_path / "s")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and message in err, err
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(
    "engine,launcher,extra", [("ray", "ray", "ray"), ("submitit", "slurm", "slurm")]
)
def test_a_missing_engine_names_its_extra(engine, launcher, extra, monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, engine, None)  # import fails as if not installed
    with pytest.raises(SystemExit):
        common.run_cli(
            sweep.main,
            sweep.parse_args,
            ["--algos", "bc", "--launcher", launcher, "--sweep-dir", str(tmp_path)],
        )
    err = capsys.readouterr().err.strip()
    assert (
        err
        == f"error: --launcher {launcher} needs {'Ray' if engine == 'ray' else 'submitit'}: pip "
        f'install -e ".[{extra}]"'
    )
    assert not os.path.exists(tmp_path / "sweep.json")


def test_a_sweep_folder_refuses_other_flags_for_its_runs(tmp_path):
    runs = sweep.expand(args_for("--algos", "bc", "--budget", "0.01"))
    sweep.write_manifest(str(tmp_path), runs, [])
    sweep.write_manifest(str(tmp_path), runs, [])  # the same sweep again: fine
    other = sweep.expand(args_for("--algos", "bc", "--budget", "0.02"))
    with pytest.raises(
        common.UserError, match="already holds run bc-hopper-expert-s1 with other flags"
    ):
        sweep.write_manifest(str(tmp_path), other, [])
    # both presets in one folder: Fig. 2's cells at the defaults are Table 1's runs, shared
    sweep.write_manifest(
        str(tmp_path / "both"),
        sweep.expand(args_for("--preset", "table1", "--algos", "irmirl")),
        [],
    )
    sweep.write_manifest(str(tmp_path / "both"), sweep.expand(args_for("--preset", "fig2")), [])
    assert len(json.load(open(tmp_path / "both" / "sweep.json"))["runs"]) == 18 + 81 - 9


# ---------------------------------------------------------------- the scheduler
class FakeLauncher:
    """Runs `spec` in a thread: after `prepare` seconds it writes its datasets and its run folder
    (as the scripts do after pretraining), after `train` more its final line. Records when each
    run started, had prepared and ended."""

    def __init__(self, capacity, prepare=0.3, train=0.6):
        self.capacity, self.prepare, self.train = capacity, prepare, train
        self.started, self.prepared, self.ended = {}, {}, {}

    def submit(self, spec):
        future = Future()
        self.started[spec["key"]] = time.time()

        def work():
            try:
                prepare_and_train()
                future.set_result(
                    {"key": spec["key"], "status": "finished", "final": {}, "seconds": 0.0}
                )
            except Exception as e:
                future.set_exception(e)

        def prepare_and_train():
            time.sleep(self.prepare)
            self.prepared[spec["key"]] = time.time()
            for res in spec["resources"]:
                if not res.startswith("dynamics:"):
                    open(res, "w").close()  # the dataset it built
            folder = os.path.join(spec["out"], f"{spec['key']}-time")
            os.makedirs(folder)
            with open(os.path.join(folder, "args.json"), "w") as f:
                json.dump({}, f)
            with open(os.path.join(folder, "metrics.jsonl"), "w") as f:
                f.write(json.dumps({"step": 0}) + "\n")
            time.sleep(self.train)
            with open(os.path.join(folder, "metrics.jsonl"), "a") as f:
                f.write(
                    json.dumps({"step": spec["total_steps"], "eval/normalized_score": 1.0}) + "\n"
                )
            self.ended[spec["key"]] = time.time()

        threading.Thread(target=work).start()
        return future

    def done(self, handle):
        return handle.done()

    def result(self, handle):
        return handle.result()

    def lost(self, error):
        return False

    def stop(self, handles):
        pass


def test_runs_sharing_a_model_or_dataset_wait_for_the_first_to_prepare_it(tmp_path):
    data = str(tmp_path / "hopper-medium-v1.hdf5")
    specs = [
        {"key": k, "algo": "irmirl", "out": str(tmp_path / k), "total_steps": 10, "resources": res}
        for k, res in [("a1", ["dynamics:A"]), ("a2", ["dynamics:A"]), ("b1", ["dynamics:B"]),
                       ("c1", [data]), ("c2", [data]), ("a3", ["dynamics:A", data])]
    ]  # fmt: skip
    launcher = FakeLauncher(capacity=6)
    results = sweep.run_sweep(specs, launcher, poll=0.02)
    assert all(r["status"] == "finished" for r in results.values())
    s, ready = launcher.started, launcher.prepared
    # independent preparations run side by side
    assert max(s["a1"], s["b1"], s["c1"]) - min(s.values()) < 0.2
    assert (
        s["a2"] >= ready["a1"]
        and s["c2"] >= ready["c1"]
        and s["a3"] >= max(ready["a1"], ready["c1"])
    )
    assert s["a2"] < launcher.ended["a1"]  # released once the model is there, not when a1 ends


def test_eta_scales_untimed_algorithms_by_the_machines_measured_speed(tmp_path):
    rmirl_steps = round(sweep.UPDATES_PER_SECOND["rmirl"] * 100)  # 100 s at the benchmark speed
    runs = [
        {"key": "i", "algo": "irmirl", "out": str(tmp_path / "i"), "total_steps": 100},
        {"key": "r", "algo": "rmirl", "out": str(tmp_path / "r"), "total_steps": rmirl_steps},
    ]
    progress = sweep.Progress(runs, capacity=1, every=0)
    assert progress.eta({"i"}, set()) == pytest.approx(100)  # nothing timed: the benchmark speed
    # this machine: 2x the benchmark's
    progress.speed["irmirl"] = [2 * sweep.UPDATES_PER_SECOND["irmirl"]]
    assert progress.eta({"i"}, set()) == pytest.approx(50)
    # once timed, its own speed counts
    progress.speed["rmirl"] = [sweep.UPDATES_PER_SECOND["rmirl"] / 4]
    assert progress.eta({"i"}, set()) == pytest.approx(400)


def test_eta_counts_the_overhead_a_running_run_has_still_ahead(tmp_path):
    speed = sweep.UPDATES_PER_SECOND["bc"]
    runs = [
        {"key": "b", "algo": "bc", "out": str(tmp_path / "b"), "total_steps": round(speed * 100)}
    ]
    progress = sweep.Progress(runs, capacity=1, every=0)
    progress.speed["bc"], progress.overhead["bc"] = (
        [speed],
        [60.0],
    )  # a sibling: 60 s besides training
    (tmp_path / "b").mkdir()

    def started(seconds_ago):
        status = {"status": "running", "started": time.time() - seconds_ago}
        (tmp_path / "b" / "status.json").write_text(json.dumps(status))
        return progress.eta(set(), {"b"})

    # no step logged, 20 s in (pretraining, say): 40 s of overhead and all 100 s of training left
    assert started(20) == pytest.approx(140, abs=1)
    assert started(90) == pytest.approx(100, abs=1)  # past the overhead: training only
    assert progress.eta(set(), set()) == pytest.approx(160)  # queued: all of it


def test_the_eta_learns_from_runs_the_folder_finished_before_this_sweep(tmp_path):
    """One `tools/sweep.py` per core, each with its own seeds: a sweep whose siblings finished in an
    earlier invocation starts from their speed and overhead, not from the benchmark table."""
    speed = sweep.UPDATES_PER_SECOND["rmirl"] * 2
    steps = round(speed * 100)  # 100 s of training at the sibling's speed

    def finished_run(key, seconds, last_step=steps):
        folder = tmp_path / key / f"{key}-20260101-000000"
        folder.mkdir(parents=True)
        (folder / "args.json").write_text(json.dumps({"total_steps": steps}))
        rows = [{"step": s, "charts/updates_per_second": speed} for s in (steps // 2, last_step)]
        rows[-1]["eval/normalized_score"] = 50.0
        (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (tmp_path / key / "status.json").write_text(
            json.dumps({"status": "finished", "seconds": 10.0, "seconds_total": seconds})
        )

    finished_run("rmirl-s1", seconds=130.0)  # 30 s besides training, over two attempts
    finished_run("rmirl-s3", seconds=999.0, last_step=steps // 2)  # cut off: teaches nothing
    (tmp_path / "sweep.json").write_text(json.dumps({
        "runs": {k: {"algo": "rmirl", "argv": []} for k in ("rmirl-s1", "rmirl-s2", "rmirl-s3")},
        "commands": [],
    }))  # fmt: skip
    history = sweep.finished_in_folder(str(tmp_path))
    assert [(spec["key"], seconds) for spec, seconds in history] == [("rmirl-s1", 130.0)]
    queued = [{"key": "rmirl-s2", "algo": "rmirl", "out": str(tmp_path / "rmirl-s2"),
               "total_steps": steps, "resources": []}]  # fmt: skip
    assert sweep.Progress(queued, 1, 0, history).eta(set(), set()) == pytest.approx(130)
    # the sweep passes them on: its first line's ETA is the sibling's 130 s, not the benchmark's
    # 200 s (FakeLauncher's runs end at once, so only the first line is before any finished)
    lines = io.StringIO()
    with contextlib.redirect_stdout(lines):
        sweep.run_sweep(queued, FakeLauncher(capacity=1), poll=0.01, progress_every=0,
                        history=history)  # fmt: skip
    assert "ETA 2m10s" in lines.getvalue().splitlines()[0]


def test_a_restarted_sweep_skips_finished_runs(tmp_path):
    specs = [
        {"key": k, "algo": "bc", "out": str(tmp_path / k), "total_steps": 10, "resources": []}
        for k in "xy"
    ]
    sweep.run_sweep(specs, FakeLauncher(capacity=2, prepare=0, train=0), poll=0.02)
    again = FakeLauncher(capacity=2)
    results = sweep.run_sweep(specs, again, poll=0.02)
    assert again.started == {} and {r["status"] for r in results.values()} == {"skipped"}


def test_earlier_attempts_count_until_the_last_write_of_a_killed_one(tmp_path):
    """The wall time a resumed run adds for its earlier attempts: what an attempt that ended
    recorded, or, for one killed without cleanup, its start to the last file it wrote."""
    out = tmp_path / "run"
    (out / "run-folder").mkdir(parents=True)
    assert sweep.earlier_attempts_seconds(str(out)) == 0.0  # never started
    status = out / "status.json"
    status.write_text(
        json.dumps({"status": "interrupted", "seconds": 40.0, "seconds_total": 100.0})
    )
    assert sweep.earlier_attempts_seconds(str(out)) == 100.0  # stopped by SIGTERM: its own total
    status.write_text(json.dumps({"status": "running", "started": 1000.0, "seconds_before": 100.0}))
    writes = {
        "log.txt": 1010.0,
        "run-folder/metrics.jsonl": 1250.0,
        "run-folder/checkpoint.pt": 1200.0,
    }
    for name, mtime in writes.items():
        (out / name).write_text("")
        os.utime(out / name, (mtime, mtime))
    (out / ".lock").write_text("")  # touched by the next attempt, not a write of the killed one
    os.utime(status, (5000.0, 5000.0))
    assert sweep.earlier_attempts_seconds(str(out)) == pytest.approx(100.0 + 250.0)


# ---------------------------------------------------------------- real tiny sweeps
def test_reference_sweep_finishes_and_pretrains_the_shared_model_once(reference):
    assert {r["status"] for r in reference["results"].values()} == {"finished"}
    logs = {
        key: open(os.path.join(reference["dir"], key, "log.txt")).read()
        for key in reference["results"]
    }
    for key, log in logs.items():
        assert "--threads 1" in log and "--no-progress" in log, key
    model_based = [k for k in logs if k.split("-")[0] in ("irmirl", "rmirl")]
    pretrained = [k for k in model_based if "dynamics: pretrained" in logs[k]]
    assert len(pretrained) == 1 and all(
        "dynamics: loaded" in logs[k] for k in model_based if k not in pretrained
    )
    models = [f for f in os.listdir(reference["cache"] / "dynamics") if f.endswith(".pt")]
    assert len(models) == 1  # (beside it, the lock file on which the runs took turns)


def test_a_sweep_run_again_times_its_eta_by_the_runs_its_folder_finished(
    reference, hopper_files, tmp_path, monkeypatch
):
    shutil.copytree(reference["dir"], tmp_path / "sweep")
    seen = {}

    def recording_run_sweep(runs, launcher, **kwargs):
        seen.update(kwargs)
        return {}

    monkeypatch.setattr(sweep, "run_sweep", recording_run_sweep)
    run_sweep(*grid(hopper_files, tmp_path / "sweep", reference["cache"]))
    history = {spec["key"]: (spec, seconds) for spec, seconds in seen["history"]}
    assert set(history) == set(reference["results"])
    for key, (spec, seconds) in history.items():
        status = json.loads((tmp_path / "sweep" / key / "status.json").read_text())
        assert seconds == status["seconds_total"] > 0
        assert spec["algo"] == key.split("-")[0] and spec["total_steps"] == 40


def sweep_lock_is_free(out):
    with open(os.path.join(out, ".lock"), "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            return False


def test_killed_and_restarted_sweep_gives_the_same_results(reference, hopper_files, tmp_path):
    algo = REAL[0]  # irmirl: its resume restores the model, the rollout buffer and the RNGs
    argv = grid(hopper_files, tmp_path / "sweep", reference["cache"], [algo])
    key = next(k for k in reference["results"] if k.startswith(algo))
    out = str(tmp_path / "sweep" / key)
    launched = time.time()
    with open(tmp_path / "sweep.log", "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "tools/sweep.py", *argv],
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    deadline = time.time() + 120
    # kill the sweep (SIGKILL: no cleanup) once the run has a checkpoint
    while time.time() < deadline:
        if sweep.run_state(out, 40)[0] == "resumable":
            proc.send_signal(signal.SIGKILL)
            killed = time.time()
            break
        assert proc.poll() is None, open(tmp_path / "sweep.log").read()
        time.sleep(0.02)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    # the script dies with its sweep (PR_SET_PDEATHSIG): the run's lock comes free
    deadline = time.time() + 60
    while not sweep_lock_is_free(out):
        assert time.time() < deadline, "the script outlived its killed sweep"
        time.sleep(0.1)
    state, _, step = sweep.run_state(out, 40)
    assert state == "resumable" and step >= 20
    # the report marks the run in progress and does not average it in
    result = report.build_report(str(tmp_path / "sweep"), reps=100, curve_reps=50)
    (run,) = result["runs"]
    assert run["status"] == "in progress" and run["final"] is None
    assert f"`{key}`: in progress" in result["markdown"] and "— (0/1)" in result["markdown"]
    assert "iqm" not in result["aggregate"][algo]
    # the killed attempt wrote nothing at its end, but its start is on record
    assert json.load(open(os.path.join(out, "status.json")))["status"] == "running"

    results = run_sweep(*argv)
    assert results[key]["status"] == "finished" and results[key]["resumed_from"] >= 20
    status = json.load(open(os.path.join(out, "status.json")))
    assert status["status"] == "finished"
    # the resumed run's wall time adds the killed attempt's (the script started, wrote a
    # checkpoint: seconds at least), never more than the killed sweep lived
    killed_attempt = status["seconds_total"] - status["seconds"]
    assert 1.0 < killed_attempt < killed - launched + 0.2
    (run,) = report.build_report(str(tmp_path / "sweep"), reps=100, curve_reps=50)["runs"]
    assert run["wall_seconds"] == status["seconds_total"]
    commands = [line for line in open(os.path.join(out, "log.txt")) if line.startswith("# ")]
    assert len(commands) == 2 and "--resume" in commands[1] and "--resume" not in commands[0]
    assert final_rows(tmp_path / "sweep")[key] == final_rows(reference["dir"])[key]
    assert_same_state(checkpoint(reference["dir"], key), checkpoint(tmp_path / "sweep", key))
    # and once more: nothing left to do
    assert run_sweep(*argv)[key]["status"] == "skipped"


def test_ray_launcher_on_a_local_instance(reference, hopper_files, tmp_path):
    pytest.importorskip("ray", reason='Ray is not installed (pip install -e ".[ray]")')
    argv = grid(
        hopper_files,
        tmp_path / "sweep",
        reference["cache"],
        ["bc"],
        "--launcher",
        "ray",
        "--jobs",
        "1",
    )
    results = run_sweep(*argv)
    (key,) = results
    assert results[key]["status"] == "finished"
    assert final_rows(tmp_path / "sweep")[key] == final_rows(reference["dir"])[key]


def test_slurm_launcher_with_submitits_local_executor(reference, hopper_files, tmp_path):
    pytest.importorskip("submitit", reason='submitit is not installed (pip install -e ".[slurm]")')
    argv = grid(hopper_files, tmp_path / "sweep", reference["cache"], ["bc"], "--launcher", "slurm",
                "--slurm-cluster", "local", "--time", "10",
                "--partition", "unused-here")  # fmt: skip
    results = run_sweep(*argv)
    (key,) = results
    assert results[key]["status"] == "finished"
    assert final_rows(tmp_path / "sweep")[key] == final_rows(reference["dir"])[key]
    assert os.listdir(tmp_path / "sweep" / ".submitit")  # submitit's job folders


def test_report_on_the_real_tiny_runs(reference, tmp_path):
    result = report.main(
        report.parse_args(
            [
                str(reference["dir"]),
                "--out",
                str(tmp_path),
                "--reps",
                "200",
                *NO_FIGURES_WITHOUT_MATPLOTLIB,
            ]
        )
    )
    finals = {k: r["final"][sweep.SCORE] for k, r in reference["results"].items()}
    (row,) = result["table1"]
    for algo in REAL:
        key = next(k for k in finals if k.startswith(algo + "-"))
        assert (
            row["cells"][algo]["mean"] == pytest.approx(finals[key])
            and row["cells"][algo]["finished"] == 1
        )
    assert os.path.isfile(tmp_path / "table1.md") and os.path.isfile(tmp_path / "report.json")
    assert json.load(open(tmp_path / "report.json"))["table1"][0]["dataset"] == "hopper-suboptimal"
    # an uninterrupted run's wall time is that of its one attempt; its speed, what it logged
    for run in result["runs"]:
        assert run["wall_seconds"] == reference["results"][run["key"]]["seconds"] > 0
        logged = [r["charts/updates_per_second"]
                  for r in common.read_metrics(run["folder"]).values()
                  if "charts/updates_per_second" in r]  # fmt: skip
        assert run["updates_per_second"] == pytest.approx(np.median(logged))
    assert set(result["cost"]["algos"]) == set(REAL)
    if importlib.util.find_spec("matplotlib"):
        assert open(tmp_path / "fig3.png", "rb").read(4) == b"\x89PNG"


def test_a_sweep_kept_in_git_is_skipped_and_reported_without_its_ignored_files(
    reference, hopper_files, tmp_path
):
    """A sweep under results/ is committed without what .gitignore drops there (checkpoints,
    TensorBoard files, locks): what remains must still mark its runs finished for a restarted
    sweep on another machine, and give the same report."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    # the checkout's .gitignore in a repository of its own: a copy of the
    # tree without .git works too
    repo = tmp_path / "repo"
    repo.mkdir()
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    shutil.copy(os.path.join(ROOT, ".gitignore"), repo / ".gitignore")
    kept = tmp_path / "kept"
    shutil.copytree(reference["dir"], kept)
    files = [os.path.relpath(os.path.join(d, f), kept) for d, _, fs in os.walk(kept) for f in fs]
    probe = [os.path.join("results", "table1", f) for f in files]
    ignored = subprocess.run(
        ["git", "-C", str(repo), "check-ignore", "--no-index", "--stdin"],
        input="\n".join(probe), capture_output=True, text=True,
    ).stdout.split()  # fmt: skip
    assert any(f.endswith("checkpoint.pt") for f in ignored) and any(
        "tfevents" in f for f in ignored
    )
    assert not any(f.endswith(("metrics.jsonl", "args.json", "sweep.json")) for f in ignored)
    for f in ignored:
        os.remove(kept / os.path.relpath(f, os.path.join("results", "table1")))
    results = run_sweep(*grid(hopper_files, kept, reference["cache"], REAL, "--jobs", "2"))
    assert {r["status"] for r in results.values()} == {"skipped"}
    result = {}
    for name, folder in (("reference", reference["dir"]), ("kept", kept)):
        out = tmp_path / f"report-{name}"
        flags = [str(folder), "--out", str(out), "--reps", "50", *NO_FIGURES_WITHOUT_MATPLOTLIB]
        result[name] = report.main(report.parse_args(flags))
    assert result["kept"]["table1"] == result["reference"]["table1"]
