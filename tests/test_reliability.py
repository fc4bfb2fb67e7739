"""Misuse and faults, as a hostile user tries them (issue 25): a resume under other settings, two
runs at once, an --out that cannot be written, out-of-range data, bad seeds, files that are
folders, unreadable or corrupt, and the temporaries and races a killed or parallel run leaves.
Every refusal is one line naming the problem and its fix, exit code 2, and nothing written.

Runs use bc.py, the fastest script; what they test lives in common.py, which every
script shares (the per-script contract is tests/test_scripts.py)."""

import importlib.util
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import torch
from conftest import rollout_d4rl
from test_scripts import PRESENT, argv, only_run_dir, script

import bc
import common
from tools import datasets, report, sweep

HOST = socket.gethostname()


def refused(name, args, capsys, *needles):
    """Run `name`.py's command line on `args`; it must refuse in one line holding every needle."""
    module = script(name)
    with pytest.raises(SystemExit) as exit_:
        common.run_cli(module.main, module.parse_args, args)
    err = capsys.readouterr().err.strip()
    assert exit_.value.code == 2, err
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


def snapshot(folder):
    """Every file under `folder` with its bytes: what "nothing touched" compares."""
    found = {}
    for root, _, names in os.walk(folder):
        for name in names:
            with open(os.path.join(root, name), "rb") as f:
                found[os.path.relpath(os.path.join(root, name), folder)] = f.read()
    return found


def dead_pid():
    """The id of a process that has ended."""
    child = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    return int(child.stdout)


# --------------------------------------------------------- 1. resume refuses another run's settings
@pytest.fixture(scope="module")
def walker_run(tmp_path_factory):
    """A 20-step bc run on walker2d, and a halfcheetah file of the same dimensions (17, 6)."""
    root = tmp_path_factory.mktemp("walker")
    files = {}
    for env in ("walker2d", "halfcheetah"):
        files[env] = str(root / f"{env}.hdf5")
        datasets.write_d4rl_hdf5(files[env], rollout_d4rl(env, 400, 0, max_episode_steps=12))
    flags = ["--env", "walker2d", "--expert-dataset", files["walker2d"], "--num-expert-trajs", "10"]
    flags += [
        "--total-steps",
        "20",
        "--eval-every",
        "20",
        "--log-every",
        "10",
        "--eval-episodes",
        "1",
    ]
    flags += [
        "--final-eval-episodes",
        "1",
        "--threads",
        "1",
        "--no-progress",
        "--out",
        str(root / "runs"),
    ]
    bc.main(bc.parse_args(flags))
    return {"files": files, "flags": flags, "folder": only_run_dir(root / "runs")}


@pytest.fixture
def walker(walker_run, tmp_path):
    """A copy of the walker2d run, free to be resumed; "checkpoint" is its checkpoint.pt."""
    folder = shutil.copytree(walker_run["folder"], tmp_path / "run")
    return dict(walker_run, folder=str(folder), checkpoint=os.path.join(folder, "checkpoint.pt"))


def test_resume_refuses_another_envs_data_and_touches_nothing(walker, capsys):
    """The issue's case: walker2d weights resumed on halfcheetah (same dimensions) trained on and
    overwrote that run's files. Now one line names the differing flags and the fix."""
    before = snapshot(walker["folder"])
    other = ["--env", "halfcheetah", "--expert-dataset", walker["files"]["halfcheetah"]]
    err = refused(
        "bc",
        [*walker["flags"], *other, "--resume", walker["checkpoint"]],
        capsys,
        "--env",
        "walker2d",
    )
    assert "--expert-dataset" in err
    may = set(err.split("a resume may change only ")[1].split(", "))  # bc has no --dynamics-path
    assert may == {"--" + k.replace("_", "-") for k in common.RESUME_MAY_CHANGE - {"dynamics_path"}}
    assert snapshot(walker["folder"]) == before


@pytest.mark.parametrize(
    "change",
    [
        ["--seed", "2"],
        ["--actor-lr", "0.001"],
        ["--num-expert-trajs", "5"],
        ["--allow-terminated-demos"],
    ],
)
def test_resume_refuses_any_other_training_setting(walker, change, capsys):
    before = snapshot(walker["folder"])
    refused("bc", [*walker["flags"], *change, "--resume", walker["checkpoint"]], capsys, change[0])
    assert snapshot(walker["folder"]) == before


def test_resume_may_change_what_is_in_resume_may_change(walker, tmp_path):
    """Length, logging, evaluation, checkpoints, threads, device spelling, --out and the cache."""
    allowed = [
        "--total-steps",
        "30",
        "--eval-every",
        "30",
        "--log-every",
        "5",
        "--checkpoint-every",
        "15",
    ]
    allowed += [
        "--eval-episodes",
        "2",
        "--final-eval-episodes",
        "2",
        "--device",
        "cpu",
        "--threads",
        "2",
    ]
    allowed += [
        "--out",
        str(tmp_path / "elsewhere"),
        "--data-dir",
        str(tmp_path / "cache"),
        "--save-model",
    ]
    # the run folder itself stands for its checkpoint.pt
    bc.main(bc.parse_args([*walker["flags"], *allowed, "--resume", walker["folder"]]))
    assert torch.load(walker["checkpoint"], weights_only=False)["step"] == 30
    assert not os.path.exists(tmp_path / "elsewhere")  # a resumed run stays in its folder


@pytest.mark.skipif("recoil" not in PRESENT, reason="recoil.py is not in this checkout")
def test_resume_refuses_a_setting_the_script_fills_in_after_parsing(hopper_files, tmp_path, capsys):
    """recoil's --gp-weight defaults to the env's value, set after parsing: a run given
    --gp-weight 5 and resumed without it would train on with hopper's; compared once the
    script has filled it in."""
    out, cache = tmp_path / "out", tmp_path / "cache"
    script("recoil").main(
        script("recoil").parse_args(argv("recoil", hopper_files, out, cache, "--gp-weight", "5"))
    )
    folder = only_run_dir(out)
    before = snapshot(folder)
    resume = argv(
        "recoil", hopper_files, out, cache, "--resume", os.path.join(folder, "checkpoint.pt")
    )
    refused("recoil", [*resume, "--total-steps", "60"], capsys, "--gp-weight 5.0, now")
    assert snapshot(folder) == before


def test_resume_may_change_names_flags_of_every_script():
    for name in PRESENT:
        flags = vars(script(name).parse_args([]))
        assert common.RESUME_MAY_CHANGE - {"dynamics_path"} <= set(flags), name


def test_resume_a_dataset_given_by_another_path_to_the_same_file(walker):
    relative = os.path.relpath(walker["files"]["walker2d"])
    flags = [
        *walker["flags"],
        "--expert-dataset",
        relative,
        "--total-steps",
        "30",
        "--resume",
        walker["checkpoint"],
    ]
    assert bc.parse_args(flags).expert_dataset == relative


def test_resume_refuses_a_finished_length_a_model_another_script_and_device(
    walker, tmp_path, capsys
):
    flags = [*walker["flags"], "--resume"]
    refused(
        "bc",
        [*flags, walker["checkpoint"], "--total-steps", "10"],
        capsys,
        "at step 20",
        "--total-steps 20",
    )
    ckpt = torch.load(walker["checkpoint"], weights_only=False)
    model = str(tmp_path / "model.pt")
    torch.save({"actor": ckpt["actor"], "args": ckpt["args"]}, model)
    refused("bc", [*flags, model], capsys, "not a training checkpoint")
    other = str(tmp_path / "recoil.pt")
    torch.save(dict(ckpt, args=dict(ckpt["args"], td_weight=0.8)), other)
    refused("bc", [*flags, other], capsys, "another script", "--td-weight")
    cuda = str(tmp_path / "cuda.pt")
    torch.save(dict(ckpt, device="cuda"), cuda)
    refused("bc", [*flags, cuda], capsys, "trained on cuda", "--device cuda")
    refused("bc", [*flags, str(tmp_path)], capsys, "is a folder without a checkpoint.pt")


@pytest.mark.parametrize("damage", ["truncated", "garbage", "read-only folder"])
def test_resume_from_a_damaged_checkpoint_or_read_only_folder_is_one_line(
    walker, damage, monkeypatch, capsys
):
    if damage == "truncated":  # a full disk before checkpoints were atomic, or a copy cut short
        data = open(walker["checkpoint"], "rb").read()
        open(walker["checkpoint"], "wb").write(data[: len(data) // 2])
    elif damage == "garbage":
        open(walker["checkpoint"], "wb").write(b"not a checkpoint")
    else:
        real_access = os.access
        monkeypatch.setattr(
            os, "access", lambda p, mode: real_access(p, mode) and str(p) != walker["folder"]
        )
    before = snapshot(walker["folder"])
    expected = "not writable" if damage == "read-only folder" else "cannot read checkpoint"
    refused(
        "bc",
        [*walker["flags"], "--total-steps", "30", "--resume", walker["checkpoint"]],
        capsys,
        expected,
    )
    assert snapshot(walker["folder"]) == before


def test_a_flag_added_since_the_checkpoint_counts_as_its_default(walker, tmp_path):
    ckpt = torch.load(walker["checkpoint"], weights_only=False)
    del ckpt["args"]["allow_terminated_demos"]
    old = os.path.join(walker["folder"], "checkpoint.pt")
    torch.save(ckpt, old)
    assert bc.parse_args([*walker["flags"], "--total-steps", "30", "--resume", old]).resume == old


def test_two_processes_resuming_one_run_do_not_interleave(walker):
    held = common._lock_run_dir(walker["folder"])
    try:
        with pytest.raises(common.UserError, match="in use by another process"):
            common.Logger(walker["folder"], SimpleNamespace(), start_step=20)
    finally:
        os.close(held)


# ---------------------------------------------------------------- 2. a run folder each
def test_runs_started_in_the_same_second_get_a_folder_each(tmp_path, monkeypatch):
    monkeypatch.setattr(common.time, "strftime", lambda *a: "20260101-000000")
    args = SimpleNamespace(
        resume=None, out=str(tmp_path / "runs"), env="hopper", dataset="medium-replay", seed=1
    )
    with ThreadPoolExecutor(8) as pool:
        folders = list(pool.map(lambda _: common.run_dir_for(args, "bc"), range(8)))
    assert len(set(folders)) == 8 and all(os.path.isdir(f) for f in folders)
    assert sorted(os.listdir(tmp_path / "runs")) == sorted(os.path.basename(f) for f in folders)


def test_two_runs_in_one_second_keep_their_own_metrics(hopper_files, tmp_path, monkeypatch):
    monkeypatch.setattr(common.time, "strftime", lambda *a: "20260101-000000")
    for _ in range(2):  # the same command twice, as two jobs of an array started together
        bc.main(bc.parse_args(argv("bc", hopper_files, tmp_path / "out", tmp_path / "cache")))
    folders = sorted(os.listdir(tmp_path / "out"))
    assert len(folders) == 2 and folders[1] == folders[0] + "-2"
    for folder in folders:
        with open(tmp_path / "out" / folder / "metrics.jsonl") as f:
            rows = [json.loads(line) for line in f]
        assert [r["step"] for r in rows if "eval/return" in r] == [20, 40], folder


# ---------------------------------------------------------------- 3. --out checked before any work
@pytest.mark.parametrize("kind", ["a file", "under a file", "read-only", "empty"])
@pytest.mark.parametrize("name", PRESENT)
def test_an_unwritable_out_is_refused_before_any_work(
    name, kind, hopper_files, tmp_path, monkeypatch, capsys
):
    (tmp_path / "file").write_text("not a folder")
    readonly = tmp_path / "readonly"
    readonly.mkdir()
    readonly.chmod(0o555)
    real_access = os.access
    # root writes in read-only folders; a read-only file system refuses it too, as os.access reports
    monkeypatch.setattr(
        os, "access", lambda p, mode: real_access(p, mode) and os.path.abspath(p) != str(readonly)
    )
    out = {
        "a file": "file",
        "under a file": "file/runs",
        "read-only": "readonly/runs",
        "empty": "",
    }[kind]
    out = str(tmp_path / out) if out else ""

    def loaded(*args, **kwargs):
        pytest.fail("the data were loaded before --out was checked")

    monkeypatch.setattr(common, "load_dataset", loaded)
    monkeypatch.setattr(common, "load_dataset", loaded)
    expected = {
        "a file": "is a file",
        "under a file": "is a file",
        "read-only": "not writable",
        "empty": "empty",
    }
    refused(
        name,
        argv(name, hopper_files, tmp_path / "x", tmp_path / "cache", "--out", out),
        capsys,
        expected[kind],
    )
    readonly.chmod(0o755)
    assert sorted(os.listdir(tmp_path)) == ["file", "readonly"] and os.listdir(readonly) == []


# --------------------------------------------------------------- 4. actions out of the env's bounds
def test_out_of_range_actions_are_refused(tmp_path):
    data = rollout_d4rl("hopper", 100, 0)
    path = str(tmp_path / "scaled.hdf5")
    datasets.write_d4rl_hdf5(path, dict(data, actions=data["actions"] * 5))
    with pytest.raises(common.UserError) as e:
        common.load_dataset("hopper", path)
    message = str(e.value)
    assert (
        path in message
        and "Hopper-v5's bounds [-1, 1]" in message
        and "max |action| 4.9" in message
    )
    # D4RL's actions sit on the bounds, give or take a float's round-off
    on_bound = np.clip(data["actions"] * 5, -1, 1) * np.float32(1 + 1e-6)
    datasets.write_d4rl_hdf5(path, dict(data, actions=on_bound))
    assert np.abs(common.load_dataset("hopper", path)["actions"]).max() > 1


def test_out_of_range_actions_stop_a_run_in_one_line(hopper_files, tmp_path, capsys):
    data = rollout_d4rl("hopper", 300, 0, max_episode_steps=12)
    path = str(tmp_path / "torques.hdf5")
    datasets.write_d4rl_hdf5(path, dict(data, actions=data["actions"] * 5))
    files = {"expert": path, "suboptimal": path}
    refused("bc", argv("bc", files, tmp_path / "out", tmp_path / "cache"), capsys, path, "outside")
    assert not os.path.exists(tmp_path / "out")


# ---------------------------------------------------------------- 5. seeds numpy accepts
@pytest.mark.parametrize("seed", ["-1", str(2**40)])
@pytest.mark.parametrize("name", PRESENT)
def test_a_seed_numpy_cannot_take_is_refused_by_argparse(
    name, seed, hopper_files, tmp_path, capsys
):
    flags = argv(name, hopper_files, tmp_path / "out", tmp_path / "cache", "--seed", seed)
    refused(name, flags, capsys, f"--seed must be in [0, 4294967295], got {seed}")
    assert not os.path.exists(tmp_path / "out")


def test_the_largest_seed_is_accepted_and_the_sweep_checks_seeds_too(capsys):
    assert bc.parse_args(["--seed", str(2**32 - 1)]).seed == 2**32 - 1
    with pytest.raises(SystemExit):
        sweep.parse_args(["--algos", "bc", "--seeds", "1,-1"])
    assert "must be in [0, 4294967295], got -1" in capsys.readouterr().err


# ---------------------------------------------------------------- 6. arrays of different lengths
@pytest.mark.parametrize("cut", ["rewards", "terminals", "observations"])
def test_arrays_of_different_lengths_are_refused_before_indexing(cut, tmp_path):
    data = rollout_d4rl("hopper", 100, 0)
    del data["next_observations"]  # a file that leaves the successors to obs[i + 1]
    data[cut] = data[cut][:60]
    path = str(tmp_path / "ragged.hdf5")
    datasets.write_d4rl_hdf5(path, data)
    with pytest.raises(common.UserError, match="rows, observations has"):
        common.load_dataset("hopper", path)


def test_an_empty_file_without_successors_is_refused(tmp_path):
    data = {k: v[:0] for k, v in rollout_d4rl("hopper", 10, 0).items() if k != "next_observations"}
    path = str(tmp_path / "empty.hdf5")
    datasets.write_d4rl_hdf5(path, data)
    with pytest.raises(common.UserError, match="dataset is empty"):
        common.load_dataset("hopper", path)


def test_arrays_that_are_not_numbers_are_refused(tmp_path):
    path = str(tmp_path / "odd.hdf5")
    data = rollout_d4rl("hopper", 20, 0)
    for odd in (np.float32(3.0), np.array([b"text"] * 20)):
        datasets.write_d4rl_hdf5(path, dict(data, rewards=odd))
        with pytest.raises(common.UserError, match="rewards is not an array of numbers"):
            common.load_dataset("hopper", path)


# --------------------------------------------------------- 7. folders and permissions named as such
def test_a_folder_given_as_a_dataset_is_called_a_folder(tmp_path, capsys):
    for given in (str(tmp_path), str(tmp_path) + os.sep, str(tmp_path / "d.hdf5")):
        os.makedirs(given, exist_ok=True)
        with pytest.raises(common.UserError) as e:
            common.load_dataset("hopper", given)
        assert "is a folder, not a dataset file" in str(e.value) and "does not exist" not in str(
            e.value
        )


def test_a_device_given_as_a_dataset_is_not_called_missing():
    with pytest.raises(common.UserError, match="/dev/null is not a regular file"):
        common.load_dataset("hopper", os.devnull)


def test_an_unreadable_file_is_permission_denied_not_corrupt(tmp_path, monkeypatch):
    path = str(tmp_path / "d.hdf5")
    datasets.write_d4rl_hdf5(path, rollout_d4rl("hopper", 20, 0))

    def denied(*args, **kwargs):  # what h5py raises for a file of mode 000 (root reads it anyway)
        raise PermissionError(
            13, "Unable to synchronously open file (errno = 13, 'Permission denied')"
        )

    monkeypatch.setattr(h5py, "File", denied)
    with pytest.raises(common.UserError) as e:
        common.load_dataset("hopper", path)
    message = str(e.value)
    assert "permission denied" in message and "corrupt" not in message and "delete" not in message


# ---------------------------------------------------------------- 8. a corrupt cache is repaired
@pytest.fixture
def tiny_builds(monkeypatch):
    """Built-in datasets of 300 transitions (`random` builds without snapshots)."""
    monkeypatch.setattr(datasets, "DEFAULT_SIZE", 300)


def test_a_corrupt_cached_dataset_is_moved_aside_and_rebuilt(tiny_builds, tmp_path, capsys):
    first = common.load_dataset("hopper", "random", str(tmp_path))
    path = common.builtin_path("hopper", "random", str(tmp_path))
    with open(path, "r+b") as f:  # cut short, as by a full disk
        f.truncate(os.path.getsize(path) // 2)
    cut = open(path, "rb").read()
    capsys.readouterr()
    again = common.load_dataset("hopper", "random", str(tmp_path))
    for k in first:
        np.testing.assert_array_equal(first[k], again[k])
    notes = [
        line
        for line in capsys.readouterr().err.splitlines()
        if line and not line.startswith("hopper-random:")
    ]
    # one note (+ the build's bar)
    assert len(notes) == 1 and "is corrupt" in notes[0] and "moved it aside" in notes[0], notes
    (aside,) = [n for n in os.listdir(tmp_path) if ".corrupt-" in n]
    assert open(tmp_path / aside, "rb").read() == cut  # kept, not deleted


def test_a_corrupt_cache_that_cannot_be_written_is_refused(tiny_builds, tmp_path, monkeypatch):
    common.load_dataset("hopper", "random", str(tmp_path))
    path = common.builtin_path("hopper", "random", str(tmp_path))
    with open(path, "wb") as f:
        f.write(b"garbage")
    monkeypatch.setattr(os, "access", lambda p, mode: False)
    with pytest.raises(common.UserError, match="cannot be built: .* is not writable.*--data-dir"):
        common.load_dataset("hopper", "random", str(tmp_path))
    assert open(path, "rb").read() == b"garbage"


# -------------------------------------------------------- 9. stale temporaries, one build at a time
def test_temporaries_of_dead_writers_are_removed(tmp_path):
    path = str(tmp_path / "checkpoint.pt")
    dead, live = dead_pid(), os.getppid()
    # before and since temporaries name the host
    stale = [f"{path}.tmp.{dead}", f"{path}.tmp.{dead}.{HOST}"]
    kept = [f"{path}.tmp.{live}.{HOST}", f"{path}.tmp.{dead}.another-machine", f"{path}.tmpfile"]
    for name in stale + kept:
        open(name, "w").close()
    common.save_checkpoint(path, {"step": 1})
    assert sorted(os.listdir(tmp_path)) == sorted(os.path.basename(n) for n in kept + [path])


def test_a_cached_datasets_stale_temporary_is_removed_on_load(tiny_builds, tmp_path):
    common.load_dataset("hopper", "random", str(tmp_path))
    stale = common.builtin_path("hopper", "random", str(tmp_path)) + f".tmp.{dead_pid()}"
    open(stale, "w").close()
    common.load_dataset("hopper", "random", str(tmp_path))
    assert not os.path.exists(stale)


def test_two_runs_needing_one_dataset_build_it_once(tiny_builds, tmp_path, monkeypatch, capsys):
    builds, real = [], datasets.build_dataset

    def slow_build(*args, **kwargs):
        builds.append(args)
        time.sleep(1.0)  # long enough for the second run to arrive while the first builds
        return real(*args, **kwargs)

    monkeypatch.setattr(datasets, "build_dataset", slow_build)
    with ThreadPoolExecutor(2) as pool:
        a, b = pool.map(lambda _: common.load_dataset("hopper", "random", str(tmp_path)), range(2))
    assert len(builds) == 1
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert "waiting for another run building" in capsys.readouterr().err


class BuildStarted(Exception):
    """Raised by a stand-in for the dataset builder: the flag it was given is all a test needs."""


@pytest.mark.parametrize("quiet", [True, False], ids=["no-progress", "progress"])
@pytest.mark.parametrize("name", PRESENT)
def test_no_progress_also_silences_a_built_in_dataset_build(
    name, quiet, hopper_files, tmp_path, monkeypatch
):
    """--no-progress is for log files: a built-in dataset built on a run's first use must not write
    its bar there either (before, a sweep's log.txt held a minute of carriage-return updates)."""
    asked = []

    def build(env, dataset, path, *args, progress=True, **kwargs):
        asked.append(progress)
        raise BuildStarted

    monkeypatch.setattr(datasets, "build_dataset", build)
    flags = argv(name, hopper_files, tmp_path / "out", tmp_path / "cache")
    flags = [f for f in flags if quiet or f != "--no-progress"] + ["--expert-dataset", "expert"]
    module = script(name)
    with pytest.raises(BuildStarted):
        module.main(module.parse_args(flags))
    assert asked == [not quiet]


# ---------------------------------------------------------------- beyond the list
def test_a_file_built_for_another_env_is_refused(tmp_path):
    """walker2d and halfcheetah data have the same dimensions; our files say which env they are."""
    path = str(tmp_path / "walker.hdf5")
    datasets.write_d4rl_hdf5(
        path, {**rollout_d4rl("walker2d", 30, 0), "metadata": {"env_id": "Walker2d-v5"}}
    )
    with pytest.raises(common.UserError, match="built for Walker2d-v5, not HalfCheetah-v5"):
        common.load_dataset("halfcheetah", path)
    assert len(common.load_dataset("walker2d", path)["observations"]) == 30


def test_track_without_wandb_is_refused_before_any_work(
    hopper_files, tmp_path, monkeypatch, capsys
):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a)
    )
    flags = argv("bc", hopper_files, tmp_path / "out", tmp_path / "cache", "--track")
    refused("bc", flags, capsys, "pip install wandb")
    assert not os.path.exists(tmp_path / "out")


@pytest.mark.skipif("irmirl" not in PRESENT, reason="irmirl.py is not in this checkout")
def test_a_dynamics_cache_that_cannot_be_written_is_refused_before_pretraining(
    hopper_files, tmp_path, capsys
):
    flags = argv(
        "irmirl",
        hopper_files,
        tmp_path / "out",
        tmp_path / "cache",
        "--dynamics-path",
        str(tmp_path),
    )
    refused("irmirl", flags, capsys, "--dynamics-path", "is a folder")
    (tmp_path / "file").write_text("")
    flags = argv("irmirl", hopper_files, tmp_path / "out", tmp_path / "file")
    refused(
        "irmirl", flags, capsys, "dynamics model cache in --data-dir", "is a file, not a folder"
    )
    assert not os.path.exists(tmp_path / "out")


def test_sweep_refuses_an_unwritable_sweep_dir_and_report_out(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    for program, args in (
        (sweep, ["--algos", "bc", "--sweep-dir", str(tmp_path / "file" / "sweep")]),
        (report, [str(tmp_path), "--out", str(tmp_path / "file"), "--no-figures"]),
    ):
        with pytest.raises(SystemExit) as exit_:
            common.run_cli(program.main, program.parse_args, args)
        err = capsys.readouterr().err.strip()
        assert (
            exit_.value.code == 2
            and len(err.splitlines()) == 1
            and "is a file, not a folder" in err
        ), err


def test_sweep_refuses_a_garbled_sweep_json(tmp_path, capsys):
    (tmp_path / "sweep.json").write_text('{"runs": {')
    with pytest.raises(SystemExit) as exit_:
        common.run_cli(report.main, report.parse_args, [str(tmp_path), "--no-figures"])
    err = capsys.readouterr().err.strip()
    assert (
        exit_.value.code == 2 and len(err.splitlines()) == 1 and "sweep.json is unreadable" in err
    ), err
