#!/usr/bin/env python3
"""Build the FaceLight Blender extension: one zip per platform.

    python tools/build_extension.py [--out dist] [--offline]
    python tools/build_extension.py --check      # is blender_manifest.toml's wheel list current?
    python tools/build_extension.py --wheels-only

Steps:
  1. for each platform of the manifest (linux-x64, windows-x64, macos-arm64, macos-x64) and each
     Python of the Blender releases supported (3.11 for Blender 4.2-5.0, 3.13 for 5.1+ and the
     distribution builds of 4.3+), read the pins of the bundled libraries from requirements.txt,
     evaluating its environment markers for that platform and Python (so one file says which
     numba a platform gets, or none), and download those wheels with
     `pip download --platform ... --only-binary=:all: --no-deps` into wheels/, a cache;
  2. write the exact wheel list into blender_manifest.toml (the `wheels = [...]` block only,
     sorted, atomically, and only when it changes);
  3. validate the manifest and build one zip per platform with Blender's own builder
     (blender_ext.py shipped in the bpy module, the code behind
     `blender --command extension build --split-platforms`): each zip gets a manifest with its
     own `platforms` and only its own wheels;
  4. check each zip: its wheels, read from their tags, are exactly its platform's for both
     Pythons; and print each zip's size and wheels, and the time taken.

numpy is never bundled: Blender ships it. The wheels need nothing else at run time (scipy,
OpenEXR, embreex and numba depend only on numpy and llvmlite; embreex's wheel carries libembree4
and libtbb, llvmlite its own LLVM). Without numba the fit runs its numpy kernel (docs/building.md
gives the measured cost). Runs from a clean clone with the venv's Python (`make extension`);
needs the package index unless --offline.
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

try:
    from packaging.markers import Marker
except ImportError:  # pragma: no cover - pip always carries it
    from pip._vendor.packaging.markers import Marker

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "blender_manifest.toml"
REQUIREMENTS = ROOT / "requirements.txt"
WHEELS_DIR = ROOT / "wheels"

# What the extension bundles, as spelled in requirements.txt.
BUNDLED = ("scipy", "OpenEXR", "embreex", "numba", "llvmlite")
# Bundled where requirements.txt pins them for the platform; absent, the fit runs its numpy kernel.
OPTIONAL = ("numba", "llvmlite")
# Python versions of the Blender releases we support (Blender 4.2-5.0: 3.11; 5.1+: 3.13).
PYTHONS = ("3.11", "3.13")


@dataclass(frozen=True)
class Target:
    """A Blender platform: its marker environment and the wheel platform tags that run on it."""
    sys_platform: str
    machine: str
    os_name: str
    pip_tags: tuple[str, ...]  # passed to pip download --platform, best first

    def markers(self, py: str) -> dict[str, str]:
        system = {"linux": "Linux", "win32": "Windows", "darwin": "Darwin"}[self.sys_platform]
        return {"sys_platform": self.sys_platform, "platform_machine": self.machine, "os_name": self.os_name,
                "platform_system": system, "python_version": py, "python_full_version": py + ".0",
                "implementation_name": "cpython", "platform_python_implementation": "CPython"}


def _macos_tags(arch: str, newest: int) -> tuple[str, ...]:
    """macOS wheel tags for `arch` from macOS `newest`.0 down to 10.9, then universal2."""
    versions = [(v, 0) for v in range(newest, 10, -1)] + [(10, m) for m in range(16, 8, -1)]
    if arch == "arm64":
        versions = [v for v in versions if v >= (11, 0)]
    return (tuple(f"macosx_{a}_{b}_{arch}" for a, b in versions)
            + tuple(f"macosx_{a}_{b}_universal2" for a, b in versions))


# The newest macOS a bundled wheel may require: embreex 4.4 publishes only macosx_13_0 wheels,
# so FaceLight on a Mac needs macOS 13 (Ventura) or newer; wheels built for 14+ are not taken.
MACOS_NEWEST = 13
# Blender platform -> target. Blender itself needs glibc >= 2.28 since 4.2, so manylinux_2_28
# wheels are fine.
PLATFORMS = {
    "linux-x64": Target("linux", "x86_64", "posix",
                        ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64",
                         "manylinux2014_x86_64")),
    "windows-x64": Target("win32", "AMD64", "nt", ("win_amd64",)),
    "macos-arm64": Target("darwin", "arm64", "posix", _macos_tags("arm64", MACOS_NEWEST)),
    "macos-x64": Target("darwin", "x86_64", "posix", _macos_tags("x86_64", MACOS_NEWEST)),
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


def read_pins(platform: str, py: str, path: Path = REQUIREMENTS) -> dict[str, str]:
    """{name: version} of the bundled libraries that requirements.txt pins for `platform` and
    Python `py`: a line's environment marker (after ';') is evaluated for that target, so a
    platform may get another numba, or none (OPTIONAL only)."""
    env = PLATFORMS[platform].markers(py)
    pins: dict[str, str] = {}
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        m = re.match(r"^([A-Za-z0-9_.\-]+)(\[[^\]]*\])?\s*==\s*([^\s;]+)\s*(?:;(.*))?$", line)
        if not m or canonical(m.group(1)) not in {canonical(b) for b in BUNDLED}:
            continue
        try:
            applies = Marker(m.group(4)).evaluate(env) if m.group(4) else True
        except Exception as err:  # noqa: BLE001 - packaging's InvalidMarker and friends
            die(f"{path.name}:{n}: bad environment marker {m.group(4).strip()!r}: {err}")
        if applies:
            name = canonical(m.group(1))
            if name in pins and pins[name] != m.group(3):
                die(f"{path.name}:{n}: {m.group(1)} is pinned twice for {platform} cp{py.replace('.', '')}")
            pins[name] = m.group(3)
    got = {b: pins[canonical(b)] for b in BUNDLED if canonical(b) in pins}
    missing = [b for b in BUNDLED if b not in got and b not in OPTIONAL]
    if missing:
        die(f"{path.name} has no '==' pin for {', '.join(missing)} on {platform} cp{py.replace('.', '')}")
    if ("numba" in got) != ("llvmlite" in got):
        die(f"{path.name}: numba and llvmlite must both be pinned, or neither, on {platform} cp{py}")
    return got


def wanted() -> list[tuple[str, str, str, str]]:
    """Every (platform, python, name, version) the zips bundle."""
    return [(platform, py, name, version) for platform in PLATFORMS for py in PYTHONS
            for name, version in read_pins(platform, py).items()]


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


def parse_wheel(filename: str) -> tuple[str, str, set[str], set[str], set[str]] | None:
    """(name, version, python tags, abi tags, platform tags) of a wheel file name, or None."""
    if not filename.endswith(".whl"):
        return None
    parts = filename[:-4].split("-")
    if len(parts) not in (5, 6):
        return None
    return (canonical(parts[0]), parts[1], set(parts[-3].split(".")), set(parts[-2].split(".")),
            set(parts[-1].split(".")))


def wheel_platforms(filename: str) -> set[str]:
    """The Blender platforms a wheel runs on, from its platform tags: only tags in a target's
    list count, so a macOS 14 or manylinux_2_34 wheel runs on none of them."""
    parsed = parse_wheel(filename)
    if parsed is None:
        return set()
    tags = parsed[4]
    return {p for p, t in PLATFORMS.items() if tags & set(t.pip_tags) or "any" in tags}


def wheel_matches(filename: str, name: str, version: str, py: str, platform: str) -> bool:
    parsed = parse_wheel(filename)
    if parsed is None:
        return False
    dist, ver, pytags, abitags, _ = parsed
    cp = "cp" + py.replace(".", "")
    return (dist == canonical(name) and ver == version and cp in pytags
            and bool(abitags & {cp, "abi3", "none"}) and platform in wheel_platforms(filename))


def _rank(filename: str, platform: str) -> int:
    """Where a wheel's best tag stands in the target's list (lower is better, as pip chooses)."""
    tags = parse_wheel(filename)[4]
    order = PLATFORMS[platform].pip_tags
    return min(order.index(t) for t in tags if t in order)


def cached_wheel(name: str, version: str, py: str, platform: str) -> Path | None:
    hits = [p for p in WHEELS_DIR.glob("*.whl") if wheel_matches(p.name, name, version, py, platform)]
    return min(hits, key=lambda p: (_rank(p.name, platform), p.name)) if hits else None


def pip_download(name: str, version: str, py: str, platform: str) -> Path:
    WHEELS_DIR.mkdir(exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".download-", dir=WHEELS_DIR))
    try:
        cmd = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check", "-q",
               "--only-binary=:all:", "--no-deps", "--implementation", "cp",
               "--python-version", py, "--abi", "cp" + py.replace(".", ""), "--abi", "abi3", "--abi", "none",
               *[a for tag in PLATFORMS[platform].pip_tags for a in ("--platform", tag)],
               "-d", str(tmp), f"{name}=={version}"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        noise = "is ignored: it is neither"
        err = "\n".join(line for line in (r.stdout + r.stderr).splitlines() if noise not in line)
        if r.returncode != 0:
            die(f"pip download {name}=={version} for cp{py.replace('.', '')} {platform} failed:\n{err}")
        got = [p for p in tmp.glob("*.whl") if wheel_matches(p.name, name, version, py, platform)]
        if len(got) != 1:
            die(f"pip download {name}=={version} cp{py} {platform} gave {[p.name for p in tmp.iterdir()]}")
        dst = WHEELS_DIR / got[0].name
        os.replace(got[0], dst)  # atomic: a concurrent build never sees half a wheel
        return dst
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def fetch_wheels(offline: bool) -> dict[str, list[Path]]:
    """{platform: its wheels}, from the cache or downloaded."""
    by_platform: dict[str, list[Path]] = {p: [] for p in PLATFORMS}
    for platform, py, name, version in wanted():
        w = cached_wheel(name, version, py, platform)
        if w is None:
            if offline:
                die(f"--offline: no cached wheel for {name}=={version} cp{py} {platform} in wheels/")
            t = time.monotonic()
            w = pip_download(name, version, py, platform)
            log(f"downloaded {w.name} ({time.monotonic() - t:.1f} s)")
        by_platform[platform].append(w)
    return by_platform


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


def zip_report(path: Path, platform: str, want: list[Path]) -> dict:
    """Check one built zip: its generated manifest names only `platform`, and its wheels are
    exactly `want`, each one for `platform` by its tags. Returns its size and wheels."""
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
        manifest = tomllib.loads(z.read("blender_manifest.toml").decode())
    generated = manifest.get("build", {}).get("generated", {})
    if generated.get("platforms") != [platform]:
        die(f"{path.name}: its manifest's [build.generated] platforms is {generated.get('platforms')}, "
            f"not [{platform!r}]")
    wheels = sorted(Path(n).name for n in names if n.endswith(".whl"))
    if wheels != sorted(w.name for w in want):
        die(f"{path.name}: holds wheels {wheels}, expected {sorted(w.name for w in want)}")
    foreign = [w for w in wheels if platform not in wheel_platforms(w)]
    if foreign:
        die(f"{path.name}: wheels for another platform: {foreign}")
    return {"zip": path.name, "bytes": path.stat().st_size, "wheels": wheels,
            "numba": any(parse_wheel(w)[0] == "numba" for w in wheels)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="dist", help="output folder for the zips (default: dist)")
    ap.add_argument("--offline", action="store_true", help="use only wheels already in wheels/")
    ap.add_argument("--check", action="store_true",
                    help="only check that blender_manifest.toml lists exactly the pinned wheels; exit 1 if not")
    ap.add_argument("--wheels-only", action="store_true",
                    help="download wheels and update the manifest, do not build")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    text = MANIFEST.read_text()
    declared = tomllib.loads(text).get("platforms")
    if declared != list(PLATFORMS):
        die(f"{MANIFEST.name}: platforms = {declared}, but this builder bundles wheels for {list(PLATFORMS)}")

    if args.check:
        want = sorted(f'"./wheels/{n}"' for n in expected_wheel_names())
        m = WHEELS_BLOCK.search(text)
        have = sorted(re.findall(r'"[^"]+"', m.group(0))) if m else []
        if have != want:
            die("blender_manifest.toml wheels are out of date with requirements.txt; run `make extension`\n"
                f"  have: {have}\n  want: {want}")
        log("manifest wheel list matches requirements.txt")
        return 0

    by_platform = fetch_wheels(args.offline)
    wheels = sorted({w for ws in by_platform.values() for w in ws}, key=lambda p: p.name)
    for platform, ws in by_platform.items():
        log(f"{platform}: {len(ws)} wheels, {mib(sum(w.stat().st_size for w in ws))}")
        for w in sorted(ws, key=lambda p: p.name):
            log(f"  {w.name:<90} {mib(w.stat().st_size):>10}")
    stale = sorted(p.name for p in WHEELS_DIR.glob("*.whl") if p not in wheels)
    if stale:
        log(f"not bundled (stale, left in wheels/): {', '.join(stale)}")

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
    report = blender_ext(script, tags, "build", "--source-dir", str(ROOT), "--output-dir", str(out),
                         "--split-platforms")
    t_build = time.monotonic() - t1
    meta = tomllib.loads(text)
    summary = {}
    for platform in PLATFORMS:
        z = out / f"{meta['id']}-{meta['version']}-{platform.replace('-', '_')}.zip"
        if not z.is_file():
            die(f"the builder made no {z.name}:\n{report}")
        blender_ext(script, tags, "validate", str(z))
        summary[platform] = zip_report(z, platform, by_platform[platform])
        log(f"built {z} ({mib(summary[platform]['bytes'])}, {len(summary[platform]['wheels'])} wheels"
            f"{'' if summary[platform]['numba'] else ', no numba: the numpy kernel'}); validated")
    unsplit = out / f"{meta['id']}-{meta['version']}.zip"
    if unsplit.exists():
        log(f"note: {unsplit.name} is an older single-platform build, not rebuilt (pick a platform's zip)")
    write_atomic(out / "extensions.json", json.dumps(
        {"version": meta["version"], "pythons": list(PYTHONS), "platforms": summary}, indent=1) + "\n")
    log(f"time: wheels {t_wheels:.1f} s, build {t_build:.1f} s, total {time.monotonic() - t0:.1f} s")
    return 0


def expected_wheel_names() -> list[str]:
    """Every pinned wheel's cached file name (for --check); fails when one is not cached."""
    names = set()
    for platform, py, name, version in wanted():
        w = cached_wheel(name, version, py, platform) if WHEELS_DIR.is_dir() else None
        if w is None:
            die(f"--check needs the wheels in wheels/ (run `make extension`): "
                f"{name}=={version} cp{py} {platform} missing")
        names.add(w.name)
    return sorted(names)


if __name__ == "__main__":
    sys.exit(main())
