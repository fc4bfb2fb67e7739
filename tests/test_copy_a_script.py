"""A copied script runs: each of the five scripts, copied with common.py alone into an empty folder
and given D4RL-layout files, trains, checkpoints, resumes and evaluates there, importing nothing
of this repository but the two files; a built-in dataset name gets one line naming the builder."""

import json
import os
import shutil
import subprocess
import sys

import pytest
from test_scripts import PRESENT, tiny_flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Runs the copied script as __main__ and, at exit, writes the files of the modules it loaded
# from outside the Python installation, so that a module found elsewhere (the checkout, an
# editable install of it) shows, whatever the exit.
RUNNER = """
import atexit, json, os, runpy, sys, sysconfig
paths = sysconfig.get_paths()
installed = {os.path.realpath(paths[k]) for k in ("stdlib", "platstdlib", "purelib", "platlib")}
def record():
    files = {getattr(m, "__file__", None) for m in list(sys.modules.values())}
    files = {os.path.realpath(f) for f in files if isinstance(f, str) and os.path.isfile(f)}
    own = sorted(f for f in files if not any(f.startswith(p) for p in installed))
    with open(os.environ["LOADED_FROM"], "w") as out:
        json.dump(own, out)
atexit.register(record)
script = sys.argv.pop(1)
sys.path[0] = os.path.dirname(os.path.abspath(script))
runpy.run_path(script, run_name="__main__")
"""


def copy_of(name, folder):
    folder.mkdir()
    for file in (f"{name}.py", "common.py"):
        shutil.copy(os.path.join(ROOT, file), folder)
    return folder


def run_copy(folder, name, *flags):
    """The copied script, from its folder, with no PYTHONPATH: (completed process, the
    non-installed files it imported)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["LOADED_FROM"] = str(folder / "loaded.json")
    out = subprocess.run(
        [sys.executable, "-c", RUNNER, f"{name}.py", *flags],
        cwd=folder, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    with open(folder / "loaded.json") as f:
        return out, json.load(f)


def flags(name, files, *extra):
    return [
        "--env", "hopper", "--dataset", files["suboptimal"], "--expert-dataset", files["expert"],
        "--num-expert-trajs", "10", "--eval-every", "20", "--log-every", "20",
        "--eval-episodes", "1", "--final-eval-episodes", "2", "--threads", "1", "--no-progress",
        "--out", "runs", "--data-dir", "cache", *tiny_flags(name), *extra,
    ]  # fmt: skip


@pytest.mark.parametrize("name", PRESENT)
def test_a_script_copied_with_common_alone_trains_resumes_and_evaluates(
    name, hopper_files, tmp_path
):
    folder = copy_of(name, tmp_path / "copy")
    out, loaded = run_copy(folder, name, *flags(name, hopper_files, "--total-steps", "20"))
    assert out.returncode == 0, out.stderr[-2000:]
    # the copy imported its two files and nothing else of a checkout
    copied = {str(folder.resolve() / f) for f in (f"{name}.py", "common.py")}
    assert set(loaded) == copied, loaded
    (run,) = (folder / "runs").iterdir()
    assert (run / "checkpoint.pt").is_file()
    out, _ = run_copy(
        folder, name, *flags(name, hopper_files, "--total-steps", "40", "--resume", str(run))
    )
    assert out.returncode == 0, out.stderr[-2000:]
    with open(run / "metrics.jsonl") as f:
        rows = [json.loads(line) for line in f]
    assert max(r["step"] for r in rows) == 40
    # the resumed run's final evaluation, over --final-eval-episodes
    assert any(r["step"] == 40 and "eval/d4rl_normalized_score" in r for r in rows)


def test_a_copied_script_names_the_builder_for_a_built_in_dataset(tmp_path):
    name = "irmirl"
    folder = copy_of(name, tmp_path / "copy")
    out, _ = run_copy(
        folder, name, "--env", "hopper", "--total-steps", "10", "--out", "runs",
        "--data-dir", "empty-cache", "--no-progress",
    )  # fmt: skip
    assert out.returncode == 2, out.stderr[-2000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "tools/datasets.py" in lines[0], out.stderr
    assert not (folder / "runs").exists() and not (folder / "empty-cache").exists()
