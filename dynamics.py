"""The dynamics ensemble of irmirl.py and rmirl.py: algorithm code two scripts share.

MBPO's probabilistic ensemble (Janner et al. 2019, https://arxiv.org/abs/1906.08253), paper
Appendix C "Dynamics model pre-training": the ensemble (its layers are common.EnsembleLinear),
its Gaussian NLL and the elites' mixture log-likelihood, supervised pretraining with held-out
early stopping and its cache (pretrain_dynamics, keyed by dynamics_config and the exact rows),
branched model rollouts and their ring buffer, the real env's termination rule, the shared
flags (add_dynamics_args) and the data of a model-based IRL run (load_irl_data). The model
lives in the run's normalised observation space (obs_stats of expert + suboptimal data), so
the rollout stop threshold of 30 is measured in dataset standard deviations.

bc.py, recoil.py and ibc.py do not import it. Imports go one way:
dynamics -> common -> offline_data.
"""

import hashlib
import json
import math
import os
import time
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from common import (
    NON_NEGATIVE_INT,
    POSITIVE_FLOAT,
    POSITIVE_INT,
    EnsembleLinear,
    UserError,
    adam_kwargs,
    data_dir,
    dataset_tag,
    file_lock,
    folder_problem,
    load_dataset,
    obs_stats,
    progress,
    record_data,
    sample_expert_trajectories,
    save_checkpoint,
    select,
    to_tensors,
)

# penalty on the learned log-variance bounds: the authors' release uses 0.001 (MBPO's code 0.01)
LOGVAR_BOUND_WEIGHT = 1e-3
# MBPO's per-layer L2 on the weights, input layer to output layer, as the authors' release sets it
# (its output layer 7.5e-5, not MBPO's 1e-4) and applies it: a loss term, inside the gradient clip
DYNAMICS_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5)
# initial learned log-variance bounds: the release's log(0.04^2) and log(1.6^2). Its targets are
# normalised-unit deltas, ours standardised ones (unit variance per dimension): the bounds start
# looser than they need, and are learned either way
LOGVAR_BOUNDS_INIT = (math.log(0.04**2), math.log(1.6**2))
# the saved model's format, part of its cache key: v2 (2026-12-18) is the release's decay and
# bounds, so a model pretrained under the old loss is not loaded as if it were one of these; v3
# (2026-12-24) draws the model's weights and pretraining from the seed alone (pretrain_dynamics):
# a v2 file's weights depend on which script pretrained it
DYNAMICS_FORMAT = "offline-irl-dynamics-v3"


class DynamicsEnsemble(nn.Module):
    """Each member predicts a diagonal Gaussian over the standardised change of the
    normalised observation: z = (s' - s - delta_mean) / delta_std."""

    def __init__(self, obs_dim, act_dim, members=7, elites=5, hidden=200, layers=3):
        super().__init__()
        if not 0 < elites <= members:
            raise UserError(f"--num-elites must be in [1, --num-members={members}], got {elites}")
        dims = [obs_dim + act_dim] + [hidden] * layers + [2 * obs_dim]
        if len(dims) - 1 != len(DYNAMICS_WEIGHT_DECAYS):
            raise ValueError(
                "MBPO's weight decays are given for "
                f"{len(DYNAMICS_WEIGHT_DECAYS) - 1} hidden layers"
            )
        self.layers = nn.ModuleList(
            EnsembleLinear(members, i, o) for i, o in zip(dims[:-1], dims[1:])
        )
        self.min_logvar = nn.Parameter(torch.full((obs_dim,), LOGVAR_BOUNDS_INIT[0]))
        self.max_logvar = nn.Parameter(torch.full((obs_dim,), LOGVAR_BOUNDS_INIT[1]))
        self.register_buffer("delta_mean", torch.zeros(obs_dim))
        self.register_buffer("delta_std", torch.ones(obs_dim))
        self.register_buffer("elites", torch.arange(elites))

    @torch.no_grad()
    def reset_parameters(self):
        """The weights and bounds a fresh ensemble has (EnsembleLinear's init, nn.Linear's
        default per member), drawn from the current torch RNG."""
        for layer in self.layers:
            bound = 1 / math.sqrt(layer.weight.shape[1])
            layer.weight.uniform_(-bound, bound)
            layer.bias.uniform_(-bound, bound)
        self.min_logvar.fill_(LOGVAR_BOUNDS_INIT[0])
        self.max_logvar.fill_(LOGVAR_BOUNDS_INIT[1])
        self.delta_mean.zero_()
        self.delta_std.fill_(1.0)
        self.elites.copy_(torch.arange(self.elites.numel()))

    def forward(self, obs, act, members=None):
        """-> (mean, logvar) of z, each [members, batch, obs_dim]."""
        x = torch.cat([obs, act], -1)
        for layer in self.layers[:-1]:
            x = F.silu(layer(x, members))
        mean, logvar = self.layers[-1](x, members).chunk(2, -1)
        # MBPO's soft bounds: smooth clamps whose limits are learned (and pulled in by the penalty)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def decay_loss(self):
        """MBPO's per-layer L2 as a loss term, sum_l c_l ||W_l||^2 / 2 over every member's weights
        (not the biases): added to the model's loss, so the gradient clip sees it too."""
        return sum(
            c * layer.weight.pow(2).sum() / 2
            for layer, c in zip(self.layers, DYNAMICS_WEIGHT_DECAYS)
        )

    def target(self, obs, next_obs):
        return (next_obs - obs - self.delta_mean) / self.delta_std

    def next_obs(self, obs, z):
        return obs + self.delta_mean + self.delta_std * z

    def sample_next(self, obs, act):
        """One model step: each row goes through one elite, chosen uniformly at random.
        A random permutation deals the rows to the elites (in a random order) in shares of
        ceil(n / K), so each row costs one member's forward pass instead of all of them."""
        n, k = obs.shape[0], self.elites.numel()
        per = -(-n // k)
        perm = torch.randperm(n, device=obs.device)
        # pad by repeating rows; their results are dropped
        rows = torch.cat([perm, perm[: per * k - n]])
        # the short last share lands on a random elite
        members = self.elites[torch.randperm(k, device=obs.device)]
        mean, logvar = self(obs[rows].view(k, per, -1), act[rows].view(k, per, -1), members)
        z = (mean + torch.randn_like(mean) * (0.5 * logvar).exp()).reshape(k * per, -1)[:n]
        out = torch.empty_like(obs)
        out[perm] = z
        return self.next_obs(obs, out)


def dynamics_nll(
    mean, logvar, target, max_logvar, min_logvar, reduce="sum", bound_weight=LOGVAR_BOUND_WEIGHT
):
    """MBPO's training loss: per member, the Gaussian NLL up to constants
    mean((mu - z)^2 / var + log var) over rows and dims; averaged over the members given
    (reduce="mean": the authors' release, in pretraining over all 7 and in the adversarial update
    over the 5 elites it keeps) or summed; plus bound_weight (sum max_logvar - sum min_logvar) so
    the learned soft bounds do not drift apart. The weight decay is DynamicsEnsemble.decay_loss."""
    per_member = ((mean - target).pow(2) * torch.exp(-logvar) + logvar).mean((-2, -1))
    members = per_member.sum() if reduce == "sum" else per_member.mean()
    return members + bound_weight * (max_logvar.sum() - min_logvar.sum())


def elite_log_likelihood(mean, logvar, target, elites):
    """log M(s'|s,a) of the uniform mixture of the elites, per row: logsumexp over members of
    the full Gaussian log-density, minus log K. (A float32 mean of exps underflows to log 0 once
    the member densities drop below e^-100, which an 11- to 17-dim Gaussian reaches easily.)"""
    mean, logvar = mean[elites], logvar[elites]
    log_density = -0.5 * (
        (target - mean).pow(2) * torch.exp(-logvar) + logvar + math.log(2 * math.pi)
    ).sum(-1)
    return torch.logsumexp(log_density, 0) - math.log(elites.numel())


def batches_of_shuffles(rows, members, batch_size):
    """Endless minibatches of `rows` indices, [members, <= batch_size]: every member walks through
    its own shuffle of the rows (independent orders), and a fresh shuffle
    starts when one is used up."""
    while True:
        order = rows[torch.argsort(torch.rand(members, rows.numel(), device=rows.device), 1)]
        for s in range(0, rows.numel(), batch_size):
            yield order[:, s : s + batch_size]


@torch.no_grad()
def _holdout_mse(model, obs, act, target, chunk=10_000):
    sq = torch.zeros(model.layers[0].weight.shape[0], device=obs.device)
    for s in range(0, obs.shape[0], chunk):
        mean, _ = model(obs[s : s + chunk], act[s : s + chunk])
        sq += (mean - target[s : s + chunk]).pow(2).mean(-1).sum(-1)
    return sq / obs.shape[0]


def train_dynamics(
    model,
    obs,
    act,
    next_obs,
    batch_size=256,
    lr=1e-3,
    holdout_ratio=0.2,
    max_holdout=1000,
    patience=5,
    min_improvement=0.01,
    max_epochs=None,
    disable_progress=False,
    time_budget=None,
    final_lr=None,
    epoch_steps=None,
):
    """Supervised pretraining (MBPO): a held-out split (20%, at most 1000 rows) is scored
    by each member's mean-squared error after every epoch; training stops once `patience`
    epochs in a row bring no member a relative improvement above `min_improvement`, after
    `max_epochs`, or once `time_budget` seconds have passed. An epoch is `epoch_steps` gradient
    steps (each member walking through its own shuffles of the training rows, reshuffled when
    used up), so the cost does not grow with the data; None makes it one pass over the rows
    (MBPO's epoch). Each member keeps its best parameters; the `elites` best members are
    selected. Inputs are normalised observations on the model's device. Returns a dict of
    diagnostics, with the held-out error of the elites after every epoch (`history`: epoch,
    seconds, mean elite MSE). With `final_lr` and `max_epochs`, the learning rate is
    cosine-annealed from `lr` to `final_lr` over the epochs (per epoch)."""
    n = obs.shape[0]
    n_hold = min(int(n * holdout_ratio), max_holdout)
    if n - n_hold < batch_size:
        raise UserError(
            f"only {n} transitions for the dynamics model; need more than {batch_size + n_hold}"
        )
    perm = torch.randperm(n, device=obs.device)
    hold, train = perm[:n_hold], perm[n_hold:]
    delta = next_obs - obs
    model.delta_mean.copy_(delta[train].mean(0))
    model.delta_std.copy_(delta[train].std(0).clamp_min(1e-6))
    target = model.target(obs, next_obs)
    members = model.layers[0].weight.shape[0]
    opt = torch.optim.Adam(model.parameters(), lr=lr, **adam_kwargs(obs.device))
    per_member = [p for layer in model.layers for p in (layer.weight, layer.bias)]
    best_mse = _holdout_mse(model, obs[hold], act[hold], target[hold])
    best_params = [p.detach().clone() for p in per_member]
    bar = progress(max_epochs, 0, "dynamics pretraining (epochs)", disable_progress)
    epoch, stale, history, start = 0, 0, [], time.perf_counter()
    elites = model.elites.numel()
    passes = batches_of_shuffles(train, members, batch_size)
    steps = epoch_steps or -(-train.numel() // batch_size)
    while max_epochs is None or epoch < max_epochs:
        if final_lr is not None and max_epochs is not None:
            for group in opt.param_groups:
                group["lr"] = final_lr + 0.5 * (lr - final_lr) * (
                    1 + math.cos(math.pi * epoch / max_epochs)
                )
        for _ in range(steps):
            idx = next(passes)
            mean, logvar = model(obs[idx], act[idx])
            # the release's per-member mean: with Adam the NLL's scale cancels, but not its ratio
            # to the decay term (a sum over members would weaken the decay 7-fold)
            loss = dynamics_nll(
                mean, logvar, target[idx], model.max_logvar, model.min_logvar, "mean"
            )
            loss = loss + model.decay_loss()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        epoch += 1
        mse = _holdout_mse(model, obs[hold], act[hold], target[hold])
        improved = (best_mse - mse) / best_mse > min_improvement
        with torch.no_grad():
            for p, best in zip(per_member, best_params):
                best[improved] = p[improved]
        best_mse = torch.where(improved, mse, best_mse)
        stale = 0 if bool(improved.any()) else stale + 1
        seconds, elite_mse = (
            time.perf_counter() - start,
            best_mse.sort().values[:elites].mean().item(),
        )
        history.append((epoch, round(seconds, 2), elite_mse))
        bar.set_postfix(elite_holdout_mse=f"{elite_mse:.4f}", stale=stale, refresh=False)
        bar.update(1)
        if stale >= patience or (time_budget is not None and seconds >= time_budget):
            break
    bar.close()
    with torch.no_grad():
        for p, best in zip(per_member, best_params):
            p.copy_(best)
    model.elites.copy_(torch.argsort(best_mse)[: model.elites.numel()])
    return {
        "epochs": epoch,
        "holdout_mse": best_mse.tolist(),
        "elites": model.elites.tolist(),
        "train_loss": loss.item(),
        "seconds": round(time.perf_counter() - start, 2),
        "history": history,
    }


def termination_fn(env, obs_mean, obs_std):
    """The real env's termination rule on normalised observations (gymnasium v5, where
    obs[0] is the torso height and obs[1] its angle), or None for halfcheetah (never ends).
    Only used with --use-terminals: by default model rollouts ignore terminal flags."""
    mean, std = torch.as_tensor(obs_mean), torch.as_tensor(obs_std)

    def raw(obs):
        return obs * std.to(obs.device) + mean.to(obs.device)

    if env == "hopper":

        def done(obs):
            o = raw(obs)
            healthy = (o[:, 0] > 0.7) & (o[:, 1].abs() < 0.2) & (o[:, 1:].abs() < 100).all(-1)
            return ~healthy

        return done
    if env == "walker2d":

        def done(obs):
            o = raw(obs)
            return ~((o[:, 0] > 0.8) & (o[:, 0] < 2.0) & (o[:, 1].abs() < 1.0))

        return done
    return None


@torch.no_grad()
def model_rollout(
    model, policy, start_states, batch_size, horizon, obs_limit=30.0, terminal_fn=None
):
    """Batched branched rollouts of `policy` in the model (MBPO; paper Appendix C, RMIRL).

    A trajectory stops when any coordinate of its next (normalised) observation exceeds
    `obs_limit` in absolute value; that last step is not stored, its state being a model
    artefact. With `terminal_fn` it also stops (step stored, flagged) where the real env
    would terminate. A stopped row restarts from `start_states(n)` at once, so every model
    step runs a full batch. Returns the stored transitions and the mean trajectory length."""
    obs = start_states(batch_size)
    parts = {"observations": [], "actions": [], "next_observations": [], "terminals": []}
    trajectories = torch.tensor(float(batch_size), device=obs.device)
    for t in range(horizon):
        act = policy(obs)
        nxt = model.sample_next(obs, act)
        inside = (nxt.abs() <= obs_limit).all(-1)
        done = terminal_fn(nxt) & inside if terminal_fn is not None else torch.zeros_like(inside)
        for k, v in zip(parts, (obs, act, nxt, done.float())):
            parts[k].append(v[inside])
        stop = ~inside | done
        if t + 1 < horizon:
            obs = torch.where(stop[:, None], start_states(batch_size), nxt)
            trajectories += stop.sum()
    out = {k: torch.cat(v) for k, v in parts.items()}
    out["mean_length"] = out["observations"].shape[0] / trajectories
    return out


class TransitionBuffer:
    """Ring buffer of model transitions on the device (MBPO's model pool): holding
    `capacity` rows keeps the rollouts of the last few epochs."""

    def __init__(self, capacity, obs_dim, act_dim, device):
        self.capacity, self.size, self.ptr = capacity, 0, 0
        self.data = {
            "observations": torch.zeros(capacity, obs_dim, device=device),
            "actions": torch.zeros(capacity, act_dim, device=device),
            "next_observations": torch.zeros(capacity, obs_dim, device=device),
            "terminals": torch.zeros(capacity, device=device),
        }

    def add(self, batch):
        n = min(batch["observations"].shape[0], self.capacity)
        idx = (self.ptr + torch.arange(n, device=self.data["observations"].device)) % self.capacity
        for k, v in self.data.items():
            v[idx] = batch[k][-n:]
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size, generator=None):
        idx = torch.randint(
            0,
            self.size,
            (batch_size,),
            device=self.data["observations"].device,
            generator=generator,
        )
        return {k: v[idx] for k, v in self.data.items()}

    def state_dict(self):
        return {
            "size": self.size,
            "ptr": self.ptr,
            **{k: v[: self.size].clone() for k, v in self.data.items()},
        }

    def load_state_dict(self, state):
        self.size, self.ptr = state["size"], state["ptr"]
        for k, v in self.data.items():
            v[: self.size] = state[k].to(v.device)


def dynamics_fingerprint(config, obs, act, next_obs):
    """Short hash of the model configuration and of the exact training data (rows and
    their normalisation), so a cached model is never reused for other data."""
    h = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode())
    for t in (obs, act, next_obs):
        h.update(t.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def _exclusive(path):
    """An exclusive lock on `path`.lock: two runs that need the same model take turns, so the
    second loads what the first trained instead of training it again."""
    return file_lock(path, f"waiting for another run that is pretraining {path}")


def pretrained_dynamics(path, model, obs, act, next_obs, config, train_kwargs, fingerprint=None):
    """Load the dynamics model from `path` when it holds one trained on this exact data
    and configuration; otherwise pretrain it (train_dynamics) and save it there atomically.
    Runs that share `path` take turns (a file lock), so a model is pretrained once."""
    fingerprint = fingerprint or dynamics_fingerprint(config, obs, act, next_obs)
    with _exclusive(path):
        return _load_or_pretrain(path, model, obs, act, next_obs, config, train_kwargs, fingerprint)


def _load_or_pretrain(path, model, obs, act, next_obs, config, train_kwargs, fingerprint):
    if os.path.isfile(path):
        try:
            saved = torch.load(path, map_location=obs.device, weights_only=True)
        except Exception as e:
            raise UserError(
                f"--dynamics-path {path}: cannot read dynamics model ({str(e).splitlines()[0]}); "
                "delete it to retrain"
            )
        if saved.get("fingerprint") != fingerprint:
            raise UserError(
                f"{path} holds a dynamics model trained on other data or settings "
                f"({saved.get('config')}); delete it or give another --dynamics-path"
            )
        model.load_state_dict(saved["state_dict"])
        return {"loaded": path, **saved["info"]}
    info = train_dynamics(model, obs, act, next_obs, **train_kwargs)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    save_checkpoint(
        path,
        {
            "format": DYNAMICS_FORMAT,
            "fingerprint": fingerprint,
            "config": config,
            "state_dict": model.state_dict(),
            "info": info,
        },
    )
    return {"saved": path, **info}


def is_release_model(saved):
    """Whether a loaded file is the authors' release's pretrained ensemble: the model.p its
    scripts/dynamics/train_ensemble.py saves (weights, input scaler, reward head, and the
    observation statistics it normalised with)."""
    return isinstance(saved, dict) and {"dynamics", "obs_mean", "obs_std"} <= saved.keys()


@torch.no_grad()
def load_release_dynamics(model, saved, obs_mean, obs_std):
    """Load the release's pretrained ensemble into `model`, re-expressed in this run's normalised
    space, so that it predicts the same next-observation distribution (bench/release_train.py's
    arm B of issue 46 starts from it). The release normalises observations with its own
    statistics (m_r, s_r), scales the network's inputs with a fitted input scaler, and predicts the
    change of its normalised observation (plus a reward, dropped as its i-RMIRL and RMIRL drop it).
    Ours x = (o - m) / s maps to its x_r = x s / s_r + (m - m_r) / s_r: both affine maps fold into
    the first layer. Its change d_r is ours times s / s_r, so delta_std = s_r / s and
    delta_mean = 0 make our z exactly its prediction, mean and log-variance alike. The members
    whose selection weight is positive are the elites. Returns the elites."""
    state = saved["dynamics"]
    m_r, s_r = saved["obs_mean"].double(), saved["obs_std"].double()
    m, s = torch.as_tensor(obs_mean).double(), torch.as_tensor(obs_std).double()
    obs_dim = m.numel()
    linear = sorted({int(k.split(".")[2]) for k in state if k.startswith("mlp.layers.")})
    if len(linear) != len(model.layers):
        raise UserError(
            f"the release's model has {len(linear)} layers, this one {len(model.layers)}; "
            "give --dynamics-path a model.p of the release's ensemble"
        )
    weights = [state[f"mlp.layers.{i}.weight"].double() for i in linear]
    biases = [state[f"mlp.layers.{i}.bias"].double() for i in linear]
    if weights[0].shape[:2] != model.layers[0].weight.shape[:2]:
        raise UserError(
            f"the release's model is for other dimensions or members "
            f"({tuple(weights[0].shape)}); give --dynamics-path a model.p of this env"
        )
    act_dim = weights[0].shape[1] - obs_dim
    scale_in = torch.cat([s / s_r, torch.ones(act_dim, dtype=s.dtype)])
    shift_in = torch.cat([(m - m_r) / s_r, torch.zeros(act_dim, dtype=s.dtype)])
    mu_in = state["input_scaler.mean"].double()
    sd_in = state["input_scaler.variance"].double().sqrt()
    # the release's first layer sees u = (x_r - mu_in) / sd_in = x a + c, with x our input
    a, c = scale_in / sd_in, (shift_in - mu_in) / sd_in
    weights[0], biases[0] = a[None, :, None] * weights[0], biases[0] + c @ weights[0]
    # its head: [mean of obs_dim + 1, log-variance of obs_dim + 1]; the reward's column goes
    out = weights[-1].shape[-1] // 2
    keep = torch.cat([torch.arange(obs_dim), out + torch.arange(obs_dim)])
    weights[-1], biases[-1] = weights[-1][..., keep], biases[-1][..., keep]
    for layer, w, b in zip(model.layers, weights, biases):
        layer.weight.copy_(w)
        layer.bias.copy_(b.unsqueeze(1))
    model.min_logvar.copy_(state["min_lv"][:obs_dim])
    model.max_logvar.copy_(state["max_lv"][:obs_dim])
    model.delta_mean.zero_()
    model.delta_std.copy_(s_r / s)
    elites = torch.where(state["topk_dist"] > 0)[0]
    if elites.numel() != model.elites.numel():
        raise UserError(
            f"the release's model keeps {elites.numel()} elites, --num-elites is "
            f"{model.elites.numel()}"
        )
    model.elites.copy_(elites)
    return elites.tolist()


def add_dynamics_args(parser):
    """Flags of the dynamics ensemble shared by irmirl.py and rmirl.py: one vocabulary, one set
    of defaults, and so one pretraining cache key, so that both scripts load the same model;
    and their checks (the cache folder before a run, --num-elites against --num-members)."""
    g = parser.add_argument_group(
        "dynamics ensemble: pretraining (Appendix C; shared with rmirl.py/irmirl.py)"
    )
    # fmt: off
    g.add_argument("--num-members", type=POSITIVE_INT, default=7, help="ensemble members")
    g.add_argument("--num-elites", type=POSITIVE_INT, default=5,
                   help="members kept by held-out error")
    g.add_argument("--dynamics-path", default=None,
                   help="load the pretrained ensemble from this file, "
                   "or pretrain and save it there")
    g.add_argument("--dynamics-pretrain-lr", type=POSITIVE_FLOAT, default=6e-3,
                   help="Adam learning rate of supervised pretraining "
                   "(docs/irmirl.md: measured choice)")
    g.add_argument("--dynamics-final-lr", type=POSITIVE_FLOAT, default=None,
                   help="cosine-anneal the pretraining learning rate to this over "
                   "--dynamics-max-epochs (default: constant; measured worse at 60 "
                   "epochs, docs/irmirl.md)")
    g.add_argument("--dynamics-batch-size", type=POSITIVE_INT, default=256,
                   help="pretraining minibatch per member")
    g.add_argument("--dynamics-patience", type=POSITIVE_INT, default=5,
                   help="stop pretraining after N epochs without a >1%% held-out gain")
    # a budget of gradient steps, not of passes: the same cost for 100k rows or 2M (docs/irmirl.md)
    g.add_argument("--dynamics-epoch-steps", type=NON_NEGATIVE_INT, default=1000,
                   help="gradient steps per pretraining epoch, between held-out checks (0 = one "
                   "pass over the rows, MBPO's epoch)")
    g.add_argument("--dynamics-max-epochs", type=POSITIVE_INT, default=20,
                   help="cap on pretraining epochs, the length of the annealing "
                   "(release: 500 passes)")
    g.add_argument("--dynamics-time-budget", type=POSITIVE_FLOAT, default=None,
                   help="stop pretraining after this many seconds, keeping the best members so far")
    g.add_argument("--no-dynamics-expert-data", dest="dynamics_expert_data", action="store_false",
                   help="train the model on suboptimal data only (Appendix C adds the "
                   "expert trajectories)")
    g.add_argument("--max-suboptimal", type=POSITIVE_INT, default=1_000_000,
                   help="at most this many suboptimal transitions (random subset)")
    # fmt: on
    parser.run_checks.append(check_dynamics_cache)
    parser.checks.append(check_dynamics_args)
    return g


def load_irl_data(args, device):
    """The data of a model-based IRL run, on `device`: --num-expert-trajs random full expert
    trajectories D^E (+ held-out ones), the suboptimal data D^S (at most --max-suboptimal rows,
    a random subset), both normalised with the statistics of D^E and D^S combined, and D^ES,
    the rows the dynamics model is fitted to. irmirl.py and rmirl.py load here, so that they
    fit, and share, one dynamics model."""
    expert_all = load_dataset(
        args.env, args.expert_dataset, args.data_dir, progress=not args.no_progress
    )
    expert, heldout = sample_expert_trajectories(
        expert_all,
        args.num_expert_trajs,
        args.seed,
        source=args.expert_dataset,
        allow_terminated=args.allow_terminated_demos,
    )
    subopt = load_dataset(args.env, args.dataset, args.data_dir, progress=not args.no_progress)
    record_data(args, expert=expert_all, suboptimal=subopt)
    if len(subopt["observations"]) > args.max_suboptimal:
        rng = np.random.default_rng(args.seed)
        subopt = select(
            subopt, np.sort(rng.choice(len(subopt["observations"]), args.max_suboptimal, False))
        )
    obs_mean, obs_std = obs_stats(expert, subopt)
    data = SimpleNamespace(obs_mean=obs_mean, obs_std=obs_std)
    data.expert = to_tensors(expert, device, obs_mean, obs_std)
    data.subopt = to_tensors(subopt, device, obs_mean, obs_std)
    data.heldout = (
        to_tensors(heldout, device, obs_mean, obs_std) if len(heldout["observations"]) else None
    )
    # D^ES (Appendix C adds the expert trajectories to the model's data)
    sources = (data.expert, data.subopt) if args.dynamics_expert_data else (data.subopt,)
    data.model_data = {
        k: torch.cat([s[k] for s in sources])
        for k in ("observations", "actions", "next_observations")
    }
    return data


def check_dynamics_cache(parser, args):
    """A run check (add_dynamics_args): the pretrained dynamics model is loaded or saved at
    --dynamics-path, or in the data dir: that folder must be writable (a lock file is taken there
    even to load), or pretraining is lost. A --benchmark writes nothing; a --resume loads its
    model from the checkpoint."""
    if args.benchmark or args.resume:
        return
    if args.dynamics_path and os.path.isdir(args.dynamics_path):
        raise UserError(
            f"--dynamics-path {args.dynamics_path} is a folder; give a file name "
            "(say model.pt) in it"
        )
    if args.dynamics_path:
        problem = folder_problem(os.path.dirname(os.path.abspath(args.dynamics_path)))
        where = f"--dynamics-path {args.dynamics_path}"
    else:
        problem = folder_problem(os.path.join(data_dir(args.data_dir), "dynamics"))
        where = f"the dynamics model cache in --data-dir {data_dir(args.data_dir)}"
    if problem:
        raise UserError(f"{where}: {problem}; give a writable --dynamics-path (or --data-dir)")


def check_dynamics_args(parser, args):
    if args.num_elites > args.num_members:
        parser.error(
            f"--num-elites must be at most --num-members ({args.num_members}), "
            f"got {args.num_elites}"
        )


def dynamics_config(args):
    """The settings a pretrained model depends on beside its training rows: pretrain_dynamics's
    cache key hashes it with the rows themselves; sweep.py adds DYNAMICS_SOURCE_FLAGS to name the
    model two runs share (and wait for) without loading the data."""
    return {
        "format": DYNAMICS_FORMAT,
        "env": args.env, "dataset": args.dataset, "expert_dataset": args.expert_dataset,
        "seed": args.seed,
        "num_expert_trajs": args.num_expert_trajs,
        "members": args.num_members, "elites": args.num_elites,
        "lr": args.dynamics_pretrain_lr, "batch_size": args.dynamics_batch_size,
        "patience": args.dynamics_patience, "max_epochs": args.dynamics_max_epochs,
        "final_lr": args.dynamics_final_lr, "time_budget": args.dynamics_time_budget,
        "epoch_steps": args.dynamics_epoch_steps,
    }  # fmt: skip


# the other flags that decide which model file a run loads or writes: those that choose its training
# rows (load_irl_data) beside dynamics_config's, then where the file is
DYNAMICS_SOURCE_FLAGS = (
    "allow_terminated_demos", "dynamics_expert_data", "max_suboptimal", "data_dir", "dynamics_path",
)  # fmt: skip


def pretraining_seed(seed):
    """The torch seed of a run's dynamics pretraining: its own stream, apart from the one the
    script seeds with --seed (its networks' initial weights)."""
    return int(np.random.SeedSequence([seed, 0xD1A]).generate_state(1)[0])


def release_model(path, device):
    """The release's model.p at --dynamics-path, loaded, or None for anything else."""
    if not os.path.isfile(path):
        return None
    try:
        saved = torch.load(path, map_location=device, weights_only=True)
    except Exception:
        return None  # _load_or_pretrain names the problem
    return saved if is_release_model(saved) else None


def release_model_info(model, saved, path, obs_stats_of_run):
    """Load the release's model (load_release_dynamics) and its pretraining's diagnostics: the
    pretraining.json bench/release_train.py writes beside it (held-out error in the release's
    units), else NaN errors."""
    if obs_stats_of_run is None:
        raise UserError(f"{path} is the release's model; this script cannot read it")
    elites = load_release_dynamics(model, saved, *obs_stats_of_run)
    members = model.layers[0].weight.shape[0]
    info = {"epochs": 0, "holdout_mse": [float("nan")] * members}
    beside = os.path.join(os.path.dirname(os.path.abspath(path)), "pretraining.json")
    if os.path.isfile(beside):
        with open(beside) as f:
            info |= {k: v for k, v in json.load(f).items() if k in ("epochs", "holdout_mse")}
    return info | {"loaded": path, "elites": elites, "release": True}


def pretrain_dynamics(args, model, data, device, obs_stats_of_run=None):
    """Supervised MBPO pretraining of `model` on D^ES (`data`: normalised observations,
    actions, next observations), cached per (env, dataset, seed, exact data, settings) under
    the data dir or at --dynamics-path: a second run with the same data and flags, of
    irmirl.py or rmirl.py, loads the model at once. A --dynamics-path that holds the authors'
    release's model.p is loaded as that (load_release_dynamics), re-expressed in the run's
    normalised space `obs_stats_of_run` (mean, std). Returns the training diagnostics."""
    # the key: the settings, the fingerprints of the dataset files (load_irl_data's record_data)
    # and the exact rows the model is fitted to
    config = dynamics_config(args) | {"data_sha256": getattr(args, "data_sha256", None)}
    obs, act, next_obs = data["observations"], data["actions"], data["next_observations"]
    fingerprint = dynamics_fingerprint(config, obs, act, next_obs)
    name = f"{args.env}-{dataset_tag(args.dataset)}-s{args.seed}-{fingerprint}.pt"
    path = args.dynamics_path or os.path.join(data_dir(args.data_dir), "dynamics", name)
    train_kwargs = {
        "batch_size": args.dynamics_batch_size, "lr": args.dynamics_pretrain_lr,
        "patience": args.dynamics_patience, "max_epochs": args.dynamics_max_epochs,
        "disable_progress": args.no_progress,
        "final_lr": args.dynamics_final_lr, "time_budget": args.dynamics_time_budget,
        "epoch_steps": args.dynamics_epoch_steps or None,
    }  # fmt: skip
    # a forked RNG: training draws the same random numbers whether the model was
    # pretrained now or loaded. Inside it, the model's initial weights and every draw of its
    # pretraining come from the seed alone, not from the RNG state the script left: the cache
    # key names data, seed and flags, and irmirl.py and rmirl.py build different networks
    # before this (measured: the same key gave different elites, whichever script ran first)
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(pretraining_seed(args.seed))
        model.reset_parameters()
        release = release_model(path, device)
        if release is not None:
            info = release_model_info(model, release, path, obs_stats_of_run)
        else:
            info = pretrained_dynamics(
                path, model, obs, act, next_obs, config, train_kwargs, fingerprint
            )
    how = (
        f"loaded {info['loaded']}" if "loaded" in info else f"pretrained, saved to {info['saved']}"
    )
    print(f"dynamics: {how} (elites {info['elites']}, {info['epochs']} epochs)")
    return info
