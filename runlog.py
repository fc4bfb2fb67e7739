"""A run's files: its folder, log, metrics, checkpoints, and what a resume may change.

The run folder (<out>/<script>-<env>-<dataset>-s<seed>-<time>, locked while a run writes there),
its Logger (TensorBoard, metrics.jsonl, W&B) and the reader of metrics.jsonl that the sweep and
the report use; atomic checkpoints of everything a bit-identical resume needs (modules, the
sampling generator, the global random state) and the refusal of a resume under other training
settings; the training metrics a log period sums on the device (RunningMeans). Of the project it
imports only offline_data.py; common.py re-exports the names the scripts call as `common.X`.
"""

import contextlib
import itertools
import json
import math
import os
import random
import time

import numpy as np
import torch

from offline_data import UserError, atomic_write


# -------------------------------------------------------------- the run folder, its log and metrics
def metrics_row(line):
    """One line of metrics.jsonl as a dict with its "step"; None for a line a kill cut short."""
    try:
        row = json.loads(line)
    except ValueError:
        return None
    return row if isinstance(row, dict) and "step" in row else None


def read_metrics(run_dir):
    """metrics.jsonl of a run folder as {step: that step's rows merged}: a resumed run logs some
    steps twice (the last wins), and a killed one may have left a half-written last line
    (skipped). {} when there is none (run_dir None: a run not started)."""
    rows = {}
    path = os.path.join(run_dir, "metrics.jsonl") if run_dir else ""
    if os.path.isfile(path):
        with open(path) as f:
            for row in filter(None, map(metrics_row, f)):
                rows.setdefault(row["step"], {}).update(row)
    return rows


def dataset_tag(name):
    """A --dataset's short name in run folder and file names: a path's file
    stem, `:` and `/` as `_`."""
    return os.path.splitext(os.path.basename(name))[0].replace(":", "_").replace("/", "_")


def _logged_step(line):
    """The step of one metrics.jsonl row; inf for a line cut short by a kill (dropped on resume)."""
    row = metrics_row(line)
    return math.inf if row is None else row["step"]


class Logger:
    """TensorBoard + metrics.jsonl in the run folder (+ W&B with --track)."""

    def __init__(self, run_dir, args, track=False, start_step=0):
        """`start_step`: the step a resumed run continues from. A run killed after its last
        checkpoint had already logged steps it will now log again; those rows are dropped from
        metrics.jsonl and hidden in TensorBoard (purge_step), so each step appears once."""
        from torch.utils.tensorboard import SummaryWriter

        self.run_dir = run_dir
        os.makedirs(run_dir, exist_ok=True)
        self._lock = _lock_run_dir(run_dir)  # before anything is written there
        with open(os.path.join(run_dir, "args.json"), "w") as f:
            json.dump(vars(args), f, indent=1, default=str)
        path = os.path.join(run_dir, "metrics.jsonl")
        if start_step and os.path.exists(path):
            with open(path) as f:
                kept = [line for line in f if _logged_step(line) <= start_step]
            with atomic_write(path) as tmp, open(tmp, "w") as f:
                f.writelines(kept)
        self.writer = SummaryWriter(run_dir, purge_step=start_step + 1 if start_step else None)
        self.jsonl = open(path, "a")
        self.wandb = None
        if track:
            try:
                import wandb
            except ImportError:
                raise UserError("--track needs wandb: pip install wandb")
            self.wandb = wandb.init(config=vars(args), name=os.path.basename(run_dir), dir=run_dir)

    def log(self, metrics, step):
        clean = {k: float(v) for k, v in metrics.items()}
        for k, v in clean.items():
            self.writer.add_scalar(k, v, step)
        self.jsonl.write(json.dumps({"step": step, **clean}) + "\n")
        self.jsonl.flush()
        if self.wandb is not None:
            self.wandb.log(clean, step=step)

    def close(self):
        self.writer.close()
        self.jsonl.close()
        if self.wandb is not None:
            self.wandb.finish()
        if self._lock is not None:
            os.close(self._lock)


def _lock_run_dir(run_dir):
    """A lock on the run folder itself (flock of the directory; POSIX only), held while a run
    writes there, so that a second process resuming the same run refuses instead of interleaving
    its checkpoints and metrics with the first's. Returns the descriptor that holds it, or None."""
    try:
        import fcntl
    except ImportError:  # Windows
        return None
    fd = os.open(run_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise UserError(
            f"{run_dir} is in use by another process running this run; wait for it to end"
        )
    return fd


def run_dir_for(args, script, dataset=None):
    """<out>/<script>-<env>-<dataset>-s<seed>-<time>, created here; a resumed run keeps its folder.
    The name has a one-second clock, so two runs started together could pick the same one: the
    folder is made with an atomic mkdir, and a run that finds its name
    taken takes <name>-2, -3..."""
    if args.resume:
        return os.path.dirname(os.path.abspath(args.resume))
    tag = dataset_tag(dataset or args.dataset)
    name = os.path.join(
        args.out, f"{script}-{args.env}-{tag}-s{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    try:
        os.makedirs(args.out, exist_ok=True)
        for n in itertools.count(1):
            path = name if n == 1 else f"{name}-{n}"
            try:
                os.mkdir(path)
                return path
            except FileExistsError:
                continue
    except OSError as e:  # --out was checked at the start; it changed since
        raise UserError(
            f"--out {args.out}: cannot make the run folder ({e.strerror}); give a "
            "folder you can write"
        )


# ------------------------------------------------------ checkpoints, random state, training metrics
def save_checkpoint(path, state):
    """Atomic torch.save: a killed run never leaves a half-written checkpoint."""
    with atomic_write(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path, mmap=False):
    """The checkpoint at `path` (mmap: tensors left on disk until read)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except PermissionError:
        raise UserError(
            f"--resume {path}: permission denied; make it readable (chmod u+r) "
            "or copy the run folder"
        )
    except Exception as e:  # a truncated zip raises RuntimeError, a wrong file UnpicklingError
        raise UserError(f"--resume {path}: cannot read checkpoint ({str(e).splitlines()[0]})")


def rng_state():
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
    }


def set_rng_state(state):
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def check_finite(losses, step):
    """Stop with a message naming the loss and the step; called every log period."""
    for name, value in losses.items():
        if not math.isfinite(float(value)):
            raise UserError(
                f"loss {name} became non-finite at step {step}; stopping, the last checkpoint is "
                "kept (try a lower learning rate or another seed)"
            )


class RunningMeans:
    """Training metrics without a host sync per step: `add` sums 0-dim tensors on the device,
    `latest` keeps the last value of a periodic one (rollout length, adversarial loss), and
    `flush` reads everything in one transfer per log period, checks it is finite and adds
    the period's updates/s: training throughput, with the time spent in `paused` blocks
    (evaluation episodes, checkpoint writes) left out, so that a reduced run that evaluates
    every few hundred steps logs the speed a full-length run trains at (sweep.py prices
    the full Table 1 with it)."""

    def __init__(self, start_step=0):
        self.names, self.sums, self.count, self.latest = None, None, 0, {}
        self.t0, self.t0_step = time.perf_counter(), start_step

    def start(self, step):
        """The clock of updates/s starts now, at `step` (0, or the step a resume continues)."""
        self.t0, self.t0_step = time.perf_counter(), step

    def add(self, metrics):
        values = torch.stack([v.detach() for v in metrics.values()])
        if self.names is None:
            self.names, self.sums = list(metrics), torch.zeros_like(values)
        elif self.sums.device != values.device:  # restored from a checkpoint (on the CPU)
            self.sums = self.sums.to(values.device)
        self.sums += values
        self.count += 1

    def state_dict(self):
        """What a checkpoint keeps so that a resumed run logs the rows the uninterrupted one
        does: the sums and count of the open log period and the last value of each periodic
        metric (an adversarial phase's losses are logged until the next phase)."""
        return {"names": self.names, "sums": self.sums, "count": self.count,
                "latest": dict(self.latest)}  # fmt: skip

    def load_state_dict(self, state):
        self.names, self.sums, self.count = state["names"], state["sums"], state["count"]
        self.latest = dict(state["latest"])

    @contextlib.contextmanager
    def paused(self):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.t0 += time.perf_counter() - start

    def flush(self, step):
        names = (self.names or []) + list(self.latest)
        parts = ([self.sums / max(self.count, 1)] if self.names else []) + [
            torch.as_tensor(v, dtype=torch.float32)
            .reshape(1)
            .to(self.sums.device if self.names else "cpu")
            for v in self.latest.values()
        ]
        values = dict(zip(names, torch.cat(parts).tolist() if parts else []))
        check_finite(values, step)
        now = time.perf_counter()
        values["charts/updates_per_second"] = (step - self.t0_step) / max(now - self.t0, 1e-9)
        if self.sums is not None:
            self.sums.zero_()
        self.count, self.t0, self.t0_step = 0, now, step
        return values


# ---------------------------------------------------------------- what a resume may change
# The flags a --resume may give other values than the run that wrote the checkpoint: how long it
# trains (no schedule depends on --total-steps), what it logs, evaluates and saves (evaluation
# runs its own envs, on seeds of its own), where and how fast it runs, where data are cached
# (built-in datasets are the same arrays in any cache; a resumed run loads its dynamics model
# from the checkpoint, not from --dynamics-path). Any other flag changes the training itself:
# the resume refuses it, as continuing one run under another run's settings gives numbers of
# neither. --device may change its spelling (auto, cuda), not the device the run was on.
RESUME_MAY_CHANGE = frozenset(
    {
        "total_steps", "eval_every", "eval_episodes", "final_eval_episodes", "log_every",
        "checkpoint_every", "save_model", "track", "no_progress", "out", "resume", "threads",
        "device", "benchmark", "data_dir",
        "dynamics_path",
    }
)  # fmt: skip


def _same_setting(saved, given):
    # a dataset file named by another path (relative here, absolute there) is the same setting
    if saved == given:
        return True
    paths = (
        isinstance(saved, str)
        and isinstance(given, str)
        and os.path.isfile(saved)
        and os.path.isfile(given)
    )
    return paths and os.path.samefile(saved, given)


def refuse_other_settings(path, saved, given, flag=lambda k: "--" + k.replace("_", "-")):
    """UserError when a flag outside RESUME_MAY_CHANGE has another value in `given` (this run's
    arguments) than in `saved` (the checkpoint's); `flag` names a flag from its dest. Data: the
    fingerprints of the datasets loaded (data_sha256) must be the checkpoint's, so that another
    file under the same name, or a dataset rebuilt to other bytes, is refused."""
    other = {
        role: (sha, given.get("data_sha256", {}).get(role))
        for role, sha in (saved.get("data_sha256") or {}).items()
        if "data_sha256" in given and given["data_sha256"].get(role) != sha
    }
    if other:
        diff = "; ".join(
            f"{role} sha256 {a[:12]}, now {(b or 'none')[:12]}" for role, (a, b) in other.items()
        )
        raise UserError(
            f"--resume {path}: the run trained on other data ({diff}); resume it on the dataset "
            "files it trained on (args.json in its folder names them and their data_sha256)"
        )
    changed = [
        k
        for k in given
        if k not in RESUME_MAY_CHANGE and k in saved and not _same_setting(saved[k], given[k])
    ]
    if changed:
        diff = "; ".join(f"{flag(k)} {saved[k]!r}, now {given[k]!r}" for k in changed[:4])
        may = ", ".join(sorted(flag(k) for k in RESUME_MAY_CHANGE if k in saved or k in given))
        raise UserError(
            f"--resume {path}: the run was trained with other settings ({diff}); resume it "
            "with its own flags (args.json in its folder) or start a new run; a resume "
            f"may change only {may}"
        )


# ---------------------------------------------------------------- training state
def save_training_state(path, step, modules, generator, **extra):
    """Atomic checkpoint of everything a bit-identical resume needs: each module's or
    optimiser's state_dict under its name, the sampling generator, the global RNGs, the step."""
    state = {name: m.state_dict() for name, m in modules.items()}
    # the device too: a generator's state (hence the resume) is the device kind's own
    state.update(
        step=step,
        generator=generator.get_state(),
        rng=rng_state(),
        device=generator.device.type,
        **extra,
    )
    save_checkpoint(path, state)


def load_training_state(path, modules, generator, args=None):
    """Restore what save_training_state wrote into `modules` and `generator`; returns the step.
    With `args`, the run's arguments as the script filled them in, a resume under other training
    settings is refused (the flags given were compared when parsed: check_resume)."""
    ckpt = load_checkpoint(path)
    if args is not None:
        refuse_other_settings(path, ckpt.get("args", {}), vars(args))
    try:
        for name, m in modules.items():
            if isinstance(m, RunningMeans) and name not in ckpt:
                continue  # a checkpoint from before the metrics travelled with it
            m.load_state_dict(ckpt[name])
        generator.set_state(ckpt["generator"])
    except (KeyError, RuntimeError, ValueError) as e:
        raise UserError(
            f"--resume {path}: the checkpoint does not fit this script and these flags "
            f"({str(e).splitlines()[0][:200]}); resume with the flags of the run that wrote it"
        )
    set_rng_state(ckpt["rng"])
    return ckpt["step"]
