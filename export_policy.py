"""Export a trained Go2 policy for deployment: TorchScript, ONNX and a JSON of the constants.

    python export_policy.py runs/<run_dir>                 # -> runs/<run_dir>/export/
    python export_policy.py runs/<run_dir>/checkpoints/best.pt --out deploy/

The exported network maps the raw 48-dim observation to the action (the observation normaliser
is inside). ``policy.json`` holds what a robot-side controller needs: the observation layout and
scales, joint order, default joint positions, PD gains, action scale, torque limits and the
control period, all read from ``envs/go2.py`` (the task's one definition). ``ppo_pegrad_go2.py
--export`` calls :func:`export_policy` at the end of training.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys

import numpy as np
import torch

from envs import go2


class DeployPolicy(torch.nn.Module):
    """Deterministic deployable policy: ``net(clip((obs - mean) / std, +-clip))`` on the raw observation."""

    def __init__(self, net: torch.nn.Module, mean=None, std=None, clip: float = 1e30):
        super().__init__()
        self.net = net
        d = net[0].in_features
        self.register_buffer("obs_mean", torch.zeros(d) if mean is None else mean.float().clone())
        self.register_buffer("obs_std", torch.ones(d) if std is None else std.float().clone())
        self.clip = float(clip)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(((obs - self.obs_mean) / self.obs_std).clamp(-self.clip, self.clip))


def numpy_policy(module: torch.nn.Module, obs_dim: int, device="cpu"):
    """``policy(obs ndarray (N, obs_dim)) -> action ndarray``; ``policy.module`` is ``module``."""
    module = module.to(device).eval()

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=device).reshape(-1, obs_dim)
        return module(x).cpu().numpy()

    policy.module = module
    return policy


def _policy_module(ckpt: dict):
    """The deterministic policy of a checkpoint as an ``nn.Module`` (its script's ``load_policy``)."""
    return importlib.import_module(ckpt["script"]).load_policy(ckpt).module.cpu().eval()


def deployment_spec(model_options: dict | None = None) -> dict:
    """The Go2 task's deployment constants, from envs/go2.py; ``model_options`` (a checkpoint's
    ``env_options["model_options"]``) may change ``kp`` (a run with ``--kp``)."""
    def arr(x):
        return np.asarray(x, dtype=np.float64).tolist()
    kp = go2.pd_kp((model_options or {}).get("kp"))

    return {
        "obs_dim": go2.OBS_DIM, "act_dim": go2.ACT_DIM,
        "obs_layout": [{"name": n, "slice": [sl.start, sl.stop], "scale": arr(go2.OBS_SCALES[k])}
                       for n, sl, k in go2.OBS_LAYOUT],
        "obs_scales": {k: arr(v) for k, v in go2.OBS_SCALES.items()},
        "joint_order": list(go2.JOINT_NAMES),
        "default_dof_pos": arr(go2.DEFAULT_DOF_POS), "kp": float(kp), "kd": float(go2.KD),
        "action_scale": float(go2.ACTION_SCALE), "action_clip": float(go2.ACTION_CLIP),
        "torque_limits": arr(go2.TORQUE_LIMITS), "dt": float(go2.DT),
        "control": "q_target = default_dof_pos + action_scale * clip(action, +-action_clip); "
                   "tau = clip(kp (q_target - q) - kd qd, +-torque_limits)",
    }


def export_policy(ckpt: dict, out_dir: str) -> dict:
    """Write ``policy.pt`` (TorchScript), ``policy.onnx`` and ``policy.json`` to ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    pol = _policy_module(ckpt)
    example = torch.zeros(1, ckpt["obs_dim"])
    torch.jit.save(torch.jit.trace(pol, example), os.path.join(out_dir, "policy.pt"))
    torch.onnx.export(pol, (example,), os.path.join(out_dir, "policy.onnx"), input_names=["obs"],
                      output_names=["action"], dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}},
                      dynamo=False)
    meta = {"script": ckpt["script"], "env_id": ckpt["env_id"], "global_step": int(ckpt["global_step"]),
            "method": ckpt["args"].get("method"),
            **deployment_spec((ckpt.get("env_options") or {}).get("model_options")), "normaliser_included": True,
            "files": {"torchscript": "policy.pt", "onnx": "policy.onnx"}}  # relative to the export dir
    with open(os.path.join(out_dir, "policy.json"), "w") as f:
        json.dump(meta, f, indent=2)
    return meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="a run directory (its checkpoints/last.pt) or a checkpoint file")
    ap.add_argument("--out", default=None, help="export directory (default RUN_DIR/export)")
    a = ap.parse_args(argv)
    path = os.path.join(a.checkpoint, "checkpoints", "last.pt") if os.path.isdir(a.checkpoint) else a.checkpoint
    if not os.path.isfile(path):
        print(f"export_policy.py: no checkpoint at {path}", file=sys.stderr)
        return 1
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not str(ckpt.get("env_id", "")).startswith("go2-"):
        print(f"export_policy.py: {path} is a {ckpt.get('env_id')!r} checkpoint; the export is for go2-* policies",
              file=sys.stderr)
        return 1
    run_dir = os.path.dirname(os.path.dirname(os.path.abspath(path)))
    out = a.out or os.path.join(run_dir, "export")
    meta = export_policy(ckpt, out)
    print(f"exported to {out}: {', '.join(meta['files'].values())}, policy.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
