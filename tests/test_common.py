"""common.py's data readers (D4RL hdf5, Minari) and checks, trajectories, statistics, sampling,
evaluation, a run's logging, metrics and checkpoints; and the import graph of the project."""

import ast
import json
import os
import re
import socket
import subprocess
import sys

import h5py
import numpy as np
import pytest
import scipy.stats
import torch
from conftest import NoInternet, rollout_d4rl
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import common
from tools import datasets


@pytest.fixture(scope="module")
def hopper_data():
    # episodes of both ends: timeouts and falls
    return rollout_d4rl("hopper", 400, seed=3, max_episode_steps=15)


def write_raw(path, data, drop=()):
    with h5py.File(path, "w") as f:
        for k, v in data.items():
            if k not in drop:
                f.create_dataset(k, data=v)


# ---------------------------------------------------------------- D4RL layout
def test_d4rl_roundtrip_uses_stored_next_observations(tmp_path, hopper_data):
    path = str(tmp_path / "d.hdf5")
    write_raw(path, hopper_data)
    with h5py.File(path, "a") as f:  # extra D4RL groups must be tolerated
        f.create_dataset("infos/qpos", data=np.zeros((len(hopper_data["rewards"]), 6)))
        f.create_dataset("metadata/policy", data=np.bytes_("sac"))
    loaded = common.load_dataset("hopper", path)
    for k in common.D4RL_KEYS:
        np.testing.assert_array_equal(loaded[k], hopper_data[k].astype(loaded[k].dtype))
    ends = np.flatnonzero(loaded["terminals"] | loaded["timeouts"])
    assert len(ends) > 3
    # at an episode end the successor is the stored one, not the next episode's first state
    e = ends[0]
    assert not np.allclose(loaded["next_observations"][e], loaded["observations"][e + 1])
    np.testing.assert_array_equal(
        loaded["next_observations"][:e], loaded["observations"][1 : e + 1]
    )


def test_d4rl_without_next_observations_drops_rows_with_unknown_successor(tmp_path, hopper_data):
    path = str(tmp_path / "d.hdf5")
    write_raw(path, hopper_data, drop=("next_observations",))
    loaded = common.load_dataset("hopper", path)
    n_ends = int((hopper_data["terminals"] | hopper_data["timeouts"]).sum())
    tail_open = not (hopper_data["terminals"][-1] or hopper_data["timeouts"][-1])
    assert len(loaded["observations"]) == len(hopper_data["observations"]) - n_ends - tail_open
    # every remaining transition is a real one: its next state is in the
    # original file right after it
    orig = hopper_data["observations"]
    for i in np.random.default_rng(0).choice(len(loaded["observations"]), 50, replace=False):
        j = int(np.flatnonzero((orig == loaded["observations"][i]).all(1))[0])
        np.testing.assert_array_equal(loaded["next_observations"][i], orig[j + 1])
    # the episode count is preserved: each episode now ends one row earlier
    assert len([t for t in common.split_trajectories(loaded) if t[2]]) == n_ends


def test_timeouts_optional(tmp_path, hopper_data):
    path = str(tmp_path / "d.hdf5")
    write_raw(path, hopper_data, drop=("timeouts",))
    loaded = common.load_dataset("hopper", path)
    assert not loaded["timeouts"].any()


def test_write_is_atomic(tmp_path, hopper_data, monkeypatch):
    path = str(tmp_path / "out.hdf5")
    calls = {"n": 0}
    real = h5py.Group.create_dataset

    def failing(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt("simulated kill mid-write")
        return real(self, *a, **k)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    with pytest.raises(KeyboardInterrupt):
        datasets.write_d4rl_hdf5(path, hopper_data)
    assert os.listdir(tmp_path) == []  # neither the target nor a temp file is left behind
    monkeypatch.undo()
    datasets.write_d4rl_hdf5(path, hopper_data, attrs={"seed": 3})
    assert common.load_dataset("hopper", path)["rewards"].shape == hopper_data["rewards"].shape


# ---------------------------------------------------------------- Minari layout
def write_minari(root, dataset_id, episodes):
    path = os.path.join(root, *dataset_id.split("/"), "data")
    os.makedirs(path)
    with h5py.File(os.path.join(path, "main_data.hdf5"), "w") as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"episode_{i}")
            for k, v in ep.items():
                g.create_dataset(k, data=v)


def test_minari_reader(tmp_path, monkeypatch, hopper_data):
    rng = np.random.default_rng(0)
    eps = []
    for T, terminated in ((5, True), (7, False)):
        obs = rng.normal(size=(T + 1, 11)).astype(np.float32)
        eps.append(
            {
                "observations": obs,
                "actions": rng.uniform(-1, 1, (T, 3)).astype(np.float32),
                "rewards": rng.normal(size=T),
                "terminations": np.eye(T)[-1].astype(bool) & terminated,
                "truncations": np.eye(T)[-1].astype(bool) & (not terminated),
            }
        )
    write_minari(str(tmp_path), "mujoco/hopper/test-v0", eps)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    d = common.load_dataset("hopper", "minari:mujoco/hopper/test-v0")
    assert len(d["observations"]) == 12
    np.testing.assert_array_equal(d["next_observations"][:5], eps[0]["observations"][1:])
    np.testing.assert_array_equal(d["observations"][5:], eps[1]["observations"][:-1])
    assert d["terminals"].tolist() == [False] * 4 + [True] + [False] * 7
    assert d["timeouts"].tolist() == [False] * 11 + [True]
    assert [t[:2] for t in common.split_trajectories(d)] == [(0, 5), (5, 12)]


def test_minari_missing_dataset_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with pytest.raises(common.UserError, match="not on disk"):
        common.load_dataset("hopper", "minari:mujoco/hopper/expert-v0")


# ---------------------------------------------------------------- bad data
def test_bad_inputs(tmp_path, hopper_data):
    with pytest.raises(common.UserError, match="unknown env"):
        common.load_dataset("hoper", "expert")
    with pytest.raises(common.UserError, match="unknown dataset"):
        common.load_dataset("hopper", "medium-expertt")
    with pytest.raises(common.UserError, match="does not exist"):
        common.load_dataset("hopper", str(tmp_path / "missing.hdf5"))
    path = str(tmp_path / "d.hdf5")
    write_raw(path, hopper_data)
    with pytest.raises(common.UserError, match=r"do not match Walker2d-v5 \(17,\)"):
        common.load_dataset("walker2d", path)
    bad = {k: v.copy() for k, v in hopper_data.items()}
    bad["observations"][[3, 10, 11]] = np.nan
    bad["actions"][20] = np.inf
    write_raw(path, bad)
    with pytest.raises(common.UserError, match="4 of 400 rows contain NaN or inf"):
        common.load_dataset("hopper", path)
    write_raw(path, hopper_data)
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(common.UserError, match="corrupt or truncated"):
        common.load_dataset("hopper", path)
    with open(path, "wb") as f:
        f.write(b"not an hdf5 file at all")
    with pytest.raises(common.UserError, match="corrupt or truncated"):
        common.load_dataset("hopper", path)
    write_raw(path, hopper_data, drop=("actions",))
    with pytest.raises(common.UserError, match="missing key.*actions"):
        common.load_dataset("hopper", path)


# ---------------------------------------------------------------- trajectories
def test_split_trajectories_and_sampling(hopper_data):
    eps = common.split_trajectories(hopper_data)
    ends = hopper_data["terminals"] | hopper_data["timeouts"]
    for s, e, complete in eps:
        assert ends[s : e - 1].sum() == 0
        assert ends[e - 1] == complete
    assert sum(e - s for s, e, _ in eps) == len(ends)
    n_complete = sum(c for *_, c in eps)

    train, held = common.sample_expert_trajectories(hopper_data, 3, seed=7, num_heldout=2)
    train2, _ = common.sample_expert_trajectories(hopper_data, 3, seed=7, num_heldout=2)
    other, _ = common.sample_expert_trajectories(hopper_data, 3, seed=8, num_heldout=2)
    np.testing.assert_array_equal(train["observations"], train2["observations"])
    assert not np.array_equal(train["observations"], other["observations"])
    t_eps, h_eps = common.split_trajectories(train), common.split_trajectories(held)
    assert len(t_eps) == 3 and all(c for *_, c in t_eps) and len(h_eps) == 2
    # held-out states never appear in the training trajectories
    assert not (held["observations"][:, None, :] == train["observations"][None]).all(-1).any()
    # random, not the first N: over seeds the first trajectory is not always chosen
    first = hopper_data["observations"][eps[0][0]]
    picks = [
        (common.sample_expert_trajectories(hopper_data, 3, s)[0]["observations"] == first)
        .all(1)
        .any()
        for s in range(10)
    ]
    assert not all(picks)
    with pytest.raises(
        common.UserError,
        match=f"has {n_complete} complete trajectories, fewer than --num-expert-trajs 999",
    ):
        common.sample_expert_trajectories(hopper_data, 999, seed=0, allow_terminated=True)


def test_expert_demonstrations_are_full_length_unless_terminated_ones_are_allowed(hopper_data):
    ends_by_timeout = [
        e
        for s, e, ok in common.split_trajectories(hopper_data)
        if ok and hopper_data["timeouts"][e - 1]
    ]
    ends_by_fall = [
        e
        for s, e, ok in common.split_trajectories(hopper_data)
        if ok and hopper_data["terminals"][e - 1]
    ]
    assert len(ends_by_timeout) >= 3 and ends_by_fall  # the fixture has both kinds
    train, held = common.sample_expert_trajectories(hopper_data, 3, seed=0)
    for part in (train, held):
        for s, e, ok in common.split_trajectories(part):
            assert ok and part["timeouts"][e - 1] and not part["terminals"][s:e].any()
    n = len(ends_by_timeout)
    with pytest.raises(
        common.UserError,
        match=f"has {n} full-length \\(ended by a timeout\\) trajectories, fewer than",
    ):
        common.sample_expert_trajectories(hopper_data, n + 1, seed=0)
    train, _ = common.sample_expert_trajectories(hopper_data, n + 1, seed=0, allow_terminated=True)
    assert train["terminals"].any()


def test_obs_stats_combines_datasets():
    a = {"observations": np.zeros((10, 2), np.float32)}
    b = {"observations": np.full((30, 2), 4.0, np.float32)}
    mean, std = common.obs_stats(a, b)
    np.testing.assert_allclose(mean, [3.0, 3.0])
    np.testing.assert_allclose(std, np.sqrt(0.25 * 9 + 0.75 * 1) + 1e-3, rtol=1e-6)


def test_tensor_sampler_is_on_device_and_seeded(hopper_data):
    t = common.to_tensors(hopper_data, torch.device("cpu"), *common.obs_stats(hopper_data))
    assert abs(float(t["observations"].mean())) < 0.2
    b1 = common.sample_batch(t, 64, torch.Generator().manual_seed(0))
    b2 = common.sample_batch(t, 64, torch.Generator().manual_seed(0))
    assert b1["observations"].shape == (64, 11) and b1["actions"].shape == (64, 3)
    for k in b1:
        assert torch.equal(b1[k], b2[k])
    # rows stay aligned: each sampled (s, s') pair is a row of the dataset
    rows = torch.cat([t["observations"], t["next_observations"]], 1)
    pairs = torch.cat([b1["observations"], b1["next_observations"]], 1)
    assert (pairs[:, None, :] == rows[None]).all(-1).any(1).all()


# ---------------------------------------------------------------- statistics
@given(arrays(np.float64, st.integers(1, 60), elements=st.floats(-1e6, 1e6)))
def test_iqm_equals_scipy_trim_mean(x):
    assert common.iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25), rel=1e-9, abs=1e-6)


def test_normalized_score_d4rl_reference():
    low, high = common.D4RL_REF["hopper"]
    np.testing.assert_allclose(
        common.normalized_score("hopper", [low, high, (low + high) / 2], (low, high)),
        [0, 100, 50],
    )


def test_evaluate_runs_episodes_in_parallel():
    calls = []

    def zero_policy(obs):
        calls.append(obs.shape[0])
        return torch.zeros(obs.shape[0], 3)

    out = common.evaluate(
        zero_policy,
        "hopper",
        3,
        seed=0,
        obs_mean=np.zeros(11, np.float32),
        obs_std=np.ones(11, np.float32),
        device=torch.device("cpu"),
    )
    assert out["returns"].shape == (3,) and np.isfinite(out["returns"]).all()
    assert calls[0] == 3  # one batched call for all live episodes
    np.testing.assert_allclose(
        out["d4rl_normalized"],
        common.normalized_score("hopper", out["returns"], common.D4RL_REF["hopper"]),
    )
    again = common.evaluate(
        zero_policy,
        "hopper",
        3,
        seed=0,
        obs_mean=np.zeros(11, np.float32),
        obs_std=np.ones(11, np.float32),
        device=torch.device("cpu"),
    )
    np.testing.assert_array_equal(out["returns"], again["returns"])


def test_logger_writes_jsonl_and_tensorboard(tmp_path):
    class A:
        seed = 1

    log = common.Logger(str(tmp_path / "run"), A())
    log.log({"losses/x": torch.tensor(1.5), "eval/return": 3}, step=10)
    log.close()
    lines = [json.loads(line) for line in open(tmp_path / "run" / "metrics.jsonl")]
    assert lines == [{"step": 10, "losses/x": 1.5, "eval/return": 3.0}]
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tmp_path / "run"))


def test_read_metrics_merges_steps_and_skips_a_cut_line_and_dataset_tags(tmp_path):
    """The one reader of metrics.jsonl (the sweep, the report and its curves use it): a step
    logged twice (a resumed run) merges, the last value winning; a line a kill cut short is
    skipped. And the one rule that shortens a --dataset for file names."""
    (tmp_path / "metrics.jsonl").write_text(
        '{"step": 10, "a": 1.0}\n'
        '{"step": 20, "a": 2.0}\n{"step": 10, "a": 3.0, "b": 4.0}\n{"step": 30, "a'
    )
    assert common.read_metrics(str(tmp_path)) == {
        10: {"step": 10, "a": 3.0, "b": 4.0},
        20: {"step": 20, "a": 2.0},
    }
    assert common.read_metrics(str(tmp_path / "none")) == common.read_metrics(None) == {}
    assert common.dataset_tag("medium-replay") == "medium-replay"
    assert common.dataset_tag("/data/hopper-medium-v2.hdf5") == "hopper-medium-v2"
    assert common.dataset_tag("minari:mujoco/hopper/expert-v0") == "expert-v0"
    assert common.dataset_tag("minari:hopper-expert-v0") == "minari_hopper-expert-v0"


def test_checkpoint_is_atomic(tmp_path, monkeypatch):
    path = str(tmp_path / "checkpoint.pt")
    common.save_checkpoint(path, {"step": 1})

    def killed(obj, f, *a, **k):
        with open(f, "wb") as fh:
            fh.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", killed)
    with pytest.raises(KeyboardInterrupt):
        common.save_checkpoint(path, {"step": 2})
    monkeypatch.undo()
    assert common.load_checkpoint(path)["step"] == 1
    with open(path, "wb") as f:
        f.write(b"garbage")
    with pytest.raises(common.UserError, match="cannot read checkpoint"):
        common.load_checkpoint(path)


def test_halfcheetah_makes_no_mujoco_noise(tmp_path):
    """The deprecation notice of HalfCheetah's XML is neither printed nor logged to the
    working directory; a fresh process, since the handler is process-wide."""

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    code = (
        "import common as d; e = d.make_env('halfcheetah', seed=0); e.step(e.action_space.sample())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": repo},
    )
    assert out.returncode == 0, out.stderr
    assert "settotalmass" not in out.stderr + out.stdout
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


# ---------------------------------------------------------------- module layout
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ("bc", "irmirl", "rmirl", "recoil", "ibc")


def project_imports():
    """{module: the project modules it imports anywhere in its file, lazy imports included}, over
    the top-level files and tools/ (named tools.<name>, tools.bench.<name>)."""
    files = {f[:-3]: os.path.join(ROOT, f) for f in os.listdir(ROOT) if f.endswith(".py")}
    for folder, prefix in (("tools", "tools."), (os.path.join("tools", "bench"), "tools.bench.")):
        for f in os.listdir(os.path.join(ROOT, folder)):
            if f.endswith(".py") and f != "__init__.py":
                files[prefix + f[:-3]] = os.path.join(ROOT, folder, f)
    graph = {}
    for name, path in sorted(files.items()):
        with open(path) as f:
            tree = ast.parse(f.read())
        found = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)
        graph[name] = (found & set(files)) - {name}
    return graph


def find_cycle(graph):
    """A list of modules that import each other in a ring (first == last), or None."""
    state = {}  # name -> "open" while on the depth-first path, "done" after

    def visit(name, path):
        state[name] = "open"
        for dep in sorted(graph[name]):
            if state.get(dep) == "open":
                return path[path.index(dep) :] + [dep]
            if dep not in state and (cycle := visit(dep, path + [dep])):
                return cycle
        state[name] = "done"
        return None

    for name in sorted(graph):
        if name not in state and (cycle := visit(name, [name])):
            return cycle
    return None


def test_the_scripts_import_common_alone_and_tools_import_one_way():
    """The brief's shape: each script imports only common.py, so a script and common.py are all
    a copy needs; common.py imports no script and no tool but the dataset builder, lazily
    (common._builder), and the scripts import no tool at all."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None
    graph = project_imports()
    top = {f[:-3] for f in os.listdir(ROOT) if f.endswith(".py")}
    assert top == {"common", *SCRIPTS}, "the top level holds the five scripts and common.py only"
    for script in SCRIPTS:
        assert graph[script] == {"common"}, (script, graph[script])
    assert graph["common"] == {"tools.datasets"}
    # beside common's one lazy import of the builder, imports go one way: tools -> common
    assert find_cycle(graph | {"common": set()}) is None


def test_the_scripts_carry_the_algorithm_not_the_workshop():
    """The brief's size (issue 45): irmirl.py and rmirl.py at most 650 lines, every script's
    main at most 50 (the run around the algorithm is common.train)."""
    for script in SCRIPTS:
        with open(os.path.join(ROOT, f"{script}.py")) as f:
            source = f.read()
        if script in ("irmirl", "rmirl"):
            assert len(source.splitlines()) <= 650, script
        (main,) = [n for n in ast.parse(source).body if getattr(n, "name", None) == "main"]
        assert main.end_lineno - main.lineno + 1 <= 50, script


def test_installing_puts_no_module_on_a_users_path(tmp_path):
    """`pip install -e .` installs the dependencies and no module (pyproject: py-modules and
    packages empty): a generic top-level name (common, report, sweep) would shadow, or be
    shadowed by, a user's own. Where this checkout is the editable install, `import common`
    from another folder fails."""
    import importlib.metadata

    with open(os.path.join(ROOT, "pyproject.toml")) as f:
        text = f.read()
    assert re.search(r"^py-modules = \[\]$", text, re.M) and re.search(
        r"^packages = \[\]$", text, re.M
    )
    found = [
        d
        for d in importlib.metadata.distributions(name="offline-irl")
        if d.read_text("direct_url.json")
    ]
    if not found:
        pytest.skip("offline-irl is not installed (pip install -e .)")
    origin = json.loads(found[0].read_text("direct_url.json"))
    where = origin.get("url", "").removeprefix("file://")
    if not os.path.samefile(where, ROOT):
        pytest.skip(f"offline-irl is installed from {where}, not from this checkout ({ROOT})")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    for module in ("common", "sweep", "report", "tools"):
        out = subprocess.run(
            [sys.executable, "-c", f"import {module}"], cwd=tmp_path, env=env,
            capture_output=True, text=True,
        )  # fmt: skip
        assert out.returncode != 0 and "ModuleNotFoundError" in out.stderr, module


def test_tests_run_offline_but_loopback_stays_open():
    """conftest's guard, which every test runs under: a host off the machine is refused at
    once (TEST-NET-1, which would otherwise time out), a loopback server still answers."""
    with pytest.raises(NoInternet, match="192.0.2.1"):
        socket.create_connection(("192.0.2.1", 80), timeout=5)
    with pytest.raises(NoInternet, match="2001:db8"):
        socket.socket(socket.AF_INET6).connect_ex(("2001:db8::1", 80, 0, 0))
    with socket.create_server(("127.0.0.1", 0)) as server:
        with socket.create_connection(server.getsockname(), timeout=5) as client:
            assert client.getpeername() == server.getsockname()
