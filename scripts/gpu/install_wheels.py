#!/usr/bin/env python3
"""Install, on the GPU machine, the packages prepare_wheels.py packed here (stdlib only).

Every call to the GPU machine carries one part (``.whl/part-NN``) and ``.whl/MANIFEST.json``.
Run this at the start of every call: it checks the sha256 of each part that has arrived and
moves it to a stash outside the checkout (so it survives whatever the next call's copy of the
working tree does; the stash lives as long as the machine stays warm), and installs every
bundle whose parts are all in the stash: the parts are joined and checked against the archive's
sha256 while they are unpacked into a staging dir, which replaces nothing until it is complete.

    python3 scripts/gpu/install_wheels.py                  # stash what came, install what is complete
    eval "$(python3 scripts/gpu/install_wheels.py --env)"  # the same, then export PYTHONPATH
    python3 scripts/gpu/install_wheels.py --bundle sim     # only this bundle (others stay pending)

Idempotent: a bundle already installed (its marker in TARGET/.carried/ names the archive's
sha256) is left alone and reported as such. Exit status: 0 when every requested bundle is
installed; 3 when parts are still missing (the message names them); 2 for a bad part or archive
(the part is named and not stashed); 1 for other errors.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import lzma
import os
import shutil
import subprocess
import sys
import tarfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MIB = 1 << 20
DEFAULT_TARGET = os.environ.get("PEGRAD_SITE", "/tmp/pegrad-site")
DEFAULT_STASH = os.environ.get("PEGRAD_STASH", "/tmp/pegrad-parts")


class Bad(Exception):
    """A part or archive that fails its checksum."""


def say(msg: str, quiet=False) -> None:
    if not quiet:
        print(f"install_wheels: {msg}", file=sys.stderr, flush=True)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for b in iter(lambda: f.read(MIB), b""):
            h.update(b)
    return h.hexdigest()


class Joined:
    """``length`` bytes from ``skip`` bytes into the parts read back to back, hashed as they are read."""

    def __init__(self, paths, skip: int, length: int):
        self.paths, self.i, self.f, self.h, self.n = list(paths), 0, None, hashlib.sha256(), 0
        self.skip, self.left = skip, length

    def _raw(self, size):
        while True:
            if self.f is None:
                if self.i >= len(self.paths):
                    return b""
                self.f = open(self.paths[self.i], "rb")
                self.i += 1
            b = self.f.read(size)
            if b:
                return b
            self.f.close()
            self.f = None

    def read(self, size=-1):
        while self.skip:
            b = self._raw(min(self.skip, MIB))
            if not b:
                break
            self.skip -= len(b)
        want = self.left if size < 0 else min(size, self.left)
        out = bytearray()
        while len(out) < want:
            b = self._raw(want - len(out))
            if not b:
                break
            out += b
        out = bytes(out)
        self.left -= len(out)
        self.h.update(out)
        self.n += len(out)
        return out

    def drain(self):
        while self.read(MIB):
            pass


def open_archive(stream, method: str):
    if method == "xz":
        return lzma.LZMAFile(stream, "rb")
    if method == "none":
        return stream
    if method == "zstd":
        if not shutil.which("zstd"):
            raise SystemExit("install_wheels: error: this set is zstd-compressed and there is no zstd tool here")
        p = subprocess.Popen(["zstd", "-d", "-q", "-c", "--long=27"], stdin=subprocess.PIPE, stdout=subprocess.PIPE)

        import threading

        def feed():
            for b in iter(lambda: stream.read(MIB), b""):
                p.stdin.write(b)
            p.stdin.close()

        threading.Thread(target=feed, daemon=True).start()
        return p.stdout
    raise SystemExit(f"install_wheels: error: unknown compression {method!r} in the manifest")


def find_manifest(parts_dir: Path, stash: Path) -> Path | None:
    for p in (parts_dir / "MANIFEST.json", stash / "MANIFEST.json"):
        if p.is_file():
            return p
    return None


def stash_parts(manifest: dict, parts_dir: Path, stash: Path, quiet: bool) -> list[str]:
    """Check every arrived part against the manifest and move it into the stash; returns the bad ones."""
    stash.mkdir(parents=True, exist_ok=True)
    bad = []
    for p in manifest["parts"]:
        src, dst = parts_dir / p["name"], stash / f"{p['sha256']}.part"
        if not src.is_file():
            continue
        if dst.is_file():
            src.unlink()  # already stashed (an earlier call carried it too)
            continue
        got = sha256_file(src)
        if got != p["sha256"] or src.stat().st_size != p["bytes"]:
            bad.append(f"{p['name']} (sha256 {got[:12]}..., {src.stat().st_size} bytes; the manifest says "
                       f"{p['sha256'][:12]}..., {p['bytes']} bytes)")
            continue
        tmp = dst.with_suffix(".tmp")
        shutil.copyfile(src, tmp)  # copy + rename: the stash never holds half a part
        os.replace(tmp, dst)
        src.unlink()
        say(f"stashed {p['name']} ({p['bytes'] / MIB:.1f} MiB, sha256 ok)", quiet)
    return bad


def marker(target: Path, bundle: dict) -> Path:
    return target / ".carried" / f"{bundle['name']}-{bundle['archive_sha256'][:16]}.json"


def spans(manifest: dict, bundle: dict) -> tuple[list[dict], int]:
    """The parts holding the bundle's byte range, and where in the first of them it starts."""
    pos, out, skip = 0, [], 0
    for p in manifest["parts"]:
        if p["name"] in bundle["parts"]:
            if not out:
                skip = bundle["offset"] - pos
            out.append(p)
        pos += p["bytes"]
    return out, skip


def install_bundle(manifest: dict, bundle: dict, stash: Path, target: Path, quiet: bool) -> None:
    method = manifest["compress"]
    parts, skip = spans(manifest, bundle)
    paths = [stash / f"{p['sha256']}.part" for p in parts]
    staging = target.parent / f".{target.name}.staging-{bundle['name']}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    t0 = time.time()
    stream = Joined(paths, skip, bundle["archive_bytes"])
    try:
        with tarfile.open(fileobj=open_archive(stream, method), mode="r|") as tar:
            if hasattr(tarfile, "data_filter"):
                tar.extraction_filter = tarfile.data_filter
            tar.extractall(staging)
        stream.drain()  # the compressor may stop before the archive's padding
    except (lzma.LZMAError, tarfile.TarError, EOFError, OSError) as e:
        shutil.rmtree(staging, ignore_errors=True)
        raise Bad(f"bundle {bundle['name']}: the joined archive does not unpack ({type(e).__name__}: {e})")
    if stream.h.hexdigest() != bundle["archive_sha256"] or stream.n != bundle["archive_bytes"]:
        shutil.rmtree(staging, ignore_errors=True)
        raise Bad(f"bundle {bundle['name']}: the joined archive's sha256 is {stream.h.hexdigest()[:12]}..., "
                  f"the manifest says {bundle['archive_sha256'][:12]}...")
    target.mkdir(parents=True, exist_ok=True)
    for entry in sorted(staging.iterdir()):  # replace whole top-level entries of this bundle
        dst = target / entry.name
        if dst.is_dir() and not dst.is_symlink():
            shutil.rmtree(dst)
        elif dst.exists() or dst.is_symlink():
            dst.unlink()
        os.replace(entry, dst)
    staging.rmdir()
    for old in (target / ".carried").glob(f"{bundle['name']}-*.json") if (target / ".carried").is_dir() else []:
        old.unlink()
    m = marker(target, bundle)
    m.parent.mkdir(parents=True, exist_ok=True)
    m.write_text(json.dumps({"bundle": bundle["name"], "archive_sha256": bundle["archive_sha256"],
                             "packages": bundle["packages"], "installed": time.strftime("%Y-%m-%d %H:%M:%S")}) + "\n")
    say(f"installed {bundle['name']} ({len(paths)} part(s), {bundle['installed_bytes'] / MIB:.0f} MiB) into {target} "
        f"in {time.time() - t0:.1f} s", quiet)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default=str(ROOT / ".whl"), help="where the carried parts arrive (default .whl)")
    ap.add_argument("--stash", default=DEFAULT_STASH, help=f"where verified parts wait (default {DEFAULT_STASH})")
    ap.add_argument("--target", default=DEFAULT_TARGET, help=f"install dir, for PYTHONPATH (default {DEFAULT_TARGET})")
    ap.add_argument("--bundle", action="append", default=None, help="install only these bundles (default all)")
    ap.add_argument("--env", action="store_true", help="print `export PYTHONPATH=...` on stdout (for eval)")
    ap.add_argument("--check", action="store_true", help="only report (stash nothing, install nothing)")
    ap.add_argument("-q", "--quiet", action="store_true", help="report only problems")
    a = ap.parse_args(argv)
    parts_dir, stash, target = Path(a.parts), Path(a.stash), Path(a.target)

    mpath = find_manifest(parts_dir, stash)
    if mpath is None:
        say(f"error: no MANIFEST.json in {parts_dir} or {stash} (carry .whl/MANIFEST.json with the parts)")
        return 1
    manifest = json.loads(mpath.read_text())
    if manifest.get("format") != 2:
        say(f"error: {mpath} is format {manifest.get('format')}; this installer reads format 2 (rerun prepare_wheels.py)")
        return 1
    if mpath.parent != stash and not a.check:
        stash.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(mpath, stash / "MANIFEST.json")
    names = [b["name"] for b in manifest["bundles"]]
    want = a.bundle or names
    unknown = [w for w in want if w not in names]
    if unknown:
        say(f"error: --bundle {', '.join(unknown)}: the manifest has {', '.join(names)}")
        return 1
    tag = f"cp{sys.version_info.major}{sys.version_info.minor}"
    if manifest.get("tag") and manifest["tag"] != tag:
        say(f"warning: the set was built for {manifest['tag']} and this is {tag}")

    bad = [] if a.check else stash_parts(manifest, parts_dir, stash, a.quiet)
    status = 0
    for b in manifest["bundles"]:
        if b["name"] not in want:
            continue
        if marker(target, b).is_file():
            say(f"{b['name']}: already installed in {target}, nothing to do", a.quiet)
            continue
        parts, _ = spans(manifest, b)
        missing = [p["name"] for p in parts if not (stash / f"{p['sha256']}.part").is_file()
                   and not (a.check and (parts_dir / p["name"]).is_file())]
        if missing:
            have = len(b["parts"]) - len(missing)
            say(f"{b['name']}: {have} of {len(b['parts'])} part(s) here, missing {', '.join(missing)} "
                f"(carry .whl/{missing[0]} and .whl/MANIFEST.json in the next call)")
            status = max(status, 3)
            continue
        if a.check:
            say(f"{b['name']}: all {len(b['parts'])} part(s) here, not installed yet")
            continue
        try:
            install_bundle(manifest, b, stash, target, a.quiet)
        except Bad as e:
            say(f"error: {e}")
            status = 2
    if bad:
        say("error: bad part(s), not stashed: " + "; ".join(bad))
        status = 2
    if a.env:
        print(f"export PYTHONPATH={target}${{PYTHONPATH:+:$PYTHONPATH}}")
    else:
        say(f"use PYTHONPATH={target}", a.quiet)
    return status


if __name__ == "__main__":
    sys.exit(main())
