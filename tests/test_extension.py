"""The Blender extension packages: manifest, one zip per platform, install into the bpy module.

* Blender's own validator (`blender_ext.py validate`, shipped in the bpy module, with the tag list
  that `blender --command extension` uses) accepts the repository's manifest and every zip.
* The manifest declares linux-x64, windows-x64, macos-arm64 and macos-x64, and lists for each of
  them and each Python (cp311, cp313) exactly the scipy / OpenEXR / embreex / numba / llvmlite
  wheels that requirements.txt pins there (its environment markers give macos-x64 another numba).
  Platforms are read from the wheels' own tags, here, not with the builder's code.
* `tools/build_extension.py --offline` builds the four zips (once per session, into a temporary
  folder) from the wheels cached in wheels/. Each zip holds the add-on code and exactly its own
  platform's wheels for both Pythons, none of another platform's, and a generated manifest naming
  only its platform; no tests, docs, tools, venv or caches. The tests never download the wheels
  (~630 MB for the four platforms): without them in wheels/ the zips' tests skip, saying to run
  `make extension` first (.ci/run runs them after its `make extension` step).
* The Linux zip installs with `extensions.package_install_files(repo='user_default',
  enable_on_install=True)` in a child bpy-module Python whose BLENDER_USER_RESOURCES (honoured by
  the bpy module when set before `import bpy`) and HOME point into a temporary folder, so
  ~/.config/blender is never touched; `bl_ext.user_default.facelight` registers its operators,
  the wheels unpack, numba caches the kernel in the extension's user folder, and the core's
  OpenEXR clash detection agrees with the probes. The child runs tools/blender_real_smoke.py
  --install-only, the same script .ci/run runs in the real Blender 4.3.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "tools"
BUNDLED = {"scipy", "openexr", "embreex", "numba", "llvmlite"}
PYTHON_TAGS = {"cp311", "cp313"}
PLATFORMS = ("linux-x64", "windows-x64", "macos-arm64", "macos-x64")
# operators the installed extension must register
REQUIRED_OPERATORS = {"import_capture"}


def _load_build_tool():
    spec = importlib.util.spec_from_file_location("build_extension", TOOLS / "build_extension.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


build_tool = _load_build_tool()


def tag_platforms(wheel: str) -> set[str]:
    """The Blender platforms a wheel's platform tags name (PEP 425), read here independently of
    the builder: manylinux/musllinux x86_64, win_amd64, macosx_*_arm64 / _x86_64 / _universal2."""
    platforms = set()
    for tag in Path(wheel).name[:-4].split("-")[-1].split("."):
        if re.fullmatch(r"(many|musl)linux(_\d+_\d+|1|2010|2014)_x86_64|linux_x86_64", tag):
            platforms.add("linux-x64")
        elif tag == "win_amd64":
            platforms.add("windows-x64")
        elif m := re.fullmatch(r"macosx_(\d+)_(\d+)_(arm64|x86_64|universal2)", tag):
            arch = m.group(3)
            platforms |= {"macos-arm64", "macos-x64"} if arch == "universal2" else \
                {"macos-arm64" if arch == "arm64" else "macos-x64"}
        elif tag == "any":
            platforms |= set(PLATFORMS)
    return platforms


@pytest.fixture(scope="session")
def manifest() -> dict:
    return tomllib.loads((ROOT / "blender_manifest.toml").read_text())


def uncached_wheels() -> list[str]:
    """The pinned wheels that are not in wheels/ (those building the zips would download)."""
    return [f"{name}=={version} cp{py.replace('.', '')} {platform}"
            for platform, py, name, version in build_tool.wanted()
            if build_tool.cached_wheel(name, version, py, platform) is None]


@pytest.fixture(scope="session")
def built_zips(tmp_path_factory, manifest) -> dict[str, Path]:
    """{platform: zip}, built from the cached wheels only; skipped (not downloaded) when some are missing."""
    missing = uncached_wheels()
    if missing:
        pytest.skip(f"{len(missing)} pinned wheels not in wheels/ (e.g. {missing[0]}): run `make extension` "
                    "once (downloads ~630 MB into wheels/), then the zips' tests run")
    out = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, str(TOOLS / "build_extension.py"), "--offline", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, f"build_extension.py failed:\n{r.stdout}\n{r.stderr}"
    zips = {p: out / f"facelight-{manifest['version']}-{p.replace('-', '_')}.zip" for p in PLATFORMS}
    assert all(z.is_file() for z in zips.values()), (sorted(out.iterdir()), r.stdout)
    assert sorted(out.glob("*.zip")) == sorted(zips.values()), "the builder made other zips too"
    return zips


def _wheel_key(name: str) -> tuple[str, str, str]:
    dist, ver, pytag = Path(name).name.split("-")[:3]
    return dist.lower(), ver, pytag


def _pins(platform: str, py: str) -> dict[str, str]:
    return {k.lower(): v for k, v in build_tool.read_pins(platform, "3." + py[3:]).items()}


def test_manifest_passes_blender_validator():
    script, tags = build_tool.find_blender_ext()
    cmd = [sys.executable, str(script), "validate"]
    if tags is not None:
        cmd.append(f"--valid-tags={tags}")
    r = subprocess.run([*cmd, str(ROOT)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_manifest_fields(manifest):
    assert manifest["schema_version"] == "1.0.0"
    assert manifest["id"] == "facelight"
    assert manifest["name"] == "FaceLight"
    assert re.fullmatch(r"\d+\.\d+\.\d+", manifest["version"])
    assert manifest["type"] == "add-on"
    assert manifest["license"] == ["SPDX:GPL-3.0-or-later"]
    assert manifest["blender_version_min"] == "4.2.0"
    assert manifest["platforms"] == list(PLATFORMS)
    for text in (manifest["tagline"], *manifest["permissions"].values()):
        assert len(text) <= 64 and text[-1].isalnum(), text
    assert set(manifest["permissions"]) == {"files"}
    assert "paths_exclude_pattern" in manifest["build"] and "paths" not in manifest["build"]


def test_manifest_lists_the_pinned_wheels(manifest):
    """For every platform and Python exactly one wheel of each bundled library, at the version
    requirements.txt pins there, its platform read from its tags; sorted; no numpy."""
    wheels = manifest["wheels"]
    assert wheels == sorted(wheels) and len(set(wheels)) == len(wheels)
    assert all(w.startswith("./wheels/") and w.endswith(".whl") for w in wheels)
    assert not any(_wheel_key(w)[0] == "numpy" for w in wheels)
    assert all(tag_platforms(w) for w in wheels), [w for w in wheels if not tag_platforms(w)]
    for platform in PLATFORMS:
        for py in PYTHON_TAGS:
            mine = [_wheel_key(w) for w in wheels if platform in tag_platforms(w) and _wheel_key(w)[2] == py]
            assert sorted(mine) == sorted((d, v, py) for d, v in _pins(platform, py).items()), \
                f"blender_manifest.toml is stale for {platform} {py}: run `make extension`"
            assert {d for d, _, _ in mine} == BUNDLED, (platform, py, mine)


def test_requirements_markers_give_each_platform_its_numba():
    """numba 0.63+ has no macOS x86_64 wheels: the markers give macos-x64 numba 0.62.1 (with its
    llvmlite) and every other platform the venv's numba; the venv itself is linux-x64."""
    from importlib.metadata import version

    for py in ("3.11", "3.13"):
        pins = {p: build_tool.read_pins(p, py) for p in PLATFORMS}
        assert pins["linux-x64"]["numba"] == version("numba") and pins["linux-x64"]["llvmlite"] == version("llvmlite")
        assert pins["windows-x64"] == pins["linux-x64"] == pins["macos-arm64"]
        assert pins["macos-x64"]["numba"] == "0.62.1" and pins["macos-x64"]["llvmlite"] == "0.45.1"
        assert {k: v for k, v in pins["macos-x64"].items() if k not in ("numba", "llvmlite")} == \
            {k: v for k, v in pins["linux-x64"].items() if k not in ("numba", "llvmlite")}


@pytest.mark.parametrize("platform", PLATFORMS)
def test_zip_contents(built_zips, manifest, platform):
    z = zipfile.ZipFile(built_zips[platform])
    names = z.namelist()
    top = {n.split("/", 1)[0] for n in names}
    for banned in ("tests", "docs", "tools", ".venv", ".ci", ".git", "dist", "build", ".gitignore",
                   ".pytest_cache", "Makefile", "requirements.txt"):
        assert banned not in top, f"{banned} is in the zip"
    assert not [n for n in names if "__pycache__" in n or n.endswith((".pyc", ".blend1", ".nbi", ".nbc"))]
    assert not [n for n in names if n.startswith("sample_scenes/") and n.count("/") > 1]
    for needed in ("__init__.py", "blender_manifest.toml", "facelight_addon/__init__.py"):
        assert needed in names
    zipped = sorted(n for n in names if n.endswith(".whl"))
    # exactly this platform's wheels of the manifest, for both Pythons, and none of another platform
    assert ["./" + n for n in zipped] == [w for w in manifest["wheels"] if platform in tag_platforms(w)]
    assert all(platform in tag_platforms(n) for n in zipped)
    assert {_wheel_key(n)[2] for n in zipped} == PYTHON_TAGS
    for py in PYTHON_TAGS:
        assert {_wheel_key(n)[0] for n in zipped if _wheel_key(n)[2] == py} == BUNDLED
    generated = tomllib.loads(z.read("blender_manifest.toml").decode())["build"]["generated"]
    assert generated["platforms"] == [platform]
    assert sorted(generated["wheels"]) == ["./" + n for n in zipped]


@pytest.mark.parametrize("platform", PLATFORMS)
def test_zip_passes_blender_validator(built_zips, platform):
    script, tags = build_tool.find_blender_ext()
    cmd = [sys.executable, str(script), "validate", str(built_zips[platform])]
    if tags is not None:
        cmd.insert(3, f"--valid-tags={tags}")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.slow
def test_linux_zip_installs_and_registers_in_bpy(built_zips, tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    env = dict(os.environ, HOME=str(home))
    env.pop("BLENDER_USER_RESOURCES", None)  # the script sets its own
    r = subprocess.run([sys.executable, str(TOOLS / "blender_real_smoke.py"), "--", str(built_zips["linux-x64"]),
                        str(tmp_path / "work"), "--install-only", "--strict-openexr"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    log = r.stdout + r.stderr
    assert r.returncode == 0, log
    assert "smoke [" in log and "] OK" in log, log
    ops = set(re.search(r"^SMOKE_OPERATORS=(.*)$", r.stdout, re.M).group(1).split(","))
    assert REQUIRED_OPERATORS <= ops, f"registered: {sorted(ops)}\n{log}"
    modules = dict(m.split(":", 1) for m in re.findall(r"^SMOKE_MODULE=(\S+)$", r.stdout, re.M))
    assert {"scipy", "OpenEXR", "embreex", "numpy"} <= set(modules), log
    user = tmp_path / "work" / "user" / "extensions"
    assert (user / "user_default" / "facelight" / "blender_manifest.toml").is_file()
    site = user / ".local" / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    for pkg in ("scipy", "embreex"):
        assert (site / pkg).is_dir(), f"{pkg} wheel not unpacked in {site}"
    assert list(site.glob("OpenEXR*.so")), f"OpenEXR wheel not unpacked in {site}"
    # numba's cache in the extension's user folder; the core's OpenEXR detection agrees with the probes
    cache = re.search(r"^SMOKE_NUMBA_CACHE=(.*)$", r.stdout, re.M)
    assert cache and Path(cache.group(1)).is_relative_to(tmp_path / "work" / "user"), log
    assert re.search(r"^SMOKE_OPENEXR_CLASH=no$", r.stdout, re.M), log
    # the user's own Blender folders stay untouched
    assert not (home / ".config" / "blender").exists()


@pytest.mark.slow
def test_a_zip_for_another_platform_is_refused_at_install(built_zips, tmp_path):
    """Blender reads the zip's generated `platforms`: the Windows zip on this Linux machine is
    refused with Blender's own message and installs nothing (so a wrong pick never half-works)."""
    env = dict(os.environ, HOME=str(tmp_path / "home"), BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    code = ("import bpy, os; bpy.ops.extensions.package_install_files(filepath=%r, repo='user_default', "
            "enable_on_install=True); d = bpy.utils.user_resource('EXTENSIONS', path='user_default'); "
            "names = os.listdir(d) if os.path.isdir(d) else []; "
            "print('INSTALLED', sorted(n for n in names if not n.startswith('.'))); os._exit(0)")
    r = subprocess.run([sys.executable, "-c", code % str(built_zips["windows-x64"])], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    log = r.stdout + r.stderr
    assert "This platform (linux-x64) isn't one of (windows-x64)" in log, log
    assert "INSTALLED []" in log and not (tmp_path / "user" / "extensions" / "user_default" / "facelight").exists(), log
