#!/usr/bin/env python3
"""Prepare, here, the Python packages the GPU machine lacks, in parts small enough to carry.

The GPU machine (Python 3.12, torch, numpy, ... but no mujoco, mujoco-warp, warp-lang,
dm-control, gymnasium or tyro, and no network) receives the working tree plus at most 8
git-ignored paths, 64 MiB in all, per call. This script downloads the pinned wheels with
``pip download --no-deps --only-binary=:all:`` for the target Python, installs them into a
staging directory with ``pip install --target`` (the layout ``install_wheels.py`` unpacks there,
dist-info included, so no pip runs on the GPU machine), leaves out the files the CUDA path never
loads (``--slim``, the default: see SLIM), packs each bundle as one deterministic tar, compresses it
(xz by default) and cuts it into parts of at most ``--part-mib``. The parts are numbered across
bundles (``.whl/part-01`` ...), and ``.whl/MANIFEST.json`` records the sha256 of every part and of
every joined archive, the sizes and the call plan.

    python3 scripts/gpu/prepare_wheels.py                      # cp312 set for the GPU machine
    python3 scripts/gpu/prepare_wheels.py --python-version 3.11 --out /tmp/w311   # this machine
    python3 scripts/gpu/prepare_wheels.py --measure            # also print xz / zstd / none sizes

Bundles: ``sim`` (mujoco, dm-control, gymnasium, tyro and their missing dependencies: what the
SAC scripts and the C backend need) and ``warp`` (warp-lang and mujoco-warp: the Go2 Warp backend).
``sim`` comes first, so the SAC stages can run while the warp parts are still travelling.
See scripts/gpu/README.md for the part plan.
"""

from __future__ import annotations

import argparse
import fnmatch
import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MIB = 1 << 20

#: what the GPU machine lacks, pinned as in requirements.txt (the top-level packages) and as in
#: the project's tested environment (their dependencies). Dependencies the GPU image already has
#: (numpy, absl-py, etils, lxml, protobuf, pyparsing, requests, scipy, setuptools, tqdm, attrs,
#: wrapt, cloudpickle; see image_packages.txt) are not carried. typing-extensions is carried
#: although the image has one: typeguard needs >= 4.14 and the image's version is not known
#: (45 kB; a newer typing-extensions is backward compatible for torch).
BUNDLES: dict[str, list[tuple[str, str]]] = {
    "sim": [
        ("mujoco", "4.0.1"), ("mujoco-core", "4.0.1"), ("mujoco-studio", "4.0.1"), ("mujoco-studio-wasm", "4.0.1"),
        ("glfw", "2.11.1"), ("pyopengl", "4.0.0"), ("websockets", "17.4"),
        ("dm-control", "1.0.52"), ("dm-env", "2.0"), ("dm-tree", "0.1.10"), ("labmaze", "1.0.6"),
        ("gymnasium", "1.4.0"), ("farama-notifications", "0.0.6"),
        ("tyro", "1.0.17"), ("docstring-parser", "0.18.0"), ("typeguard", "4.7.0"), ("typing-extensions", "4.16.0"),
    ],
    "warp": [("warp-lang", "1.19.0"), ("mujoco-warp", "4.0.0")],
}

#: files the CUDA path never opens, removed with --slim (paths relative to the site dir; a
#: pattern ending in "/" removes a whole directory, "*" matches across "/"). Kept: every .py file
#: outside the removed directories (so `import dm_control.suite` and `import dm_control.locomotion`
#: still work), the dm_control suite's assets (dog's 20 MB included), warp/native (the headers
#: NVRTC compiles the kernels with) and warp-clang.so (Warp's CPU device, used by the tests).
SLIM: list[tuple[str, str]] = [
    ("bin/", "console scripts with this machine's interpreter in their shebang"),
    ("dm_control/locomotion/*/assets/*", "locomotion walkers/soccer/arenas assets (the project uses the suite only)"),
    ("dm_control/suite/all_domains.png", "a picture"),
    ("warp/examples/", "Warp's examples and their USD/NanoVDB assets"),
    ("warp/tests/", "Warp's own test suite and its assets"),
    ("mujoco_warp/test_data/*", "MuJoCo Warp's test models (the Go2 model is in envs/assets)"),
    ("mujoco/studio/assets/", "MuJoCo Studio's viewer assets (no viewer on the GPU machine)"),
    ("mujoco_studio_wasm/*", "the web viewer's WebAssembly build"),
    ("mujoco/doc/", "MuJoCo's documentation sources"),
]

PLATFORMS = ["manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_24_x86_64", "manylinux_2_17_x86_64",
             "manylinux2014_x86_64", "manylinux_2_5_x86_64", "manylinux1_x86_64"]


def log(msg: str) -> None:
    print(msg, flush=True)


def fail(msg: str):
    raise SystemExit(f"prepare_wheels: error: {msg}")


def norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for b in iter(lambda: f.read(MIB), b""):
            h.update(b)
    return h.hexdigest()


def pip_platform_args(pyver: str) -> list[str]:
    args = ["--only-binary=:all:", "--python-version", pyver, "--implementation", "cp"]
    for p in PLATFORMS:
        args += ["--platform", p]
    return args


def wheel_for(wheel_dir: Path, name: str, version: str) -> Path | None:
    """The downloaded wheel of name==version in wheel_dir (wheel file names use '_' for '-')."""
    stem = re.sub(r"[-_.]+", "_", name).lower()
    for p in sorted(wheel_dir.glob("*.whl")):
        n, v = p.name.split("-")[:2]
        if re.sub(r"[-_.]+", "_", n).lower() == stem and v == version:
            return p
    return None


def download(pins: list[tuple[str, str]], wheel_dir: Path, pyver: str, offline: bool) -> list[Path]:
    wheel_dir.mkdir(parents=True, exist_ok=True)
    missing = [(n, v) for n, v in pins if wheel_for(wheel_dir, n, v) is None]
    if missing and offline:
        fail(f"--offline and not in {wheel_dir}: " + ", ".join(f"{n}=={v}" for n, v in missing))
    if missing:
        cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", *pip_platform_args(pyver),
               "-d", str(wheel_dir), *[f"{n}=={v}" for n, v in missing]]
        log(f"downloading {len(missing)} wheels for cp{pyver.replace('.', '')} into {wheel_dir}")
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            last = [ln for ln in (r.stderr or r.stdout).strip().splitlines() if ln.strip()][-1:]
            fail(f"pip download failed ({last[0] if last else 'no output'})")
    out = []
    for n, v in pins:
        w = wheel_for(wheel_dir, n, v)
        if w is None:
            fail(f"pip left no wheel for {n}=={v} in {wheel_dir}")
        out.append(w)
    return out


def requires(wheel: Path, pyver: str) -> list[str]:
    """The wheel's Requires-Dist names that apply to this Python (no extras)."""
    with zipfile.ZipFile(wheel) as z:
        meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        text = z.read(meta).decode("utf-8", "replace")
    names = []
    for line in text.splitlines():
        if not line.startswith("Requires-Dist:"):
            continue
        spec = line.split(":", 1)[1].strip()
        req, _, marker = spec.partition(";")
        if "extra" in marker:
            continue
        m = re.search(r"python_version\s*(<|>=|<=|>|==)\s*['\"](\d+\.\d+)['\"]", marker)
        if m:
            have = tuple(int(x) for x in pyver.split("."))
            want = tuple(int(x) for x in m.group(2).split("."))
            if not {"<": have < want, ">=": have >= want, "<=": have <= want, ">": have > want,
                    "==": have == want}[m.group(1)]:
                continue
        names.append(norm(re.split(r"[\s\[(<>=!~;]", req.strip(), maxsplit=1)[0]))
    return names


def image_packages() -> set[str]:
    path = Path(__file__).with_name("image_packages.txt")
    return {norm(ln.split("#")[0].strip()) for ln in path.read_text().splitlines() if ln.split("#")[0].strip()}


def check_requirements(wheels: dict[str, list[Path]], pyver: str) -> list[str]:
    """Requires-Dist of every carried wheel that neither the carried set nor the GPU image provides."""
    carried = {norm(n) for pins in BUNDLES.values() for n, _ in pins}
    have = carried | image_packages()
    gaps = []
    for ws in wheels.values():
        for w in ws:
            for r in requires(w, pyver):
                if r not in have:
                    gaps.append(f"{w.name.split('-')[0]} needs {r}")
    return gaps


def stage_install(wheels: list[Path], stage: Path, pyver: str) -> None:
    cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--no-compile",
           "--disable-pip-version-check", *pip_platform_args(pyver), "--target", str(stage), *map(str, wheels)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        last = [ln for ln in (r.stderr or r.stdout).strip().splitlines() if ln.strip()][-1:]
        fail(f"pip install --target failed ({last[0] if last else 'no output'})")


def slim(stage: Path) -> tuple[int, list[dict]]:
    """Remove SLIM's files from the staged site dir; returns (bytes removed, per-pattern report)."""
    total, report = 0, []
    files = sorted(p for p in stage.rglob("*") if p.is_file() or p.is_symlink())
    for pattern, why in SLIM:
        n = size = 0
        if pattern.endswith("/"):
            d = stage / pattern.rstrip("/")
            if d.is_dir():
                for p in d.rglob("*"):
                    if p.is_file():
                        n, size = n + 1, size + p.stat().st_size
                shutil.rmtree(d)
        else:
            for p in files:
                rel = p.relative_to(stage).as_posix()
                if p.exists() and fnmatch.fnmatchcase(rel, pattern) and not rel.endswith(".py"):
                    n, size = n + 1, size + p.stat().st_size
                    p.unlink()
        total += size
        report.append({"pattern": pattern, "files": n, "bytes": size, "why": why})
    for d in sorted((p for p in stage.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
        if not any(d.iterdir()):
            d.rmdir()
    return total, report


def tree_bytes(stage: Path) -> int:
    return sum(p.stat().st_size for p in stage.rglob("*") if p.is_file())


def write_tar(stage: Path, out) -> None:
    """A deterministic tar of the staged site dir (sorted names, mtime 0, root-owned)."""
    def info(p: Path) -> tarfile.TarInfo:
        ti = tarfile.TarInfo(p.relative_to(stage).as_posix())
        st = p.lstat()
        ti.mtime, ti.uid, ti.gid, ti.uname, ti.gname = 0, 0, 0, "", ""
        if p.is_symlink():
            ti.type, ti.linkname = tarfile.SYMTYPE, os.readlink(p)
        elif p.is_dir():
            ti.type, ti.mode = tarfile.DIRTYPE, 0o755
        else:
            ti.size, ti.mode = st.st_size, 0o755 if st.st_mode & 0o111 else 0o644
        return ti

    with tarfile.open(fileobj=out, mode="w|", format=tarfile.PAX_FORMAT) as tar:
        for p in sorted(stage.rglob("*"), key=lambda q: q.relative_to(stage).as_posix()):
            ti = info(p)
            if ti.isreg():
                with open(p, "rb") as f:
                    tar.addfile(ti, f)
            else:
                tar.addfile(ti)


def compress(tar_path: Path, method: str, level: int | None, threads: int) -> Path:
    """tar -> tar.<method> with the command-line tool (multi-threaded); xz falls back to Python's lzma."""
    if method == "none":
        return tar_path
    out = tar_path.with_name(tar_path.name + {"xz": ".xz", "zstd": ".zst"}[method])
    if method == "xz":
        lvl = 9 if level is None else level
        if shutil.which("xz"):
            with open(out, "wb") as f:
                subprocess.run(["xz", f"-{lvl}", f"-T{threads}", "-c", str(tar_path)], stdout=f, check=True)
        else:
            import lzma

            with open(tar_path, "rb") as src, lzma.open(out, "wb", preset=lvl) as dst:
                shutil.copyfileobj(src, dst, MIB)
    else:
        if not shutil.which("zstd"):
            fail("zstd is not installed here (the GPU machine may lack it too: use xz)")
        lvl = 19 if level is None else level
        subprocess.run(["zstd", "-q", "-f", f"-{lvl}", f"-T{threads}", "--long=27", str(tar_path), "-o", str(out)],
                       check=True)
    return out


def split(archives: list[Path], out_dir: Path, part_bytes: int) -> list[dict]:
    """Cut the bundles' archives, back to back as one stream, into parts of part_bytes: a part may
    hold the end of one bundle and the start of the next, so no call carries a half-empty part."""
    parts, buf, i = [], bytearray(), 1

    def flush(chunk: bytes):
        nonlocal i
        name = f"part-{i:02d}"
        (out_dir / name).write_bytes(chunk)
        parts.append({"name": name, "bytes": len(chunk), "sha256": hashlib.sha256(chunk).hexdigest()})
        i += 1

    for a in archives:
        with open(a, "rb") as f:
            for b in iter(lambda: f.read(MIB), b""):
                buf += b
                while len(buf) >= part_bytes:
                    flush(bytes(buf[:part_bytes]))
                    del buf[:part_bytes]
    if buf:
        flush(bytes(buf))
    return parts


def archive_key(bundle: str, wheels: list[Path], a) -> str:
    """What a bundle's archive depends on: its wheels, the slimming and the compression."""
    spec = {"format": 2, "bundle": bundle, "wheels": [(w.name, sha256_file(w)) for w in wheels], "slim": a.slim,
            "slim_list": SLIM if a.slim else [], "compress": a.compress, "level": a.level}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def working_tree_bytes() -> int | None:
    """What travels with every call besides the carried paths: tracked + untracked-not-ignored files."""
    try:
        r = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z", "-co", "--exclude-standard"],
                           capture_output=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    total = 0
    for rel in r.stdout.decode().split("\0"):
        p = ROOT / rel
        if rel and p.is_file() and not p.is_symlink():
            total += p.stat().st_size
    shared = ROOT / "shared"
    if shared.is_dir():
        total += sum(p.stat().st_size for p in shared.rglob("*") if p.is_file())
    return total


def plan_calls(manifest: dict) -> list[list[str]]:
    """One part per call (a part plus the working tree fill a call), in stream order."""
    return [[p["name"]] for p in manifest["parts"]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--python-version", default="3.12", help="target interpreter (3.12 on the GPU machine)")
    ap.add_argument("--bundles", default="sim,warp", help="comma-separated, in carry order (default sim,warp)")
    ap.add_argument("--extra-bundle", action="append", default=[], metavar="NAME=PKG==VER,...",
                    help="define another bundle (e.g. a small one for tests), then name it in --bundles")
    ap.add_argument("--out", default=str(ROOT / ".whl"), help="where the parts and MANIFEST.json go (default .whl)")
    ap.add_argument("--wheel-dir", default=None, help="download cache (default OUT/wheels-cpXY; reused)")
    ap.add_argument("--offline", action="store_true", help="use only the wheels already in --wheel-dir")
    ap.add_argument("--no-slim", dest="slim", action="store_false", help="keep every file (see SLIM)")
    ap.add_argument("--compress", choices=("xz", "zstd", "none"), default="xz",
                    help="xz (default; install_wheels.py decompresses it with Python's lzma), zstd (needs the "
                         "zstd tool on the GPU machine too), none")
    ap.add_argument("--level", type=int, default=None, help="compression level (xz 9, zstd 19)")
    ap.add_argument("--threads", type=int, default=0, help="compressor threads (0: all cores)")
    ap.add_argument("--part-mib", type=float, default=None,
                    help="part size in MiB (default: 64 MiB less the working tree that travels with every "
                         "call less 2 MiB, at most 60)")
    ap.add_argument("--measure", action="store_true", help="also report each bundle's size under xz -9, zstd -19, none")
    ap.add_argument("--keep-stage", action="store_true", help="keep the staging dirs (OUT/stage-*)")
    a = ap.parse_args(argv)

    out = Path(a.out).resolve()
    pyver = a.python_version
    if not re.fullmatch(r"3\.\d+", pyver):
        fail(f"--python-version {pyver}: expected 3.N")
    tag = "cp" + pyver.replace(".", "")
    wheel_dir = Path(a.wheel_dir).resolve() if a.wheel_dir else out / f"wheels-{tag}"
    for spec in a.extra_bundle:
        bname, _, pkgs = spec.partition("=")
        pins = [tuple(p.split("==", 1)) for p in pkgs.split(",") if "==" in p]
        if not bname or not pins or len(pins) != len([p for p in pkgs.split(",") if p]):
            fail(f"--extra-bundle {spec}: expected NAME=PKG==VER,PKG==VER")
        BUNDLES[bname] = pins
    names = [b.strip() for b in a.bundles.split(",") if b.strip()]
    bad = [b for b in names if b not in BUNDLES]
    if bad or not names:
        fail(f"--bundles {a.bundles}: valid choices: {', '.join(BUNDLES)}")
    tree = working_tree_bytes()
    if a.part_mib is None:
        part_mib = min(60.0, 64.0 - 2.0 - (tree or 12 * MIB) / MIB)
        part_mib = float(int(part_mib))
    else:
        part_mib = a.part_mib
    if part_mib <= 0:
        fail(f"part size {part_mib} MiB: the working tree ({(tree or 0) / MIB:.1f} MiB) leaves no room")
    part_bytes = int(part_mib * MIB)
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("part-*"):
        old.unlink()

    t0 = time.time()
    wheels = {b: download(BUNDLES[b], wheel_dir, pyver, a.offline) for b in names}
    gaps = check_requirements(wheels, pyver)
    if gaps:
        log("warning: requirements neither carried nor in image_packages.txt: " + "; ".join(gaps))
    manifest = {"format": 2, "python": pyver, "tag": tag, "compress": a.compress, "slim": a.slim,
                "part_bytes": part_bytes, "working_tree_bytes": tree, "created": time.strftime("%Y-%m-%d"),
                "bundles": []}
    cache = out / "archives"
    cache.mkdir(exist_ok=True)
    archives = []
    for b in names:
        key = archive_key(b, wheels[b], a)
        ext = {"xz": ".tar.xz", "zstd": ".tar.zst", "none": ".tar"}[a.compress]
        archive, info = cache / f"{b}-{tag}-{key}{ext}", cache / f"{b}-{tag}-{key}.json"
        if archive.is_file() and info.is_file():
            entry = json.loads(info.read_text())
            log(f"{b}: reusing {archive.name} (same wheels, slimming and compression)")
        else:
            stage = out / f"stage-{b}-{tag}"
            shutil.rmtree(stage, ignore_errors=True)
            stage_install(wheels[b], stage, pyver)
            raw = tree_bytes(stage)
            removed, report = slim(stage) if a.slim else (0, [])
            installed = tree_bytes(stage)
            tar_path = out / f"{b}-{tag}.tar"
            with open(tar_path, "wb") as f:
                write_tar(stage, f)
            sizes = {}
            if a.measure:  # the other compressors' sizes, for the README (the chosen one is the archive itself)
                for m, lvl in (("xz", 9), ("zstd", 19)):
                    if m == a.compress or (m == "zstd" and not shutil.which("zstd")):
                        continue
                    t = time.time()
                    c = compress(tar_path, m, lvl, a.threads)
                    sizes[f"{m} -{lvl}"] = {"bytes": c.stat().st_size, "seconds": round(time.time() - t, 1)}
                    c.unlink()
            t = time.time()
            made = compress(tar_path, a.compress, a.level, a.threads)
            sizes[a.compress + (f" -{a.level}" if a.level is not None else "")] = {
                "bytes": made.stat().st_size, "seconds": round(time.time() - t, 1)}
            os.replace(made, archive)
            entry = {"name": b, "packages": [f"{n}=={v}" for n, v in BUNDLES[b]],
                     "wheels_bytes": sum(w.stat().st_size for w in wheels[b]), "installed_bytes_full": raw,
                     "slimmed_bytes": removed, "installed_bytes": installed, "tar_bytes": tar_path.stat().st_size,
                     "archive_bytes": archive.stat().st_size, "archive_sha256": sha256_file(archive),
                     "slim": report, "measured": sizes}
            info.write_text(json.dumps(entry, indent=1) + "\n")
            if tar_path.exists():
                tar_path.unlink()
            if not a.keep_stage:
                shutil.rmtree(stage)
        archives.append(archive)
        manifest["bundles"].append(entry)
        log(f"{b}: {len(wheels[b])} wheels {entry['wheels_bytes'] / MIB:.1f} MiB -> installed "
            f"{entry['installed_bytes_full'] / MIB:.1f} MiB, slimmed -{entry['slimmed_bytes'] / MIB:.1f} MiB -> "
            f"{a.compress} {entry['archive_bytes'] / MIB:.1f} MiB")
        for k, v in entry["measured"].items():
            log(f"  {k}: {v['bytes'] / MIB:.1f} MiB ({v['seconds']} s)")
    manifest["parts"] = split(archives, out, part_bytes)
    off = 0
    for entry in manifest["bundles"]:  # each bundle's byte range in the stream, and the parts it spans
        entry["offset"] = off
        lo, hi, pos = off, off + entry["archive_bytes"], 0
        entry["parts"] = []
        for p in manifest["parts"]:
            if pos < hi and pos + p["bytes"] > lo:
                entry["parts"].append(p["name"])
            pos += p["bytes"]
        off = hi
        log(f"{entry['name']}: in {', '.join(entry['parts'])}")
    manifest["calls"] = plan_calls(manifest)
    (out / "MANIFEST.json").write_text(json.dumps(manifest, indent=1) + "\n")
    n = len(manifest["parts"])
    tree_txt = f"{tree / MIB:.1f} MiB" if tree is not None else "unknown"
    log(f"wrote {n} part(s) of <= {part_mib:g} MiB and MANIFEST.json to {out} in {time.time() - t0:.0f} s "
        f"(working tree {tree_txt}; {n} call(s), one part each, carry: .whl/part-NN and .whl/MANIFEST.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
