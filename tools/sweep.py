"""Sweeps: a grid of runs of the unchanged scripts, on this machine, Ray or Slurm.

    python tools/sweep.py --preset table1 --budget 0.01 --jobs 2  # Table 1 at 1% of its steps
    python tools/sweep.py --preset fig2 --launcher ray --address auto  # Fig. 2 on a Ray cluster
    python tools/sweep.py --algos irmirl --envs hopper --datasets medium-expert --seeds 1,2,3 \\
        --set td-weight=0.5,1,2 --set expert-ratio=0,0.5,1 \\
        --launcher slurm --partition cpu --time 600
    python tools/report.py runs/sweep-table1-b0.01  # Table 1 (markdown, JSON), Fig. 2, Fig. 3
                                              # (also: tools/sweep.py report)

Every run is `python <algo>.py ...` in its own process with one thread and its own folder
`<sweep-dir>/<run key>/`; the script writes its usual run folder inside it. Started again
with the same command, a sweep skips finished runs and resumes the others from their
checkpoints (bit-identical, as every script resumes). Runs that need the same pretrained
dynamics model (irmirl.py, rmirl.py) or the same not-yet-built dataset wait for the first
of them to prepare it instead of racing into the same cache file. tools/report.py reads what a
sweep wrote (sweep.json, the run folders); `python tools/sweep.py report ...` runs it. Docs:
docs/sweep.md.
"""

import argparse
import contextlib
import fcntl
import hashlib
import importlib
import io
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor

import numpy as np

# a tool of the repository: the scripts and common.py are one folder up
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import common  # noqa: E402
from common import UserError, dataset_tag, read_metrics  # noqa: E402

ALGOS = ("irmirl", "rmirl", "recoil", "ibc", "bc")
ENVS = tuple(common.ENV_IDS)
# BC and IBC learn from the expert trajectories alone (their scripts never read --dataset):
# one run per env and seed stands in every dataset row of Table 1, as in the paper.
IGNORES_DATASET = {"bc", "ibc"}
# flags the sweep sets itself for every run
RESERVED = {
    "env",
    "dataset",
    "seed",
    "out",
    "resume",
    "threads",
    "no-progress",
    "benchmark",
    "data-dir",
}

PRESETS = {
    # Table 1: every algorithm, 3 envs x 2 datasets x 3 seeds, the scripts' defaults (the paper's
    # settings: 10 expert trajectories for i-RMIRL and RMIRL, 20 for the others; 1M steps for the
    # model-based methods, 500k for RECOIL and IBC, 200k for BC)
    "table1": {
        "algos": ALGOS,
        "envs": ENVS,
        "datasets": ("medium-expert", "medium-replay"),
        "seeds": (1, 2, 3),
    },
    # Fig. 2: i-RMIRL on medium-expert, TD weight x expert rollout ratio
    "fig2": {
        "algos": ("irmirl",),
        "envs": ENVS,
        "datasets": ("medium-expert",),
        "seeds": (1, 2, 3),
        "set": ("td-weight=0.5,1,2", "expert-ratio=0,0.5,1"),
    },
}

# Updates/s of each script on one thread (hopper, `python <algo>.py --env hopper --benchmark 300
# --threads 1` on the project's 2-core CPU under a load of ~10; docs/sweep.md): the ETA's guess
# until the sweep's own runs have logged their speed.
UPDATES_PER_SECOND = {"bc": 106.8, "ibc": 5.8, "recoil": 11.4, "rmirl": 10.6, "irmirl": 8.6}
# a reduced budget evaluates at most this many times per run (the final 30 episodes aside)
MAX_EVALS = 20
SCORE = "eval/d4rl_normalized_score"  # the paper's scale


# ================================================================ the scripts' flags
_modules, _parsers = {}, {}


def script(algo):
    if algo not in _modules:
        if not os.path.isfile(os.path.join(ROOT, f"{algo}.py")):
            raise UserError(
                f"{algo}.py is not in this checkout; --algos takes {', '.join(present_algos())}"
            )
        _modules[algo] = importlib.import_module(algo)
    return _modules[algo]


def present_algos():
    return [a for a in ALGOS if os.path.isfile(os.path.join(ROOT, f"{a}.py"))]


def script_parser(algo):
    """The command line of `algo`.py (its build_parser()): each flag's kind and default."""
    if algo not in _parsers:
        _parsers[algo] = script(algo).build_parser()
    return _parsers[algo]


def parse_script_args(algo, argv):
    """The script's own flags and checks on a run's flags: a bad value stops the sweep before any
    run starts, with the script's message. What a run checks on disk before it starts (its --out,
    its checkpoint: the parser's run_checks) is left to the run, where and when it runs."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return script_parser(algo).parse_flags(argv)
    except SystemExit:
        message = (
            err.getvalue()
            .strip()
            .splitlines()[-1]
            .removeprefix("error: ")
            .removesuffix(" (see --help)")
        )
        raise UserError(f"{algo}.py rejects a flag of the sweep: {message}")


def key_part(value):
    """A flag value as a piece of a run key: a path's file stem, no
    characters a shell would mind."""
    value = dataset_tag(value) if os.sep in value else value
    return re.sub(r"[^A-Za-z0-9._+-]", "_", value)


# ================================================================ the grid
def parse_set(text):
    """`[algo:]flag=v1,v2,...` -> (algo or None, flag, [values])."""
    head, eq, values = text.partition("=")
    scope, _, flag = head.rpartition(":")
    flag = flag.strip().removeprefix("--")
    if not eq or not flag or not values:
        raise UserError(
            f"--set {text}: write --set [algo:]flag=v1,v2 (e.g. --set td-weight=0.5,1,2)"
        )
    if scope and scope not in ALGOS:
        raise UserError(
            f"--set {text}: unknown algorithm {scope!r}; choose one of: {', '.join(ALGOS)}"
        )
    if flag in RESERVED:
        raise UserError(
            f"--set {flag}: the sweep sets --{flag} itself (use --envs, --datasets, "
            "--seeds, --data-dir)"
        )
    return scope or None, flag, [v.strip() for v in values.split(",")]


def flag_values(algo, flag, values):
    """(argv fragment, parsed value, whether it differs from the default, label for the run key)
    for each value of one --set flag."""
    action = script_parser(algo).option(f"--{flag}")
    out = []
    for v in values:
        if action.nargs == 0:  # a switch such as --use-terminals: true adds it, false leaves it out
            if v.lower() not in ("true", "false"):
                raise UserError(
                    f"--set {flag}: --{flag} is a switch; give true or false, got {v!r}"
                )
            on = v.lower() == "true"
            out.append(
                ([f"--{flag}"] if on else [], action.const if on else action.default, v.lower())
            )
        else:
            try:
                parsed = action.type(v) if action.type else v
            except argparse.ArgumentTypeError as e:
                raise UserError(f"--set {flag}={v}: {e}")
            except ValueError:
                raise UserError(f"--set {flag}={v}: invalid {action.type.__name__} value {v!r}")
            out.append(([f"--{flag}", v], parsed, v))
    return [(fragment, parsed, parsed != action.default, label) for fragment, parsed, label in out]


# x budget, at least 1 (pretraining is a budget of gradient steps, docs/irmirl.md: not scaled)
SCALED_EPOCH_FLAGS = ("critic-lr-anneal-epochs",)


def step_flags(algo, budget, given):
    """--total-steps, --eval-every, --log-every and the epoch schedules (SCALED_EPOCH_FLAGS) of a
    run at `budget` x the script's default length (flags given with --set, `given` {flag: parsed
    value}, stay as given). A
    reduced budget scales the evaluation period alike but evaluates at most MAX_EVALS times;
    logging (and so the averaging window of the logged losses) divides the evaluation period,
    which is also the checkpoint period, so that a resumed run logs the same numbers as an
    uninterrupted one."""
    if budget == 1:
        return []
    parser = script_parser(algo)
    default = parser.get_default
    total = (
        given["total-steps"]
        if "total-steps" in given
        else max(1, round(default("total_steps") * budget))
    )
    flags = [] if "total-steps" in given else ["--total-steps", str(total)]
    if "eval-every" not in given:
        every = max(round(default("eval_every") * budget), math.ceil(total / MAX_EVALS), 1)
        logs = given.get("log-every", default("log_every"))
        log_every = logs if "log-every" in given else min(logs, every)
        every = max(log_every, round(every / log_every) * log_every)
        flags += ["--eval-every", str(every)]
        flags += ["--log-every", str(log_every)] if log_every != logs else []
    # schedules counted in epochs shrink with the steps, so a reduced run has the full run's shape
    for flag in SCALED_EPOCH_FLAGS:
        if parser.option(f"--{flag}") and flag not in given:
            flags += [f"--{flag}", str(max(1, round(default(flag.replace("-", "_")) * budget)))]
    return flags


def dynamics_key(ns):
    """The pretrained dynamics model a run loads or pretrains, by what its cache key depends on
    (common.dynamics_config, and the flags that choose its data and its file), or None for a
    script without one."""
    if not hasattr(ns, "dynamics_patience"):
        return None
    source = [getattr(ns, n) for n in common.DYNAMICS_SOURCE_FLAGS]
    return "dynamics:" + json.dumps([common.dynamics_config(ns), source], default=str)


def expand(args):
    """The sweep's runs, in launch order: each a dict (JSON-able, so that it travels to Ray and
    Slurm workers) with its key, script, flags, folder and the resources it may prepare."""
    sets = [parse_set(s) for s in args.set]
    for algo in args.algos:
        script(algo)
    for scope, flag, _ in sets:
        if scope is not None and scope not in args.algos:
            raise UserError(
                f"--set {scope}:{flag}: {scope} is not among --algos ({','.join(args.algos)})"
            )
        if not any(scope in (None, a) and script_parser(a).option(f"--{flag}") for a in args.algos):
            where = f"{scope}.py" if scope else ", ".join(f"{a}.py" for a in args.algos)
            raise UserError(f"--set {flag}: no flag --{flag} in {where}")
    data_dir = os.path.abspath(common.data_dir(args.data_dir))
    runs = {}
    for algo in args.algos:
        parser = script_parser(algo)
        mine = [(flag, flag_values(algo, flag, values)) for scope, flag, values in sets
                if scope in (None, algo) and parser.option(f"--{flag}")]  # fmt: skip
        twice = sorted({f for f, _ in mine if [g for g, _ in mine].count(f) > 1})
        if twice:  # two axes of one flag: the later would win in every run and garble the keys
            raise UserError(
                f"--set {twice[0]} is given twice for {algo}.py; give its values once "
                f"(--set {twice[0]}=v1,v2)"
            )
        for env in args.envs:
            # BC and IBC: one run per env and seed, whatever --datasets says
            for dataset in [None] if algo in IGNORES_DATASET else args.datasets:
                for seed in args.seeds:
                    for combo in _product([axis for _, axis in mine]):
                        argv = ["--env", env] + (["--dataset", dataset] if dataset else [])
                        argv += ["--seed", str(seed), "--data-dir", data_dir]
                        labels, given = [], {}
                        for (flag, axis), (fragment, parsed, differs, label) in zip(mine, combo):
                            argv += fragment
                            given[flag] = parsed
                            # the key names the grid's axes; a default value leaves it alone, so
                            # that Fig. 2's cell at the defaults is Table 1's run
                            if differs and len(axis) > 1:
                                labels.append(f"{flag}={key_part(label)}")
                        argv += ["--threads", str(args.cpus_per_run), "--no-progress"]
                        argv += step_flags(algo, args.budget, given)
                        ns = parse_script_args(algo, argv)
                        tag = dataset_tag(
                            ns.expert_dataset if algo in IGNORES_DATASET else ns.dataset
                        )
                        key = "-".join([algo, env, tag, f"s{seed}", *sorted(labels)])
                        if len(key) > 120:  # file names stop at 255 bytes
                            key = f"{key[:100]}-{hashlib.sha1(key.encode()).hexdigest()[:12]}"
                        names = ([] if algo in IGNORES_DATASET else [ns.dataset]) + [
                            ns.expert_dataset
                        ]
                        resources = [
                            common.builtin_path(env, n, data_dir)
                            for n in names
                            if n in common.BUILTIN_DATASETS
                        ]
                        resources += [dynamics_key(ns)] if dynamics_key(ns) else []
                        runs.setdefault(key, {
                            "key": key, "algo": algo, "env": env, "seed": seed,
                            "script": os.path.join(ROOT, f"{algo}.py"), "argv": argv,
                            "out": os.path.join(os.path.abspath(args.sweep_dir), key),
                            "total_steps": ns.total_steps, "threads": args.cpus_per_run,
                            "resources": sorted(set(resources)),
                        })  # fmt: skip
    # longest first (the sweep ends sooner), then seed-major, so that different datasets and
    # dynamics models are prepared side by side rather than one after another
    order = {a: i for i, a in enumerate(ALGOS)}
    return sorted(
        runs.values(),
        key=lambda r: (
            -r["total_steps"] / UPDATES_PER_SECOND[r["algo"]],
            r["seed"],
            order[r["algo"]],
            r["key"],
        ),
    )


def _product(axes):
    combos = [[]]
    for axis in axes:
        combos = [c + [v] for c in combos for v in axis]
    return combos


# ============================================================ one run (on any machine of the sweep)
def run_folder(out):
    """The script's run folder inside a run's own `out` (its only subfolder with an args.json or a
    checkpoint.pt; one with a checkpoint wins over a start that died before its first), or None."""
    if not os.path.isdir(out):
        return None
    folders = sorted(
        os.path.join(out, d)
        for d in os.listdir(out)
        if os.path.isfile(os.path.join(out, d, "checkpoint.pt"))
        or os.path.isfile(os.path.join(out, d, "args.json"))
    )
    with_checkpoint = [f for f in folders if os.path.isfile(os.path.join(f, "checkpoint.pt"))]
    return (with_checkpoint or folders or [None])[-1]


def logged_speeds(rows):
    """The updates/s a run logged, from its metrics rows."""
    return [r["charts/updates_per_second"] for r in rows if "charts/updates_per_second" in r]


def run_state(out, total_steps):
    """('finished' | 'resumable' | 'new', run folder, last logged step) of a run folder."""
    folder = run_folder(out)
    if folder is None:
        return "new", None, 0
    rows = read_metrics(folder)
    if "eval/normalized_score" in rows.get(total_steps, {}):
        return "finished", folder, total_steps
    if os.path.isfile(os.path.join(folder, "checkpoint.pt")):
        return "resumable", folder, max(rows, default=0)
    return "new", folder, max(rows, default=0)


# The child sets PR_SET_PDEATHSIG, then becomes `python <script> ...` (exec keeps the setting):
# a run dies with the process that started it, even when that one is killed with SIGKILL.
CHILD = (
    "import ctypes, os, signal, sys\n"
    "if sys.platform.startswith('linux'):\n"
    "    ctypes.CDLL(None).prctl(1, signal.SIGTERM)\n"
    "    if os.getppid() != int(os.environ['SWEEP_PARENT_PID']):\n"
    "        sys.exit(143)\n"
    "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])\n"
)
_children, _children_lock, _stopping = set(), threading.Lock(), threading.Event()
INTERRUPTED = {130, 143, 137, -2, -9, -15}  # Ctrl-C, SIGTERM, SIGKILL: the run resumes on restart


def execute_run(spec):
    """Run (or resume, or skip) one run to its end; returns what happened. Runs wherever the
    launcher puts it: a thread of this process, a Ray worker, a Slurm job. A lock file in the
    run's folder, inherited by the script's process, keeps a second process of the same run
    (say, the orphan of a killed sweep) from running at once: this one waits for it to end."""
    out = spec["out"]
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        start = time.time()
        state, folder, step = run_state(out, spec["total_steps"])
        result = {"key": spec["key"], "resumed_from": None, "rc": None, "error": None}
        if state == "finished":
            return result | {
                "status": "skipped",
                "final": read_metrics(folder)[spec["total_steps"]],
                "seconds": 0.0,
            }
        status_path = os.path.join(out, "status.json")
        # a resumed run's wall time adds its earlier attempts'; a restart throws their work away
        earlier = earlier_attempts_seconds(out) if state == "resumable" else 0.0
        # written before the script starts, so an attempt killed without cleanup (SIGKILL, a
        # lost node, a session's end) still leaves when it began for the next attempt to count
        with common.atomic_write(status_path) as tmp, open(tmp, "w") as f:
            json.dump(
                {
                    "key": spec["key"],
                    "status": "running",
                    "started": start,
                    "seconds_before": earlier,
                },
                f,
            )
        cmd = [sys.executable, "-c", CHILD, spec["script"], *spec["argv"], "--out", out]
        if state == "resumable":
            cmd += ["--resume", os.path.join(folder, "checkpoint.pt")]
            result["resumed_from"] = step
        # killed before its first checkpoint: start over, keep the old logs aside
        elif folder is not None:
            os.makedirs(os.path.join(out, ".abandoned"), exist_ok=True)
            shutil.move(folder, os.path.join(out, ".abandoned", os.path.basename(folder)))
        threads = str(spec.get("threads", 1))
        env = os.environ | {
            "OMP_NUM_THREADS": threads,
            "MKL_NUM_THREADS": threads,
            "SWEEP_PARENT_PID": str(os.getpid()),
        }
        with open(os.path.join(out, "log.txt"), "a") as log:
            log.write(
                f"# {time.strftime('%Y-%m-%d %H:%M:%S')} on {os.uname().nodename}: "
                f"{shlex.join(cmd[3:])}\n"
            )
            log.flush()
            with _children_lock:
                if _stopping.is_set():
                    return result | {"status": "interrupted", "final": None, "seconds": 0.0}
                proc = subprocess.Popen(
                    cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                    cwd=ROOT, pass_fds=(lock.fileno(),),
                )  # fmt: skip
                _children.add(proc)
            rc = proc.wait()
            with _children_lock:
                _children.discard(proc)
    state, folder, _ = run_state(out, spec["total_steps"])
    seconds = round(time.time() - start, 1)
    # status.json keeps the run's wall time over all its attempts (the report's cost table)
    result |= {"rc": rc, "seconds": seconds, "seconds_total": round(seconds + earlier, 1)}
    if rc == 0 and state == "finished":
        result |= {"status": "finished", "final": read_metrics(folder)[spec["total_steps"]]}
    else:
        status = "interrupted" if rc in INTERRUPTED else "failed"
        result |= {
            "status": status,
            "final": None,
            "error": last_error(os.path.join(out, "log.txt")),
        }
    # the bytes the run trained on (its args.json), so that runs of one cell can be compared
    with contextlib.suppress(OSError, ValueError, TypeError):
        with open(os.path.join(folder, "args.json")) as f:
            result["data_sha256"] = json.load(f).get("data_sha256")
    with common.atomic_write(status_path) as tmp, open(tmp, "w") as f:
        # the final row is in metrics.jsonl
        kept = {k: v for k, v in result.items() if k != "final"}
        json.dump(kept | {"time": time.strftime("%Y-%m-%d %H:%M:%S")}, f, indent=1)
    return result


def attempt_seconds(out):
    """Seconds since the running attempt of a run began (its status.json), 0 when unknown."""
    with contextlib.suppress(OSError, ValueError, TypeError, KeyError):
        with open(os.path.join(out, "status.json")) as f:
            status = json.load(f)
        if status.get("status") == "running":
            return max(0.0, time.time() - float(status["started"]))
    return 0.0


def earlier_attempts_seconds(out):
    """Wall time of a run's earlier attempts, from its status.json: the total an attempt wrote
    when it ended, or, for one killed before it could ("running"), its time from start to the
    last file its script wrote (a lower bound, short by at most one log period)."""
    with contextlib.suppress(OSError, ValueError, TypeError, KeyError):
        with open(os.path.join(out, "status.json")) as f:
            earlier = json.load(f)
        if earlier.get("status") != "running":
            return float(earlier.get("seconds_total", earlier.get("seconds", 0.0)))
        started, last = float(earlier["started"]), float(earlier["started"])
        for root, _, names in os.walk(out):
            for name in names:
                if name not in ("status.json", ".lock"):
                    with contextlib.suppress(OSError):
                        last = max(last, os.path.getmtime(os.path.join(root, name)))
        return float(earlier.get("seconds_before", 0.0)) + last - started
    return 0.0


def last_error(log_path):
    with open(log_path, errors="replace") as f:
        lines = [line.strip() for line in f.read()[-20_000:].splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith(("error:", "Traceback")) or "Error" in line]
    return (errors or lines or ["(no output)"])[-1][:300]


# ================================================================ launchers
class LocalLauncher:
    """--jobs workers on this machine; each runs one run at a time as its own process."""

    def __init__(self, jobs):
        self.capacity = jobs or os.cpu_count() or 1
        _stopping.clear()
        self.pool = ThreadPoolExecutor(self.capacity, thread_name_prefix="sweep")

    def submit(self, spec):
        return self.pool.submit(execute_run, spec)

    def done(self, handle):
        return handle.done()

    def result(self, handle):
        return handle.result()

    def lost(self, error):
        return False  # an exception in this process is a bug to report, not a lost worker

    def close(self):
        self.pool.shutdown()

    def stop(self, handles, sig=signal.SIGTERM):
        _stopping.set()
        with _children_lock:
            for proc in _children:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(sig)
        self.pool.shutdown(wait=True, cancel_futures=True)


class RayLauncher:
    """One Ray task per run (1 CPU, or 1 GPU with --gpus-per-run 1), on the cluster at --address,
    or on a local Ray instance started for the sweep. The sweep folder, the data dir and this
    checkout must be on a file system every node sees."""

    def __init__(self, address, jobs, cpus, gpus):
        try:
            import ray
        except ImportError:
            raise UserError('--launcher ray needs Ray: pip install -e ".[ray]"')
        self.ray = ray
        # the workers import this module (execute_run) from this checkout
        runtime_env = {
            "env_vars": {
                "PYTHONPATH": os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")]))
            }
        }
        quiet = {"log_to_driver": False, "logging_level": "warning", "runtime_env": runtime_env}
        if address:
            ray.init(address=address, **quiet)
        else:
            ray.init(num_cpus=(jobs or os.cpu_count()) * cpus, include_dashboard=False, **quiet)
        resources = ray.cluster_resources()
        per_run = resources.get("GPU", 0) // gpus if gpus else resources.get("CPU", 1) // cpus
        self.capacity = jobs or max(1, int(per_run))
        # by reference: the workers import sweep, instead of unpickling a copy of __main__
        from tools import sweep

        self.task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=0)(sweep.execute_run)

    def submit(self, spec):
        return self.task.remote(spec)

    def done(self, handle):
        return bool(self.ray.wait([handle], timeout=0)[0])

    def result(self, handle):
        return self.ray.get(handle)

    def lost(self, error):
        """A dead worker or node (not an exception of execute_run): the run resumes elsewhere."""
        return isinstance(
            error, (self.ray.exceptions.WorkerCrashedError, self.ray.exceptions.NodeDiedError)
        )

    def stop(self, handles, sig=None):
        for handle in handles:
            self.ray.cancel(handle, force=True)  # kills the worker; its script follows (PDEATHSIG)

    def close(self):
        self.ray.shutdown()


class SlurmLauncher:
    """One Slurm job per run through submitit (--partition, --time minutes, --cpus-per-run,
    --gpus-per-run); --slurm-cluster local runs the same jobs with submitit's local executor."""

    def __init__(self, sweep_dir, cluster, partition, time_min, jobs, cpus, gpus):
        try:
            import submitit
        except ImportError:
            raise UserError('--launcher slurm needs submitit: pip install -e ".[slurm]"')
        if cluster == "slurm" and shutil.which("sbatch") is None:
            raise UserError(
                "--launcher slurm: no Slurm here (sbatch not found); --slurm-cluster "
                "local tries it locally"
            )
        # the jobs import this module (execute_run) from this checkout; sbatch
        # passes the environment on
        os.environ["PYTHONPATH"] = os.pathsep.join(
            filter(None, [ROOT, os.environ.get("PYTHONPATH")])
        )
        self.executor = submitit.AutoExecutor(
            folder=os.path.join(sweep_dir, ".submitit", "%j"), cluster=cluster
        )
        params = {"timeout_min": time_min, "cpus_per_task": cpus, "name": "offline-irl-sweep"}
        if gpus:
            params["gpus_per_node"] = gpus
        if partition:
            params["slurm_partition"] = partition
        self.executor.update_parameters(**params)
        self.capacity = jobs or 10**6  # Slurm queues them
        from tools import sweep

        self.execute_run = sweep.execute_run

    def submit(self, spec):
        return self.executor.submit(self.execute_run, spec)

    def done(self, handle):
        return handle.done()

    def result(self, handle):
        return handle.result()

    def lost(self, error):
        """A job that ended without returning (past its --time, preempted, its
        node lost): it resumes."""
        from submitit.core.utils import UncompletedJobError

        return isinstance(error, UncompletedJobError)

    def stop(self, handles, sig=None):
        for handle in handles:
            with contextlib.suppress(Exception):
                handle.cancel(check=False)

    def close(self):
        pass  # the jobs are Slurm's


# ================================================================ the scheduler
def resource_ready(resource, runs):
    """A dataset is ready once its file exists; a dynamics model once a run that needs it has
    written its run folder (the scripts create it right after pretraining)."""
    if not resource.startswith("dynamics:"):
        return os.path.exists(resource)
    return any(
        resource in r["resources"]
        and os.path.isfile(os.path.join(run_folder(r["out"]) or "", "metrics.jsonl"))
        for r in runs
    )


def needs(spec):
    """The resources a run would prepare if they were missing (a resumed run loads its dynamics
    model from its checkpoint, so it needs no pretraining)."""
    resumable = run_state(spec["out"], spec["total_steps"])[0] == "resumable"
    return [r for r in spec["resources"] if not (resumable and r.startswith("dynamics:"))]


class Progress:
    """The live line: runs done / running / failed / queued, and an ETA. A run's time is its steps
    at the updates/s its algorithm logs (until one has logged, the benchmark numbers of
    UPDATES_PER_SECOND scaled by how fast the timed algorithms run against theirs), plus, for a
    run not started yet, what its finished siblings spent besides training (start-up, data,
    pretraining, evaluation), and for a running one what of that it has not spent yet: a run
    still pretraining has its pretraining ahead of it."""

    def __init__(self, runs, capacity, every, history=()):
        self.runs, self.capacity, self.every = runs, capacity, every
        self.tty, self.last_print, self.start = sys.stdout.isatty(), 0.0, time.time()
        # per algo, from finished runs: those `history` names (finished_in_folder), then this
        # sweep's as they finish
        self.speed, self.overhead = defaultdict(list), defaultdict(list)
        for spec, seconds in history:
            self.finished(spec, seconds)

    def finished(self, spec, seconds):
        rows = read_metrics(run_folder(spec["out"])).values()
        speed = logged_speeds(rows)
        if speed and seconds:
            self.speed[spec["algo"]] += speed
            self.overhead[spec["algo"]].append(
                max(0.0, seconds - spec["total_steps"] / np.mean(speed))
            )

    def eta(self, done, running):
        speed, steps = defaultdict(list, {a: v[-20:] for a, v in self.speed.items()}), {}
        running_for = {}
        for key in running:
            spec = next(r for r in self.runs if r["key"] == key)
            rows = read_metrics(run_folder(spec["out"]))
            steps[key] = max(rows, default=0)
            running_for[key] = attempt_seconds(spec["out"])
            logged = logged_speeds(rows.values())
            speed[spec["algo"]] += logged[-3:]
        # an algorithm not timed yet runs at its benchmark speed times this machine's factor:
        # the geometric mean of measured / benchmark over the algorithms already timed
        # (a machine 2x faster than the benchmark's is ~2x faster for every script)
        timed = [np.log(np.mean(v) / UPDATES_PER_SECOND[a]) for a, v in speed.items() if v]
        machine = float(np.exp(np.mean(timed))) if timed else 1.0
        left = []
        for r in self.runs:
            if r["key"] not in done:
                rate = (
                    np.mean(speed[r["algo"]])
                    if speed[r["algo"]]
                    else UPDATES_PER_SECOND[r["algo"]] * machine
                )
                extra = float(np.mean(self.overhead[r["algo"]] or [0.0]))
                if r["key"] in running:  # what it spent so far besides its logged steps
                    extra -= max(0.0, running_for[r["key"]] - steps[r["key"]] / rate)
                left.append((r["total_steps"] - steps.get(r["key"], 0)) / rate + max(0.0, extra))
        return max(sum(left) / self.capacity, max(left, default=0))

    def show(self, done, running, failed, queued, force=False):
        now = time.time()
        if not (force or self.tty or now - self.last_print >= self.every):
            return
        self.last_print = now
        eta = hms(self.eta(done | failed, running)) if (running or queued) else "0m00s"
        line = (
            f"sweep: {len(done)}/{len(self.runs)} done, {len(running)} running, {len(failed)} "
            f"failed, {len(queued)} queued | {hms(now - self.start)} elapsed, ETA {eta}"
        )
        print(
            ("\r" + line.ljust(100)) if self.tty else line, end="" if self.tty else "\n", flush=True
        )

    def say(self, text):
        print(("\r" + " " * 100 + "\r") if self.tty else "", end="")
        print(text, flush=True)


def finished_in_folder(sweep_dir):
    """(spec, wall seconds over all its attempts) of every finished run sweep.json lists, this
    sweep's or another's sharing the folder: the ETA's speeds and overheads before a run of this
    sweep has finished. Without them a sweep started beside finished siblings (one `tools/sweep.py`
    per core, each with its own seeds) guessed from the benchmark table: 2h37m for RMIRL runs
    whose finished sibling had taken 85 min."""
    history = []
    for key, entry in read_manifest(sweep_dir)["runs"].items():
        out = os.path.join(os.path.abspath(sweep_dir), key)
        with contextlib.suppress(OSError, ValueError, TypeError, KeyError):
            with open(os.path.join(run_folder(out) or out, "args.json")) as f:
                total_steps = json.load(f)["total_steps"]
            with open(os.path.join(out, "status.json")) as f:
                status = json.load(f)
            if run_state(out, total_steps)[0] == "finished" and entry["algo"] in ALGOS:
                seconds = status.get("seconds_total", status["seconds"])
                history.append(
                    ({"key": key, "algo": entry["algo"], "out": out, "total_steps": total_steps},
                     float(seconds))
                )  # fmt: skip
    return history


def hms(seconds):
    seconds = int(seconds)
    return (
        f"{seconds // 3600}h{seconds // 60 % 60:02d}m"
        if seconds >= 3600
        else f"{seconds // 60}m{seconds % 60:02d}s"
    )


def run_sweep(runs, launcher, poll=2.0, retries=2, progress_every=60, history=()):
    """Launch the runs as capacity and shared preparations allow; returns {key: result}.
    `history`: finished runs the ETA learns from before any of these finishes."""
    progress = Progress(runs, launcher.capacity, progress_every, history)
    done, failed, results, running, attempts = set(), set(), {}, {}, defaultdict(int)
    queue = []
    for r in runs:
        if run_state(r["out"], r["total_steps"])[0] == "finished":
            done.add(r["key"])
            results[r["key"]] = {"key": r["key"], "status": "skipped"}
        else:
            queue.append(r)
    if done:
        progress.say(f"{len(done)} of {len(runs)} runs are finished already; skipping them")
    try:
        while queue or running:
            for key, (spec, handle) in list(running.items()):
                if not launcher.done(handle):
                    continue
                del running[key]
                try:
                    result = launcher.result(handle)
                except Exception as e:
                    status = "interrupted" if launcher.lost(e) else "failed"
                    error = (
                        f"{type(e).__name__}: "
                        f"{str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
                    )
                    result = {"key": key, "status": status, "rc": None, "error": error[:300]}
                attempts[key] += 1
                if result["status"] == "interrupted" and attempts[key] <= retries:
                    progress.say(f"interrupted {key} ({result.get('error')}); resuming it")
                    queue.insert(0, spec)
                    continue
                results[key] = result
                if result["status"] in ("finished", "skipped"):
                    done.add(key)
                    progress.finished(spec, result.get("seconds"))
                    score = (result.get("final") or {}).get(SCORE)
                    how = f"final {SCORE} {score:.1f}" if score is not None else "finished"
                    progress.say(f"finished {key}: {how} ({hms(result.get('seconds', 0))})")
                else:
                    failed.add(key)
                    progress.say(
                        f"FAILED {key} (exit {result.get('rc')}): "
                        f"{result.get('error')}; log: {spec['out']}"
                    )
            preparing = {res for spec, _ in running.values() for res in needs(spec)}
            for spec in list(queue):
                if len(running) >= launcher.capacity:
                    break
                if any(res in preparing and not resource_ready(res, runs) for res in needs(spec)):
                    continue  # another run is building this dataset or pretraining this model
                queue.remove(spec)
                running[spec["key"]] = (spec, launcher.submit(spec))
                preparing.update(needs(spec))
            progress.show(done, running, failed, queue)
            if queue or running:
                time.sleep(poll)
    except KeyboardInterrupt:
        progress.say(
            f"\ninterrupted: stopping {len(running)} running runs; the same command resumes them"
        )
        launcher.stop([handle for _, handle in running.values()])
        raise
    progress.show(done, running, failed, queue, force=True)
    if progress.tty:
        print()
    return results


# ================================================================ command line
def csv(kind):
    def parse(text):
        try:
            return [kind(v.strip()) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be a comma-separated list of {kind.__name__}, got {text!r}"
            )

    parse.__name__ = kind.__name__
    return parse


def parse_args(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    # fmt: off
    p = common.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="`python tools/report.py SWEEP_DIR` writes the tables and figures."
    )
    g = p.add_argument_group("grid (a preset fills what is not given)")
    g.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help="table1 or fig2: the paper's grids")
    g.add_argument("--algos", type=csv(str), default=None, help=f"comma list of {', '.join(ALGOS)}")
    g.add_argument("--envs", type=csv(common.env_name), default=None,
                   help=f"comma list of {', '.join(ENVS)}")
    g.add_argument("--datasets", type=csv(str), default=None,
                   help="comma list of built-in names or .hdf5 paths")
    g.add_argument("--seeds", type=csv(common.SEED), default=None, help="comma list, e.g. 1,2,3")
    g.add_argument("--set", action="append", default=[], metavar="[ALGO:]FLAG=V1,V2",
                   help="a script flag and its values, one axis of the grid (repeatable)")
    g.add_argument("--budget", type=common.POSITIVE_FLOAT, default=1.0,
                   help="fraction of each script's default --total-steps (and evaluation period)")
    g.add_argument("--data-dir", default=None,
                   help="built-in dataset and dynamics cache of every run")
    g.add_argument("--sweep-dir", default=None,
                   help="one folder per run in here (default runs/sweep-<preset>-b<budget>)")
    g.add_argument("--dry-run", action="store_true",
                   help="list the runs, their state and command; run nothing")
    g = p.add_argument_group("launcher")
    g.add_argument("--launcher", choices=["local", "ray", "slurm"], default="local")
    g.add_argument("--jobs", type=common.POSITIVE_INT, default=None,
                   help="runs at a time (default: local CPUs; Ray: the cluster's "
                   "CPUs; Slurm: no limit)")
    g.add_argument("--cpus-per-run", type=common.POSITIVE_INT, default=1,
                   help="torch threads and CPUs per run")
    g.add_argument("--gpus-per-run", type=int, choices=[0, 1], default=0,
                   help="Ray / Slurm: one GPU per run")
    g.add_argument("--address", default=None,
                   help="Ray: join this cluster (e.g. auto); default a local instance")
    g.add_argument("--partition", default=None, help="Slurm partition")
    g.add_argument("--time", type=common.POSITIVE_INT, default=24 * 60,
                   help="Slurm time limit per run, minutes")
    g.add_argument("--slurm-cluster", choices=["slurm", "local", "debug"], default="slurm",
                   help="submitit executor: slurm, or local to try the same jobs on this machine")
    g.add_argument("--retries", type=common.NON_NEGATIVE_INT, default=2,
                   help="resume an interrupted run (lost worker, job past its time) "
                   "this many times")
    g.add_argument("--poll", type=common.POSITIVE_FLOAT, default=2.0, help=argparse.SUPPRESS)
    g.add_argument("--progress-every", type=common.POSITIVE_FLOAT, default=60.0,
                   help="seconds between progress lines when the output is not a terminal")
    # fmt: on
    args = p.parse_args(argv)
    args.argv = argv
    preset = PRESETS.get(args.preset, {})
    if args.preset is None and args.algos is None:
        p.error("give --algos (and --envs, --datasets, --seeds) or a --preset")
    args.algos = args.algos or [a for a in preset["algos"] if a in present_algos()]
    args.envs = args.envs or list(preset.get("envs", ["hopper"]))
    args.datasets = args.datasets or list(preset.get("datasets", ["medium-replay"]))
    args.seeds = args.seeds or list(preset.get("seeds", [1]))
    # a flag the command line sets replaces the preset's axis for it (--preset fig2 --set
    # td-weight=2: one TD weight, not the preset's three and a fourth)
    given = {s.partition("=")[0].rpartition(":")[2].strip().removeprefix("--") for s in args.set}
    args.set = [s for s in preset.get("set", ()) if s.partition("=")[0] not in given] + args.set
    if args.gpus_per_run and args.launcher == "local":
        p.error(
            "--gpus-per-run is for --launcher ray or slurm (local runs pick their device "
            "with --set device=...)"
        )
    if args.address and args.launcher != "ray":
        p.error("--address is for --launcher ray")
    if args.sweep_dir is None:
        args.sweep_dir = os.path.join("runs", f"sweep-{args.preset or 'grid'}-b{args.budget:g}")
    return args


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def write_manifest(sweep_dir, runs, argv):
    """sweep.json: every run of the sweep and its flags. The same folder with other flags for a
    run (another budget, say) would mix two sweeps' numbers: refused."""
    path = os.path.join(sweep_dir, "sweep.json")
    # two sweeps started at once in one folder: each adds its runs to what the other wrote
    with common.file_lock(path, f"waiting for another sweep writing {path}"):
        _update_manifest(path, sweep_dir, runs, argv)


def read_manifest(sweep_dir):
    """sweep.json of a sweep folder ({"runs": {}, "commands": []} when there is none)."""
    path = os.path.join(sweep_dir, "sweep.json")
    if not os.path.isfile(path):
        return {"runs": {}, "commands": []}
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise UserError(
            f"{path} is unreadable ({e}); restore it, or give this sweep another --sweep-dir"
        )


def same_run(recorded, run):
    """Whether a sweep.json entry (None: not there) is `run`: the same flags, or the same
    values written otherwise (Fig. 2's cell at the defaults is Table 1's run)."""
    if recorded is None or recorded["argv"] == run["argv"]:
        return True
    return vars(parse_script_args(run["algo"], recorded["argv"])) == vars(
        parse_script_args(run["algo"], run["argv"])
    )


def _update_manifest(path, sweep_dir, runs, argv):
    manifest = read_manifest(sweep_dir)
    for r in runs:
        old = manifest["runs"].get(r["key"])
        if not same_run(old, r):
            raise UserError(
                f"{sweep_dir} already holds run {r['key']} with other flags "
                f"({shlex.join(old['argv'])}); give this sweep another --sweep-dir"
            )
        manifest["runs"][r["key"]] = {"algo": r["algo"], "argv": r["argv"]}
    manifest["commands"].append({"time": time.strftime("%Y-%m-%d %H:%M:%S"), "argv": argv})
    with common.atomic_write(path) as tmp, open(tmp, "w") as f:
        json.dump(manifest, f, indent=1)


def main(args):
    if not args.dry_run and (problem := common.folder_problem(args.sweep_dir)):
        raise UserError(f"--sweep-dir {args.sweep_dir}: {problem}; give a folder you can write")
    runs = expand(args)
    if args.dry_run:
        recorded = read_manifest(args.sweep_dir)["runs"]
        for r in runs:
            state, _, step = run_state(r["out"], r["total_steps"])
            where = f"{state} at step {step}" if state == "resumable" else state
            if not same_run(recorded.get(r["key"]), r):  # a real sweep refuses it
                where = "held with other flags"
            print(f"{r['key']:<60} {where:<24} python {r['algo']}.py {shlex.join(r['argv'])}")
        print(f"{len(runs)} runs in {args.sweep_dir}")
        return {}
    if args.launcher == "local":
        launcher = LocalLauncher(args.jobs)
    elif args.launcher == "ray":
        launcher = RayLauncher(args.address, args.jobs, args.cpus_per_run, args.gpus_per_run)
    else:
        launcher = SlurmLauncher(
            os.path.abspath(args.sweep_dir), args.slurm_cluster, args.partition, args.time,
            args.jobs, args.cpus_per_run, args.gpus_per_run,
        )  # fmt: skip
    write_manifest(args.sweep_dir, runs, args.argv)
    print(
        f"sweep: {len(runs)} runs in {args.sweep_dir}, {args.launcher} launcher, "
        f"{launcher.capacity} at a time"
    )
    # SIGTERM (kill, a scheduler stopping the sweep) ends it like Ctrl-C: the runs stop at their
    # last checkpoint and the same command resumes them
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if main_thread else None
    try:
        results = run_sweep(
            runs, launcher, poll=args.poll, retries=args.retries,
            progress_every=args.progress_every, history=finished_in_folder(args.sweep_dir),
        )  # fmt: skip
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
        launcher.close()
    failed = sorted(k for k, r in results.items() if r["status"] not in ("finished", "skipped"))
    if failed:
        raise UserError(
            f"{len(failed)} of {len(runs)} runs failed "
            f"({', '.join(failed[:5])}); logs: <run>/log.txt"
        )
    print(f"sweep: all {len(runs)} runs finished; report: python tools/report.py {args.sweep_dir}")
    return results


if __name__ == "__main__":
    if sys.argv[1:2] == [
        "report"
    ]:  # the report's command of old: tools/report.py is that program now
        os.execv(
            sys.executable,
            [sys.executable, os.path.join(ROOT, "tools", "report.py"), *sys.argv[2:]],
        )
    common.run_cli(main, parse_args)
