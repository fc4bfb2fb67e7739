"""The authors' release's pretrained dynamics model (the model.p of its train_ensemble.py) as
this project's: a dynamics file that irmirl.py or rmirl.py loads with --dynamics-path, so that
arm B of issue 46 starts from arm R's very model (tools/bench/release_train.py pretrains it).

    python tools/bench/release_model.py R/.../dynamics/model.p b-model.pt -- \
        irmirl.py --env walker2d --seed 2 <the run's other flags>
    python irmirl.py --env walker2d --seed 2 <the run's other flags> --dynamics-path b-model.pt

The file is made for the run whose flags follow `--`: its data are loaded as that run loads them
(common.load_irl_data), the release's model is re-expressed in that run's normalised space, and it
is saved under that run's cache key (common.dynamics_cache), so a run with other data or dynamics
flags refuses it, as it refuses any model fitted to other data. The held-out errors and epochs of
the release's pretraining come from the pretraining.json that release_train.py writes beside its
model.p (NaN without one).
"""

import argparse
import importlib
import json
import math
import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import common  # noqa: E402

SCRIPTS = ("irmirl", "rmirl")


def is_release_model(saved):
    """Whether a loaded file is the authors' release's pretrained ensemble: the model.p its
    scripts/dynamics/train_ensemble.py saves (weights, input scaler, reward head, and the
    observation statistics it normalised with)."""
    return isinstance(saved, dict) and {"dynamics", "obs_mean", "obs_std"} <= saved.keys()


@torch.no_grad()
def load_release_dynamics(model, saved, obs_mean, obs_std):
    """Load the release's pretrained ensemble into `model`, re-expressed in this run's normalised
    space, so that it predicts the same next-observation distribution (arm B of issue 46
    starts from it). The release normalises observations with its own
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
        raise common.UserError(
            f"the release's model has {len(linear)} layers, this one {len(model.layers)}; "
            "give a model.p of the release's ensemble"
        )
    weights = [state[f"mlp.layers.{i}.weight"].double() for i in linear]
    biases = [state[f"mlp.layers.{i}.bias"].double() for i in linear]
    if weights[0].shape[:2] != model.layers[0].weight.shape[:2]:
        raise common.UserError(
            f"the release's model is for other dimensions or members "
            f"({tuple(weights[0].shape)}); give a model.p of this env"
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
        raise common.UserError(
            f"the release's model keeps {elites.numel()} elites, --num-elites is "
            f"{model.elites.numel()}"
        )
    model.elites.copy_(elites)
    return elites.tolist()


def convert(release_path, out, script, argv):
    """Write `out`, the release's model at `release_path` for the run `script` `argv`; returns the
    run's dynamics diagnostics as the run will log them (its epochs, elites, held-out errors)."""
    args = importlib.import_module(script).build_parser().parse_flags(argv)
    args.dynamics_path = out
    device = common.get_device(args.device)
    run = common.load_irl_data(args, device)
    try:
        saved = torch.load(release_path, map_location=device, weights_only=True)
    except Exception as e:
        raise common.UserError(f"{release_path}: cannot read it ({str(e).splitlines()[0]})")
    if not is_release_model(saved):
        raise common.UserError(
            f"{release_path} is not the release's model.p (no dynamics, obs_mean, obs_std)"
        )
    obs_dim, act_dim = run.expert["observations"].shape[1], run.expert["actions"].shape[1]
    model = common.DynamicsEnsemble(obs_dim, act_dim, args.num_members, args.num_elites).to(device)
    elites = load_release_dynamics(model, saved, run.obs_mean, run.obs_std)
    info = {"epochs": 0, "holdout_mse": [math.nan] * args.num_members}
    beside = os.path.join(os.path.dirname(os.path.abspath(release_path)), "pretraining.json")
    if os.path.isfile(beside):
        with open(beside) as f:
            info |= {k: v for k, v in json.load(f).items() if k in ("epochs", "holdout_mse")}
    info |= {"elites": elites, "release": True, "converted_from": os.path.abspath(release_path)}
    path, config, fingerprint = common.dynamics_cache(args, run.model_data)
    common.save_dynamics(path, model, config, fingerprint, info)
    return info


def parse_args(argv=None):
    p = common.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("release_model", help="the release's model.p")
    p.add_argument("out", help="the file to write, for the run's --dynamics-path")
    p.add_argument("script", choices=[s + ".py" for s in SCRIPTS], help="the run's script")
    p.add_argument("flags", nargs=argparse.REMAINDER, help="the run's flags")
    args = p.parse_args(argv)
    if not os.path.isfile(args.release_model):
        p.error(f"{args.release_model}: no such file")
    return args


def main(args):
    info = convert(args.release_model, args.out, args.script[:-3], args.flags)
    print(f"wrote {args.out}: the release's elites {info['elites']}, {info['epochs']} epochs")


if __name__ == "__main__":
    common.run_cli(main, parse_args)
