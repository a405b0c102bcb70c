"""Evaluate a checkpoint of any PEGrad training script: N deterministic episodes.

    python scripts/evaluate.py runs/sweep/dog-run/pegrad/seed1            # best.pt, else last.pt
    python scripts/evaluate.py path/to/last.pt --episodes 50 --out results/dog-run-pegrad
    python scripts/evaluate.py RUN_DIR --video dog-run.mp4                 # + an MP4 of episode 1

The checkpoint (a ``torch.save``d dict) names its script (``ckpt["script"]``, imported from the
repository root), whose ``load_policy(ckpt)`` gives the deterministic policy; the env is
``envs.make_env(ckpt["env_id"], seed=SEED, energy=ckpt["args"]["energy"], **ckpt["env_options"])``.
The episodes follow each other in one env seeded once with ``--seed`` (so they start from
different states, reproducibly). A Go2 checkpoint is evaluated on the nominal robot without
observation noise (``envs.go2_protocols.EVAL_OPTIONS``, as the PPO script's own evaluations), and
its standing and walking protocols (``envs.go2_protocols``) run too (``--no-protocols``: not).

Per episode: ``return``, ``length``, ``energy_abs_torque_per_step`` (mean Σ|τ| per step, the
paper's energy), ``energy_mech_power_per_step`` (mean Σ|τ·ω|), and their episode totals
``energy_abs_torque_total``, ``energy_mech_power_total``. Written to ``OUT.csv`` (one row per
episode) and ``OUT.json`` (each metric's mean and 95 % bootstrap CI over the episodes, plus
what was evaluated); the summary is printed. ``OUT`` defaults to ``RUN_DIR/eval/<checkpoint>``.

``--protocol-gif PREFIX`` (Go2 checkpoints) renders one robot on the standing and on the walking
protocol (the same phases: burn-in, measured window, start-up, distance or time limit, slow-down)
to ``PREFIX_stand.gif`` and ``PREFIX_walk.gif`` (MuJoCo's offscreen renderer, the env's tracking
camera, every ``--gif-every``-th control step; the standing clip is cut at ``--gif-seconds``).

``--video`` renders the first episode(s) through the env's own ``render()`` (MuJoCo's offscreen
renderer, the env's camera; rendering reads the state and does not change the episodes), with
``MUJOCO_GL`` if set, else EGL, else OSMesa, whichever works (a one-line message where none
does), and writes the MP4 with the ffmpeg of the ``imageio-ffmpeg`` package (or an ``ffmpeg``
on PATH).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
if str(REPO) not in sys.path:
    sys.path.insert(1, str(REPO))
from stats import bootstrap_ci  # noqa: E402

COLUMNS = ("episode", "return", "length", "energy_abs_torque_per_step", "energy_mech_power_per_step",
           "energy_abs_torque_total", "energy_mech_power_total")
METRICS = COLUMNS[1:]
REQUIRED_KEYS = ("script", "args", "global_step", "env_id", "env_options")


class EvalError(Exception):
    """A one-line, user-facing error."""


# ----------------------------------------------------------------------------- checkpoint
def resolve_checkpoint(path: Path, which: str) -> Path:
    if path.is_dir():
        names = {"best": ("best.pt", "last.pt"), "last": ("last.pt",)}[which]
        for name in names:
            for cand in (path / "checkpoints" / name, path / name):
                if cand.is_file():
                    return cand
        raise EvalError(f"no checkpoint in {path} (looked for {', '.join('checkpoints/' + n for n in names)})")
    if not path.exists():
        raise EvalError(f"checkpoint {path} not found")
    return path


def load_checkpoint(path: Path) -> dict:
    import torch

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated file, not a torch file, pickle error, ...
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise EvalError(f"cannot read checkpoint {path} (corrupt or not a torch.save file): {msg}") from None
    if not isinstance(ckpt, dict):
        raise EvalError(f"checkpoint {path} holds a {type(ckpt).__name__}, not a dict")
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise EvalError(f"checkpoint {path} lacks {', '.join(missing)} (needs {', '.join(REQUIRED_KEYS)})")
    if not isinstance(ckpt["args"], dict) or not isinstance(ckpt["env_options"], dict):
        raise EvalError(f"checkpoint {path}: 'args' and 'env_options' must be dicts")
    return ckpt


def load_policy(ckpt: dict, device: str):
    name = ckpt["script"]
    try:
        module = importlib.import_module(name)
    except ImportError as e:
        raise EvalError(f"checkpoint's script {name!r} cannot be imported: {e}") from None
    if not hasattr(module, "load_policy"):
        raise EvalError(f"script {name!r} has no load_policy(ckpt, device)")
    return module.load_policy(ckpt, device=device)


# ----------------------------------------------------------------------------- video
_GL_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
r = mujoco.Renderer(m, 16, 16)
r.update_scene(mujoco.MjData(m))
assert r.render().shape == (16, 16, 3)
"""


def pick_gl_backend() -> str:
    """Set MUJOCO_GL to a backend that renders here (before mujoco is imported)."""
    if "mujoco" in sys.modules and "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    tried = []
    cands = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else ["egl", "osmesa"]
    for gl in cands:
        env = dict(os.environ, MUJOCO_GL=gl)
        if gl in ("egl", "osmesa"):
            env["PYOPENGL_PLATFORM"] = gl
        try:
            p = subprocess.run([sys.executable, "-c", _GL_PROBE], env=env, capture_output=True, text=True, timeout=60)
            ok, why = p.returncode == 0, (p.stderr.strip().splitlines() or ["failed"])[-1]
        except subprocess.TimeoutExpired:
            ok, why = False, "timed out"
        if ok:
            os.environ["MUJOCO_GL"] = gl
            if gl in ("egl", "osmesa"):
                os.environ["PYOPENGL_PLATFORM"] = gl
            return gl
        tried.append(f"{gl}: {why}")
    raise EvalError("--video needs an OpenGL backend for MuJoCo's offscreen renderer and none works here ("
                    + "; ".join(tried) + "); install EGL (libegl1) or OSMesa (libosmesa6), or drop --video")


def mujoco_handles(env):
    """(MjModel, MjData) of an env: dm_control physics, or model/data attributes."""
    import mujoco

    u = env.unwrapped
    phys = getattr(u, "physics", None)
    if phys is not None and hasattr(phys, "model") and hasattr(phys.model, "ptr"):
        return phys.model.ptr, phys.data.ptr
    for m_name, d_name in (("model", "data"), ("_model", "_data"), ("mj_model", "mj_data")):
        m, d = getattr(u, m_name, None), getattr(u, d_name, None)
        if isinstance(m, mujoco.MjModel) and isinstance(d, mujoco.MjData):
            return m, d
    raise EvalError(f"cannot find the MuJoCo model of {type(u).__name__} for --video")


class VideoWriter:
    def __init__(self, path: Path, width: int, height: int, fps: float):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            import imageio_ffmpeg

            self._gen = imageio_ffmpeg.write_frames(str(path), (width, height), fps=fps, macro_block_size=1,
                                                    quality=7, pix_fmt_out="yuv420p", output_params=["-an"])
            self._gen.send(None)
            self._proc = None
        except ImportError:
            ffmpeg = shutil.which("ffmpeg")
            if ffmpeg is None:
                raise EvalError("--video needs ffmpeg: pip install imageio-ffmpeg (in requirements.txt) "
                                "or put ffmpeg on PATH") from None
            self._gen = None
            self._proc = subprocess.Popen(
                [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}",
                 "-r", str(fps), "-i", "-", "-an", "-pix_fmt", "yuv420p", "-vcodec", "libx264", str(path)],
                stdin=subprocess.PIPE)

    def write(self, frame: np.ndarray):
        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        if self._gen is not None:
            self._gen.send(frame)
        else:
            self._proc.stdin.write(frame.tobytes())

    def close(self):
        if self._gen is not None:
            self._gen.close()
        else:
            self._proc.stdin.close()
            if self._proc.wait() != 0:
                raise EvalError(f"ffmpeg failed writing {self.path}")


class Recorder:
    """Frames of the env's own ``render()`` (built with ``render_mode="rgb_array"``: every PEGrad
    env renders with MuJoCo's offscreen renderer from its own camera), or, for an env without
    that option, of a ``mujoco.Renderer`` on the env's model (camera 0, else tracking body 1)."""

    def __init__(self, env, path: Path, width: int, height: int, own_render: bool):
        self.own = own_render
        if not own_render:
            import mujoco

            self.model, self.data = mujoco_handles(env)
            self.renderer = mujoco.Renderer(self.model, height, width)
            if self.model.ncam > 0:
                self.camera = 0
            else:
                cam = mujoco.MjvCamera()
                mujoco.mjv_defaultFreeCamera(self.model, cam)
                cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
                cam.trackbodyid = 1 if self.model.nbody > 1 else 0
                self.camera = cam
        self.env = env
        self.size = (height, width)
        u = env.unwrapped
        dt = getattr(u, "control_dt", None) or getattr(u, "dt", None)
        fps = (1.0 / float(dt)) if dt else float(getattr(u, "metadata", {}).get("render_fps", 50))
        self.writer = VideoWriter(path, width, height, fps)
        self.frames = 0
        self.fps = fps

    def capture(self):
        if self.own:
            frame = self.env.render()
        else:
            self.renderer.update_scene(self.data, camera=self.camera)
            frame = self.renderer.render()
        frame = np.asarray(frame)
        if frame.shape[:2] != self.size:
            raise EvalError(f"the env rendered {frame.shape[1]}x{frame.shape[0]} frames, not the asked "
                            f"{self.size[1]}x{self.size[0]}")
        self.writer.write(frame)
        self.frames += 1

    def close(self):
        self.writer.close()
        if not self.own:
            self.renderer.close()


# ----------------------------------------------------------------------------- evaluation
def run_episodes(policy, env, episodes: int, recorder=None, record_episodes: int = 0, max_steps: int | None = None,
                 progress=None) -> list[dict]:
    rows = []
    obs, _ = env.reset()
    for ep in range(episodes):
        ret, n, e_abs, e_mech = 0.0, 0, 0.0, 0.0
        rec = recorder is not None and ep < record_episodes
        if rec:
            recorder.capture()
        while True:
            act = np.asarray(policy(np.asarray(obs, dtype=np.float32)[None]))[0]
            obs, r, terminated, truncated, info = env.step(act)
            ret += float(r)
            n += 1
            e_abs += float(info["energy_abs_torque"])
            e_mech += float(info["energy_mech_power"])
            if rec:
                recorder.capture()
            if terminated or truncated or (max_steps is not None and n >= max_steps):
                break
        rows.append({"episode": ep, "return": ret, "length": n,
                     "energy_abs_torque_per_step": e_abs / n, "energy_mech_power_per_step": e_mech / n,
                     "energy_abs_torque_total": e_abs, "energy_mech_power_total": e_mech})
        if progress:
            progress(rows[-1])
        obs, _ = env.reset()
    return rows


def go2_protocols(policy, ckpt: dict, args) -> dict:
    """The standing, walking and return protocols of a Go2 checkpoint (envs.go2_protocols), with
    the protocol settings it was trained with and ``--episodes`` robots."""
    from envs.go2_protocols import ProtocolConfig, run_protocols

    cfg = ProtocolConfig.of(ckpt["args"], robots=args.episodes, energy=ckpt["args"].get("energy", "abs_torque"))
    cfg.model_options = ckpt.get("env_options", {}).get("model_options")  # the model the policy was trained in
    return run_protocols(policy, cfg, args.seed)


def go2_protocol_gifs(policy, ckpt: dict, prefix: Path, size, every: int, stand_seconds: float) -> dict:
    """One robot on the standing and the walking protocol (envs.go2_protocols' phases and settings,
    the nominal robot), rendered to PREFIX_stand.gif and PREFIX_walk.gif; returns {name: (path,
    frames, fell, distance)}."""
    import math

    from PIL import Image

    from envs import go2
    from envs.go2_protocols import EVAL_OPTIONS, ProtocolConfig

    cfg = ProtocolConfig.of(ckpt["args"], robots=1, energy=ckpt["args"].get("energy", "abs_torque"))
    opts = {"model_options": ckpt.get("env_options", {}).get("model_options"), **EVAL_OPTIONS}
    out = {}

    def clip(name, command, phases):
        env = go2.make("saw", seed=0, fixed_command=command, render_mode="rgb_array", render_size=tuple(size), **opts)
        obs, _ = env.reset()
        frames, fell, t, x0 = [Image.fromarray(env.render())], False, 0, float(env.sim.qpos[0, 0])
        for steps, cmd, stop in phases:
            if cmd is not None:
                env.set_command(cmd)
            for _ in range(steps):
                obs, _, term, trunc, _ = env.step(np.asarray(policy(np.asarray(obs, np.float32)[None]))[0])
                t += 1
                if t % every == 0:
                    frames.append(Image.fromarray(env.render()))
                if term or trunc:
                    fell = bool(term)
                    break
                if stop is not None and stop(env):
                    break
            if fell:
                break
        dist = float(env.sim.qpos[0, 0]) - x0
        env.close()
        path = Path(f"{prefix}_{name}.gif")
        path.parent.mkdir(parents=True, exist_ok=True)
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(round(1000 * go2.DT * every)), loop=0)
        out[name] = (str(path), len(frames), fell, dist)

    dt = go2.DT
    clip("stand", (0.0, 0.0, 0.0), [(int(round(cfg.stand_burnin_s / dt)), None, None),
                                     (int(round(min(cfg.stand_seconds, stand_seconds) / dt)), None, None)])
    start = {}

    def reached(env):
        start.setdefault("x", float(env.sim.qpos[0, 0]))
        return float(env.sim.qpos[0, 0]) - start["x"] >= cfg.walk_distance
    clip("walk", (cfg.walk_speed, 0.0, 0.0), [(int(round(cfg.walk_startup_s / dt)), None, None),
                                               (int(math.ceil(2 * cfg.walk_distance / cfg.walk_speed / dt)), None, reached),
                                               (int(round(cfg.walk_slowdown_s / dt)), (0.0, 0.0, 0.0), None)])
    return out


def summarize(rows: list[dict], n_boot: int) -> dict:
    out = {}
    for m in METRICS:
        mean, lo, hi = bootstrap_ci([r[m] for r in rows], n_boot=n_boot)
        out[m] = {"mean": mean, "ci95_low": lo, "ci95_high": hi, "std": float(np.std([r[m] for r in rows]))}
    return out


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 2)[2])
    ap.add_argument("checkpoint", type=Path, help="a checkpoint file, or a run dir (its checkpoints/best.pt, else last.pt)")
    ap.add_argument("--which", choices=("best", "last"), default="best", help="checkpoint of a run dir (default best)")
    ap.add_argument("--episodes", type=int, default=50, help="deterministic episodes (default 50, the paper's)")
    ap.add_argument("--seed", type=int, default=12345, help="seed of the evaluation env (default 12345)")
    ap.add_argument("--out", type=Path, default=None, help="output prefix: writes OUT.csv and OUT.json")
    ap.add_argument("--device", default="cpu", help="torch device of the policy (default cpu)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--max-steps", type=int, default=None, help="cut episodes at this many steps (default: the env's)")
    ap.add_argument("--video", type=Path, default=None, help="write an MP4 of the first episode(s) here")
    ap.add_argument("--video-episodes", type=int, default=1, help="episodes in the video (default 1)")
    ap.add_argument("--video-size", default="480x640", help="HEIGHTxWIDTH of the video (default 480x640)")
    ap.add_argument("--protocol-gif", type=Path, default=None,
                    help="Go2: render the standing and walking protocols to PREFIX_stand.gif and PREFIX_walk.gif")
    ap.add_argument("--gif-size", default="180x240", help="HEIGHTxWIDTH of the GIFs (default 180x240)")
    ap.add_argument("--gif-every", type=int, default=3, help="GIF frame every this many control steps (default 3)")
    ap.add_argument("--gif-seconds", type=float, default=6.0, help="standing GIF: seconds of the measured window (default 6)")
    ap.add_argument("--n-boot", type=int, default=10_000, help="bootstrap resamples (default 10000)")
    ap.add_argument("--quiet", action="store_true", help="no per-episode lines")
    ap.add_argument("--no-protocols", dest="protocols", action="store_false",
                    help="Go2 checkpoints: skip the standing/walking protocols (run by default)")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        ap.error("--max-steps must be >= 1")
    try:
        h, w = (int(v) for v in args.video_size.lower().split("x"))
        assert h > 0 and w > 0
        args.video_hw = (h, w)
    except (ValueError, AssertionError):
        ap.error(f"--video-size must be HEIGHTxWIDTH, e.g. 480x640 (got {args.video_size!r})")
    try:
        h, w = (int(v) for v in args.gif_size.lower().split("x"))
        assert h > 0 and w > 0
        args.gif_hw = (h, w)
    except (ValueError, AssertionError):
        ap.error(f"--gif-size must be HEIGHTxWIDTH, e.g. 180x240 (got {args.gif_size!r})")
    if args.gif_every < 1 or not args.gif_seconds > 0:
        ap.error("--gif-every must be >= 1 and --gif-seconds > 0")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        path = resolve_checkpoint(args.checkpoint, args.which)
        if args.video is not None or args.protocol_gif is not None:
            gl = pick_gl_backend()  # before anything imports mujoco
        import torch

        torch.set_num_threads(max(1, args.threads))
        ckpt = load_checkpoint(path)
        import envs

        energy = ckpt["args"].get("energy", "abs_torque")
        options = dict(ckpt["env_options"])
        go2 = str(ckpt["env_id"]).startswith("go2-")
        if go2:  # the nominal robot, no observation noise: the protocols' settings, not training's
            from envs.go2_protocols import EVAL_OPTIONS
            options.update(EVAL_OPTIONS)
        own_render = False
        env = None
        if args.video is not None:  # the env's own renderer, at the video's size
            try:
                env = envs.make_env(ckpt["env_id"], seed=args.seed, energy=energy, render_mode="rgb_array",
                                    render_size=args.video_hw, **options)
                own_render = True
            except (ValueError, TypeError):
                env = None
        if env is None:
            try:
                env = envs.make_env(ckpt["env_id"], seed=args.seed, energy=energy, **options)
            except (ValueError, TypeError) as e:
                raise EvalError(f"cannot build env {ckpt['env_id']!r} of the checkpoint: {e}") from None
        policy = load_policy(ckpt, args.device)

        recorder = None
        if args.video is not None:
            h, w = args.video_hw
            recorder = Recorder(env, args.video, w, h, own_render)

        def progress(row):
            if not args.quiet:
                print(f"episode {row['episode'] + 1:3d}/{args.episodes}: return {row['return']:10.3f}  length "
                      f"{row['length']:5d}  energy/step {row['energy_abs_torque_per_step']:9.4f}  "
                      f"mech power/step {row['energy_mech_power_per_step']:9.4f}", flush=True)

        t0 = time.perf_counter()
        with torch.no_grad():
            rows = run_episodes(policy, env, args.episodes, recorder, args.video_episodes if recorder else 0,
                                args.max_steps, progress)
            protocols = go2_protocols(policy, ckpt, args) if go2 and args.protocols else None
            if args.protocol_gif is not None:
                if not go2:
                    raise EvalError(f"--protocol-gif is for Go2 checkpoints; this one is {ckpt['env_id']!r}")
                gifs = go2_protocol_gifs(policy, ckpt, args.protocol_gif, args.gif_hw, args.gif_every, args.gif_seconds)
        wall = time.perf_counter() - t0
        if recorder is not None:
            recorder.close()
        env.close()
    except EvalError as e:
        print(f"evaluate.py: {e}", file=sys.stderr)
        return 1

    summary = summarize(rows, args.n_boot)
    out = args.out
    if out is None:
        run_dir = path.parent.parent if path.parent.name == "checkpoints" else path.parent
        out = run_dir / "eval" / path.stem
    out.parent.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = Path(f"{out}.csv"), Path(f"{out}.json")
    with open(csv_path, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=COLUMNS)
        wr.writeheader()
        for r in rows:
            wr.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    meta = {"checkpoint": str(path), "script": ckpt["script"], "env_id": ckpt["env_id"],
            "env_options": {k: (v if isinstance(v, (int, float, str, bool, type(None))) else repr(v))
                            for k, v in options.items()},
            "energy_mode": ckpt["args"].get("energy", "abs_torque"), "global_step": int(ckpt["global_step"]),
            "episodes": args.episodes, "seed": args.seed, "max_steps": args.max_steps, "confidence": 0.95,
            "n_boot": args.n_boot, "wall_s": round(wall, 3), "metrics": summary,
            "video": str(args.video) if args.video else None, "protocols": protocols,
            "protocol_gifs": ({k: {"path": v[0], "frames": v[1], "fell": v[2], "distance": v[3]} for k, v in gifs.items()}
                              if args.protocol_gif is not None else None)}
    json_path.write_text(json.dumps(meta, indent=2) + "\n")

    print(f"\n{ckpt['script']} on {ckpt['env_id']} at step {int(ckpt['global_step'])}: {args.episodes} deterministic "
          f"episodes (seed {args.seed}), mean [95% bootstrap CI]")
    for m in METRICS:
        s = summary[m]
        print(f"  {m:28s} {s['mean']:12.4f}  [{s['ci95_low']:.4f}, {s['ci95_high']:.4f}]")
    if protocols is not None:
        from envs.go2_protocols import format_protocols
        print(format_protocols(protocols))
    print(f"wrote {csv_path} and {json_path}" + (f" and {args.video} ({recorder.frames} frames, {gl})" if args.video else ""))
    if args.protocol_gif is not None:
        for k, (p, n, fell, dist) in gifs.items():
            print(f"wrote {p} ({n} frames, {gl}; {'fell' if fell else 'no fall'}, {dist:.2f} m in x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
