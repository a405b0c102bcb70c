"""Run plumbing shared by the training scripts (what CleanRL keeps in ``cleanrl_utils``).

The algorithm stays in each script (``Args``, networks, buffer, projection, update steps, the
loop); this module owns what every run needs around it, written once:

* :func:`parse_cli` -- tyro parsing; a bad flag is one line naming the valid choices;
* :func:`resume_args` -- **the one resume rule**: a resumed run continues with its stored
  arguments and its stored budget; ``--total-timesteps`` extends the budget only when given;
  the flags that may change on resume are :data:`MAY_CHANGE_ON_RESUME`, nothing else may.
  Resuming with a larger budget drops the old ``DONE`` until the run reaches the new one;
* :func:`open_run` -- the run directory, the TensorBoard writer (on resume it purges what a
  killed session logged after its checkpoint), W&B, the start-up line;
* :func:`save_atomic`, :func:`load_checkpoint`, :func:`rng_state` / :func:`set_rng_state`,
  :func:`mark_done`;
* :func:`step_if_finite` -- a non-finite loss or gradient skips that optimiser step;
* :class:`Progress` -- a progress bar (step, SPS, ETA, latest return/energy) on a terminal,
  one line per ``print_every`` steps in a log file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import random
import re
import sys
import time

import numpy as np
import torch

#: flags a resumed run may change; every other flag keeps its stored value (an attempt to change
#: one is an error). ``total_timesteps`` only extends the budget when given.
MAY_CHANGE_ON_RESUME = (
    "total_timesteps", "eval_every", "eval_episodes", "log_every", "print_every", "checkpoint_every",
    "track", "wandb_project_name", "wandb_entity", "cuda", "num_threads", "env_threads", "export",
    "compile", "cudagraphs",  # SAC: how the update steps run, not what they compute
)
_NEVER_STORED = ("resume", "run_dir")



@dataclasses.dataclass
class RunArgs:
    """The flags every training script shares (its ``Args`` inherits them): how a run is named,
    seeded, placed, resumed and tracked. A script overrides ``exp_name``'s default."""

    exp_name: str = "run"
    """the name of this experiment (part of the run directory name)"""
    seed: int = 1
    """seed of the experiment (python, numpy, torch and the environments)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda is used when available"""
    track: bool = False
    """if toggled, the run is also tracked with Weights and Biases (needs `pip install wandb`)"""
    wandb_project_name: str = "pegrad"
    """the wandb project name"""
    wandb_entity: str | None = None
    """the entity (team) of the wandb project"""
    run_dir: str | None = None
    """run directory (default `runs/{env}__{exp_name}__{seed}__{time}`)"""
    resume: str | None = None
    """a run directory (or checkpoint) to continue, with its stored arguments and budget (docs/runs.md)"""


def fail(msg: str):
    """A one-line error for bad input (no traceback)."""
    raise SystemExit(f"error: {msg}")


# ----------------------------------------------------------------------------- command line
def _one_line(text: str) -> str:
    """tyro's boxed error -> one line (choices listed as ``valid choices: a, b``)."""
    lines = [ln.strip(" \u2502\u256d\u256e\u2570\u256f\t") for ln in text.splitlines()]
    body = []
    for ln in lines[1:]:
        if ln.startswith("\u2500"):
            break
        if ln:
            body.append(ln)
    msg = " ".join(body) or next((ln for ln in lines if ln), "bad arguments")
    m = re.search(r"invalid choice '(.*?)' for argument '(\S+?)'\. Expected one of \((.*)\)", msg)
    if m:
        choices = ", ".join(c.strip().strip("'\"") for c in m.group(3).split(","))
        msg = f"unknown {m.group(2)} {m.group(1)!r}; valid choices: {choices}"
    return f"{msg} (see --help)"


def checkpoint_path(path: str) -> str:
    """``--resume`` takes a run directory (its ``checkpoints/last.pt``) or a checkpoint file."""
    return os.path.join(path, "checkpoints", "last.pt") if os.path.isdir(path) else path


def load_checkpoint(path: str, script: str | None = None) -> dict:
    """Read a checkpoint (run dir or file); one-line errors; ``script`` checks it is a full one."""
    path = checkpoint_path(path)
    if not os.path.isfile(path):
        fail(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # corrupt or truncated file
        first = str(e).splitlines()[0] if str(e) else ""
        fail(f"cannot read checkpoint {path}: {type(e).__name__}: {first}")
    if script is not None:
        check_full(ckpt, path, script)
    return ckpt


def check_full(ckpt, path: str, script: str) -> None:
    """One-line error unless ``ckpt`` is a full (resumable) checkpoint of ``script``."""
    # "actor_optimizer"/"actor_opt": full checkpoints written before this module existed (still resumable)
    full = isinstance(ckpt, dict) and (ckpt.get("resumable") or "actor_optimizer" in ckpt or "actor_opt" in ckpt)
    if not full or ckpt.get("script") != script:
        fail(f"{checkpoint_path(path)} is not a full {script} checkpoint (use checkpoints/last.pt of a {script} run)")


@dataclasses.dataclass
class Cli:
    """What :func:`parse_cli` returns: the arguments, and with ``--resume`` the checkpoint it read
    and the fields the command line gave (:func:`resume_args` lets only those differ from the
    stored arguments). A script's ``main`` takes this or its ``Args`` built in code."""

    args: object
    ckpt: dict | None = None
    given: set | None = None


def parse_cli(args_cls, argv=None, validate=None) -> Cli:
    """tyro on ``args_cls``, its boxed parse errors folded into one line; returns a :class:`Cli`.

    With ``--resume`` the stored arguments are the defaults, so the command line only names what
    changes; :func:`resume_args` then applies the resume rule. ``validate(args)`` runs last.
    """
    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    default, stored, ckpt = None, None, None
    if "--resume" in argv[:-1] or any(a.startswith("--resume=") for a in argv):
        i = next(i for i, a in enumerate(argv) if a == "--resume" or a.startswith("--resume="))
        where = argv[i + 1] if argv[i] == "--resume" else argv[i].split("=", 1)[1]
        ckpt = load_checkpoint(where)
        if not isinstance(ckpt, dict) or not isinstance(ckpt.get("args"), dict):
            fail(f"{checkpoint_path(where)} holds no stored arguments")
        stored = _stored_args(args_cls, ckpt["args"])
        default = args_cls(**{**stored, "resume": where})
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(err):
            args = tyro.cli(args_cls, args=argv, default=default)
    except SystemExit as e:
        if not e.code:  # --help: tyro's text as it is
            sys.stdout.write(err.getvalue())
            raise
        fail(_one_line(err.getvalue()))
    given = None if stored is None else {k for k, v in stored.items() if getattr(args, k) != v}
    if validate is not None:
        validate(args)
    return Cli(args, ckpt, given)


def renamed_args(args_cls, stored: dict) -> dict:
    """Stored arguments under today's names: a flag renamed after the checkpoint was written
    (``RENAMED_ARGS``, old name -> new name, a class attribute of the Args) keeps its stored value."""
    renames = getattr(args_cls, "RENAMED_ARGS", {})
    return {(renames[k] if k in renames and renames[k] not in stored else k): v for k, v in stored.items()}


def _stored_args(args_cls, stored: dict) -> dict:
    """The stored arguments a resumed run keeps. A flag added after the checkpoint was written
    takes the value its script ran with before the flag existed (``FORMER_DEFAULTS``, a class
    attribute of the Args), not today's default: a resumed run never changes algorithm."""
    stored = renamed_args(args_cls, stored)
    names = {f.name for f in dataclasses.fields(args_cls)}
    former = {k: v for k, v in getattr(args_cls, "FORMER_DEFAULTS", {}).items() if k not in stored}
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in {**stored, **former}.items()
            if k in names and k not in _NEVER_STORED}


def check_ranges(args, *, at_least_1=(), positive=(), non_negative=(), unit_interval=(), finite_non_negative=()):
    """One-line errors for numeric flags out of range (each family of names, one rule)."""
    rules = ((at_least_1, lambda v: v >= 1, "must be >= 1"), (positive, lambda v: v > 0, "must be > 0"),
             (non_negative, lambda v: v >= 0, "must be >= 0"), (unit_interval, lambda v: 0 <= v <= 1, "must be in [0, 1]"),
             (finite_non_negative, lambda v: v >= 0 and np.isfinite(v), "must be a finite number >= 0"))
    for names, ok, what in rules:
        for n in names:
            if not ok(getattr(args, n)):
                fail(f"--{n.replace('_', '-')} {what}, got {getattr(args, n)}")


# ----------------------------------------------------------------------------- resume
def resume_args(args, script: str):
    """The resume rule. ``args``: the script's Args (built in code) or :func:`parse_cli`'s
    :class:`Cli`. Returns ``(args, checkpoint)``; ``(args, None)`` for a fresh run.

    The resumed run keeps its stored arguments and its stored budget. A flag of
    :data:`MAY_CHANGE_ON_RESUME` takes the new value where it was given (on the command line, or
    set to a non-default value in code); changing any other flag is a one-line error.
    """
    cli = args if isinstance(args, Cli) else Cli(args)
    args = cli.args
    if not args.resume:
        return args, None
    cls = type(args)
    if cli.ckpt is not None:  # read by parse_cli
        ckpt = cli.ckpt
        check_full(ckpt, args.resume, script)
    else:
        ckpt = load_checkpoint(args.resume, script)
    stored = _stored_args(cls, ckpt["args"])
    given = cli.given
    if given is None:  # built in code: a field counts as given where it differs from the default
        defaults = cls()
        given = {f.name for f in dataclasses.fields(cls) if f.name not in _NEVER_STORED
                 and getattr(args, f.name) != getattr(defaults, f.name)}
    bad = sorted(k for k in given if k not in MAY_CHANGE_ON_RESUME and k in stored
                 and getattr(args, k) != stored[k])
    if bad:
        names = ", ".join(f"--{k.replace('_', '-')}" for k in bad)
        may = ", ".join(f"--{k.replace('_', '-')}" for k in MAY_CHANGE_ON_RESUME if hasattr(args, k))
        fail(f"{names} cannot change on --resume (the run keeps its stored arguments; may change: {may})")
    merged = {**stored, **{k: getattr(args, k) for k in given if k in MAY_CHANGE_ON_RESUME}}
    run_dir = args.resume if os.path.isdir(args.resume) else ckpt["args"].get("run_dir")
    new = cls(**{**merged, "resume": args.resume, "run_dir": run_dir})
    done = os.path.join(run_dir, "DONE")
    if ckpt["global_step"] < new.total_timesteps and os.path.exists(done):
        os.remove(done)  # the run is being extended: not done until it reaches the new budget
    return new, ckpt


# ----------------------------------------------------------------------------- run directory
def seed_everything(seed: int, torch_deterministic: bool = True) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.backends.cudnn.deterministic = torch_deterministic


def pick_device(cuda: bool) -> torch.device:
    return torch.device("cuda" if cuda and torch.cuda.is_available() else "cpu")


def open_run(args, default_dir: str, start_step: int, resumed: bool, device=None):
    """Create the run directory (``args.run_dir``, default ``default_dir``) and its writer.

    On resume the writer purges events after ``start_step`` (what a killed session logged past
    its checkpoint; what it logged at the checkpoint step came before the checkpoint and stays);
    a fresh run in a directory with event files purges all of them.
    Prints the start-up line: run directory, device, how to watch it in TensorBoard.
    """
    from torch.utils.tensorboard import SummaryWriter

    args.run_dir = args.run_dir or default_dir
    os.makedirs(os.path.join(args.run_dir, "checkpoints"), exist_ok=True)
    if getattr(args, "track", False):
        try:
            import wandb
        except ImportError:
            fail("--track needs wandb: pip install wandb")
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=dataclasses.asdict(args), name=os.path.basename(os.path.normpath(args.run_dir)),
                   id=re.sub(r"[^A-Za-z0-9_-]", "_", os.path.basename(os.path.normpath(args.run_dir)))[-64:],
                   resume="allow", save_code=True)
    # A fresh run in a directory that already holds event files (a run killed before its first
    # checkpoint, restarted by sweep.sh) deletes them, or TensorBoard and plot.py would read the
    # dead run's curve and the new one as one series. (A purge step does not do: it acts only on
    # files that sort after the old ones, and two files written in the same second may not.)
    stale = [] if resumed else [f for f in os.listdir(args.run_dir) if f.startswith("events.out.tfevents.")]
    if stale:
        print(f"{args.run_dir}: already holds event files and no checkpoint to resume; "
              "starting fresh, the old events are deleted", flush=True)
        for f in stale:
            os.remove(os.path.join(args.run_dir, f))
    writer = SummaryWriter(args.run_dir, purge_step=start_step + 1 if resumed else None)
    _RUN["run_dir"] = args.run_dir
    if not resumed:
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(
            f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items()))
    what = f"resumed at step {start_step:,}" if resumed else "new run"
    print(f"{what}: {args.run_dir} | device {device} | watch: tensorboard --logdir {args.run_dir}", flush=True)
    return writer


def mark_done(run_dir: str, step: int) -> None:
    with open(os.path.join(run_dir, "DONE"), "w") as f:
        f.write(f"{step}\n")


# ----------------------------------------------------------------------------- checkpoints
def save_atomic(obj, path: str) -> None:
    """Write to ``path.tmp.<pid>``, fsync, rename: a crash mid-write leaves the previous file."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        torch.save(obj, tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def rng_state(device=None, **generators) -> dict:
    """Python, NumPy, torch (and CUDA) global RNG states plus named ``np.random.Generator``s."""
    return {"py": random.getstate(), "np": np.random.get_state(), "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if device is not None and torch.device(device).type == "cuda"
            else None,
            "generators": {k: g.bit_generator.state for k, g in generators.items()}}


def legacy_rng_state(ckpt: dict, py: str, np_: str, torch_: str, cuda: str, **generators) -> dict:
    """The :func:`rng_state` of a checkpoint written before this module (its own key names)."""
    c = ckpt.get(cuda)
    return {"py": ckpt[py], "np": ckpt[np_], "torch": ckpt[torch_],
            "cuda": None if c is None else (c if isinstance(c, (list, tuple)) else [c]),
            "generators": {k: ckpt[v] for k, v in generators.items()}}


def set_rng_state(st: dict, device=None, **generators) -> None:
    random.setstate(st["py"])
    np.random.set_state(st["np"])
    torch.set_rng_state(st["torch"])
    if st.get("cuda") is not None and device is not None and torch.device(device).type == "cuda":
        torch.cuda.set_rng_state_all(st["cuda"])
    for k, g in generators.items():
        g.bit_generator.state = st["generators"][k]


# ----------------------------------------------------------------------------- faults
def grads_finite(params) -> bool:
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return True
    return bool(torch.isfinite(torch.stack(torch._foreach_norm(grads)).sum()))


def step_if_finite(optimizer, params=None, loss=None) -> bool:
    """``optimizer.step()`` unless a gradient (or the ``loss``, when given) is NaN/inf: then the
    gradients are dropped and the weights and the optimiser state stay as they are. Returns
    whether it stepped."""
    if params is None:
        params = [p for g in optimizer.param_groups for p in g["params"]]
    if (loss is None or bool(torch.isfinite(loss).all())) and grads_finite(params):
        optimizer.step()
        return True
    optimizer.zero_grad(set_to_none=True)
    return False


# ----------------------------------------------------------------------------- progress
def _fmt_duration(s: float) -> str:
    if not np.isfinite(s):
        return "?"
    s = int(s)
    d, h, m = s // 86400, s % 86400 // 3600, s % 3600 // 60
    return f"{d}d {h}h" if d else (f"{h}h {m:02d}m" if h else f"{m}m {s % 60:02d}s")


class Progress:
    """Progress of a run: a tqdm bar on a terminal (step, SPS and ETA over the last ~30 s, latest
    return and energy per step; redrawn at least every second from the first step), one status
    line per ``print_every`` steps otherwise.

    ``update(step, **latest)`` after every env step (``step`` = steps done); ``write(line)``
    prints without breaking the bar; ``mark()`` starts a new phase (e.g. learning after the
    random warm-up): rates restart there, and ``estimate_after`` seconds later one line estimates
    the remaining time (with ``hint`` appended).
    """

    def __init__(self, total: int, start: int = 0, print_every: int = 10_000, interactive: bool | None = None,
                 hint: str = "", estimate_after: float = 20.0, window: float = 30.0, phase: str = "",
                 phase_until: int = 0):
        self.total, self.start, self.print_every = total, start, max(1, print_every)
        self.interactive = sys.stderr.isatty() if interactive is None else interactive
        self.latest: dict = {}
        self.t0 = time.time()
        self._mark, self._estimated = None, False
        self.hint, self.estimate_after, self.window = hint, estimate_after, window
        self._hist = [(self.t0, start)]  # (time, step) samples, about one a second
        self._last_draw = 0.0
        self.bar = None
        if self.interactive:
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=start, unit="step", dynamic_ncols=True, miniters=1,
                            mininterval=0.5, file=sys.stderr, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} "
                            "[{elapsed}{postfix}]")
        self.step, self.phase, self.phase_until = start, phase, phase_until  # a first phase's end
        _RUN["progress"] = self

    def sps(self) -> float:
        """Steps/s over the last ``window`` seconds of the current phase."""
        t, s = self._hist[0]
        return (self.step - s) / max(time.time() - t, 1e-9)

    def _status(self) -> str:
        if "return" not in self.latest:
            return "no episode finished yet"
        return f"return={self.latest['return']:.2f} energy/step={self.latest.get('energy', float('nan')):.3f}"

    def mark(self, phase: str = "") -> None:
        self._mark = (time.time(), self.step)
        self._hist = [self._mark]
        self.phase = phase

    def update(self, step: int, **latest) -> None:
        prev, self.step = self.step, step
        self.latest.update({k: v for k, v in latest.items() if v is not None})
        now = time.time()
        if now - self._hist[-1][0] >= 1.0:
            self._hist.append((now, step))
            while len(self._hist) > 2 and now - self._hist[1][0] >= self.window:
                self._hist.pop(0)
        if self.bar is not None:
            self.bar.update(step - prev)
            if now - self._last_draw >= 1.0:
                sps = self.sps()
                if step < self.phase_until:  # the whole run's ETA is unknown until the next phase runs
                    left = _fmt_duration((self.phase_until - step) / sps) if sps > 0 else "?"
                    eta = f"{self.phase} ({left} left)"
                else:
                    eta = (f"{self.phase}, " if self.phase else "") + "ETA " + (
                        _fmt_duration((self.total - step) / sps) if sps > 0 else "?")
                self.bar.set_postfix_str(f"{sps:.3g} steps/s, {eta}, {self._status()}")
                self._last_draw = now
        elif step // self.print_every > prev // self.print_every:
            print(f"step={step} {self._status()} SPS={int(self.sps())}", flush=True)
        if self._mark is not None and not self._estimated and now - self._mark[0] >= self.estimate_after:
            self._estimated = True
            rate = (step - self._mark[1]) / (now - self._mark[0])
            left = (self.total - step) / max(rate, 1e-9)
            self.write(f"estimate: {rate:.3g} steps/s on this machine, about {_fmt_duration(left)} for the "
                       f"remaining {self.total - step:,} steps{self.hint}")

    def write(self, line: str) -> None:
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)
        else:
            print(line, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


_RUN = {}  # the run being trained (for the Ctrl-C line)


def run_script(main, args_cls, validate=None) -> None:
    """``main(parse_cli(args_cls))``; Ctrl-C ends with one line saying how to resume, not a traceback."""
    try:
        main(parse_cli(args_cls, validate=validate))
    except KeyboardInterrupt:
        if _RUN.get("progress") is not None:
            _RUN["progress"].close()
        d = _RUN.get("run_dir")
        last = os.path.join(d, "checkpoints", "last.pt") if d else None
        if last and os.path.isfile(last):
            where = f"resume from its last checkpoint: python {sys.argv[0]} --resume {d}"
        else:
            where = "no checkpoint was written yet"
        print(f"\ninterrupted: {d or 'no run directory yet'}; {where}", file=sys.stderr)
        raise SystemExit(130)
