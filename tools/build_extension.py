#!/usr/bin/env python3
"""Build the FaceLight Blender extension zip.

    python tools/build_extension.py [--out dist] [--split-platforms] [--offline]
    python tools/build_extension.py --check      # is blender_manifest.toml's wheel list current?

Steps:
  1. download (cached in wheels/) the bundled wheels: scipy, OpenEXR, embreex, numba and llvmlite
     (the fit's compiled specular kernel), at the versions
     pinned in requirements.txt, for linux-x64 and for Python 3.11 (Blender 4.2-5.0) and 3.13
     (Blender 5.1+, distribution builds of 4.3+), with `pip download --only-binary=:all:`;
  2. write the exact wheel list into blender_manifest.toml (the `wheels = [...]` block only,
     sorted, atomically, and only when it changes);
  3. validate and build the zip with Blender's own extension builder (blender_ext.py shipped in the
     bpy module; the same code as `blender --command extension build`) into --out;
  4. print each wheel's size, the zip size and the time taken.

numpy is never bundled: Blender ships it. The wheels need nothing else at run time (scipy,
OpenEXR, embreex and numba depend only on numpy and llvmlite; embreex's wheel carries libembree4
and libtbb, llvmlite's its own LLVM). numba 0.68 in Debian's Blender 4.3 (Python 3.13, numpy
2.2) compiles the kernel, agrees with its plain-Python run, and Cycles with the OSL shading system
switched on renders after it is loaded (checked once by hand).
Runs from a clean clone with the venv's Python (`make extension`); needs the package index.
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "blender_manifest.toml"
REQUIREMENTS = ROOT / "requirements.txt"
WHEELS_DIR = ROOT / "wheels"

# What the extension bundles, as spelled in requirements.txt.
BUNDLED = ("scipy", "OpenEXR", "embreex", "numba", "llvmlite")
# Python versions of the Blender releases we support (Blender 4.2-5.0: 3.11; 5.1+: 3.13).
PYTHONS = ("3.11", "3.13")
# Blender platform -> pip platform tags accepted for it (newest first). Blender itself needs
# glibc >= 2.28 since 4.2, so manylinux_2_28 wheels are fine.
PLATFORMS = {
    "linux-x64": ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64",
                  "manylinux2014_x86_64"),
}

WHEELS_BLOCK = re.compile(r"^wheels\s*=\s*\[[^\]]*\]\n", re.MULTILINE)


def log(msg: str) -> None:
    print(f"build_extension: {msg}", flush=True)


def die(msg: str) -> None:
    print(f"build_extension: error: {msg}", file=sys.stderr, flush=True)
    sys.exit(1)


def canonical(name: str) -> str:
    """PEP 503 name, as used in wheel file names (with '_' for '-')."""
    return re.sub(r"[-_.]+", "_", name).lower()


def read_pins(path: Path = REQUIREMENTS) -> dict[str, str]:
    pins: dict[str, str] = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        m = re.match(r"^([A-Za-z0-9_.\-]+)(\[[^\]]*\])?\s*==\s*([^\s;]+)", line)
        if m:
            pins[canonical(m.group(1))] = m.group(3)
    missing = [n for n in BUNDLED if canonical(n) not in pins]
    if missing:
        die(f"{path.name} has no '==' pin for {', '.join(missing)}")
    return {n: pins[canonical(n)] for n in BUNDLED}


def find_blender_ext() -> tuple[Path, Path | None]:
    """Blender's extension CLI (blender_ext.py) and its tags list, from the bpy module."""
    env = os.environ.get("FACELIGHT_BLENDER_EXT")
    if env:
        script = Path(env)
    else:
        spec = importlib.util.find_spec("bpy")
        if spec is None or not spec.origin:
            die("the bpy module is not installed in this Python (run this with the venv: make extension)")
        bpy_dir = Path(spec.origin).parent
        hits = sorted(glob.glob(str(bpy_dir / "*" / "scripts" / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py")))
        if not hits:
            die(f"blender_ext.py not found under {bpy_dir}")
        script = Path(hits[-1])
    # <version>/scripts/addons_core/bl_pkg/cli/blender_ext.py -> <version>/scripts/modules/...
    tags = script.parents[3] / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    return script, (tags if tags.is_file() else None)


def wheel_matches(filename: str, name: str, version: str, py: str, platform: str) -> bool:
    if not filename.endswith(".whl"):
        return False
    parts = filename[:-4].split("-")
    if len(parts) not in (5, 6):
        return False
    dist, ver, pytag, abitag, plat = parts[0], parts[1], parts[-3], parts[-2], parts[-1]
    cp = "cp" + py.replace(".", "")
    return (canonical(dist) == canonical(name) and ver == version and cp in pytag.split(".")
            and abitag in (cp, "abi3", "none")
            and any(p in PLATFORMS[platform] for p in plat.split(".")))


def cached_wheel(name: str, version: str, py: str, platform: str) -> Path | None:
    hits = sorted(p for p in WHEELS_DIR.glob("*.whl") if wheel_matches(p.name, name, version, py, platform))
    return hits[-1] if hits else None


def pip_download(name: str, version: str, py: str, platform: str) -> Path:
    WHEELS_DIR.mkdir(exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".download-", dir=WHEELS_DIR))
    try:
        cmd = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check", "-q",
               "--only-binary=:all:", "--no-deps", "--implementation", "cp",
               "--python-version", py, "--abi", "cp" + py.replace(".", ""),
               *[a for tag in PLATFORMS[platform] for a in ("--platform", tag)],
               "-d", str(tmp), f"{name}=={version}"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        noise = "is ignored: it is neither"
        err = "\n".join(l for l in (r.stdout + r.stderr).splitlines() if noise not in l)
        if r.returncode != 0:
            die(f"pip download {name}=={version} for cp{py.replace('.', '')} {platform} failed:\n{err}")
        got = [p for p in tmp.glob("*.whl") if wheel_matches(p.name, name, version, py, platform)]
        if len(got) != 1:
            die(f"pip download {name}=={version} cp{py} gave {[p.name for p in tmp.iterdir()]}")
        dst = WHEELS_DIR / got[0].name
        os.replace(got[0], dst)  # atomic: a concurrent build never sees half a wheel
        return dst
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def fetch_wheels(offline: bool) -> list[Path]:
    pins = read_pins()
    wheels: list[Path] = []
    for platform in PLATFORMS:
        for name in BUNDLED:
            for py in PYTHONS:
                w = cached_wheel(name, pins[name], py, platform)
                if w is None:
                    if offline:
                        die(f"--offline: no cached wheel for {name}=={pins[name]} cp{py} {platform} in wheels/")
                    t = time.monotonic()
                    w = pip_download(name, pins[name], py, platform)
                    log(f"downloaded {w.name} ({time.monotonic() - t:.1f} s)")
                wheels.append(w)
    return sorted(set(wheels), key=lambda p: p.name)


def wheels_block(wheels: list[Path]) -> str:
    lines = "".join(f'  "./wheels/{w.name}",\n' for w in sorted(wheels, key=lambda p: p.name))
    return f"wheels = [\n{lines}]\n"


def manifest_with_wheels(text: str, wheels: list[Path]) -> str:
    block = wheels_block(wheels)
    if len(WHEELS_BLOCK.findall(text)) != 1:
        die(f"{MANIFEST.name} must contain exactly one top-level `wheels = [...]` block")
    return WHEELS_BLOCK.sub(lambda _m: block, text, count=1)


def write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def blender_ext(script: Path, tags: Path | None, *args: str) -> str:
    cmd = [sys.executable, str(script), *args]
    if tags is not None:  # the same tag list as `blender --command extension`
        cmd.insert(3, f"--valid-tags={tags}")
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    out = (r.stdout + r.stderr).strip()
    if r.returncode != 0:
        die(f"blender_ext.py {args[0]} failed:\n{out}")
    return out


def mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="dist", help="output folder for the zip (default: dist)")
    ap.add_argument("--split-platforms", action="store_true",
                    help="one zip per platform (Blender's --split-platforms)")
    ap.add_argument("--offline", action="store_true", help="use only wheels already in wheels/")
    ap.add_argument("--check", action="store_true",
                    help="only check that blender_manifest.toml lists exactly the pinned wheels; exit 1 if not")
    ap.add_argument("--wheels-only", action="store_true",
                    help="download wheels and update the manifest, do not build")
    args = ap.parse_args(argv)
    t0 = time.monotonic()

    if args.check:
        pins = read_pins()
        want = sorted(f'"./wheels/{n}"' for n in expected_wheel_names(pins))
        text = MANIFEST.read_text()
        m = WHEELS_BLOCK.search(text)
        have = sorted(re.findall(r'"[^"]+"', m.group(0))) if m else []
        if have != want:
            die("blender_manifest.toml wheels are out of date with requirements.txt; run `make extension`\n"
                f"  have: {have}\n  want: {want}")
        log("manifest wheel list matches requirements.txt")
        return 0

    wheels = fetch_wheels(args.offline)
    total = 0
    for w in wheels:
        size = w.stat().st_size
        total += size
        log(f"  {w.name:<90} {mib(size):>10}")
    log(f"  {len(wheels)} wheels, {mib(total)}")
    stale = sorted(p.name for p in WHEELS_DIR.glob("*.whl") if p not in wheels)
    if stale:
        log(f"not bundled (stale, left in wheels/): {', '.join(stale)}")

    text = MANIFEST.read_text()
    new = manifest_with_wheels(text, wheels)
    if new != text:
        write_atomic(MANIFEST, new)
        log(f"updated the wheels block of {MANIFEST.name}")
    t_wheels = time.monotonic() - t0
    if args.wheels_only:
        log(f"done in {t_wheels:.1f} s")
        return 0

    script, tags = find_blender_ext()
    blender_ext(script, tags, "validate", str(ROOT))
    out = Path(args.out)
    if not out.is_absolute():
        out = ROOT / out
    out.mkdir(parents=True, exist_ok=True)
    t1 = time.monotonic()
    build_args = ["build", "--source-dir", str(ROOT), "--output-dir", str(out)]
    if args.split_platforms:
        build_args.append("--split-platforms")
    report = blender_ext(script, tags, *build_args)
    t_build = time.monotonic() - t1
    zips = sorted(set(re.findall(r'"([^"]+\.zip)"', report)))  # `created: "PATH", SIZE`
    if not zips:
        die(f"the builder made no zip:\n{report}")
    for z in zips:
        log(f"built {z} ({mib(Path(z).stat().st_size)})")
    log(f"time: wheels {t_wheels:.1f} s, build {t_build:.1f} s, total {time.monotonic() - t0:.1f} s")
    return 0


def expected_wheel_names(pins: dict[str, str]) -> list[str]:
    """Wheel names for --check: the cached ones when present, else name-version-python prefixes."""
    names = []
    for platform in PLATFORMS:
        for name in BUNDLED:
            for py in PYTHONS:
                w = cached_wheel(name, pins[name], py, platform) if WHEELS_DIR.is_dir() else None
                if w is None:
                    die(f"--check needs the wheels in wheels/ (run `make extension`): "
                        f"{name}=={pins[name]} cp{py} {platform} missing")
                names.append(w.name)
    return names


if __name__ == "__main__":
    sys.exit(main())
