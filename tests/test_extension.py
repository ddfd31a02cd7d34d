"""The Blender extension package: manifest, built zip, install into the bpy module.

* Blender's own validator (`blender_ext.py validate`, shipped in the bpy module, with the tag list
  that `blender --command extension` uses) accepts the repository's manifest.
* The manifest lists exactly the pinned scipy / OpenEXR / embreex / numba / llvmlite wheels for
  cp311 and cp313.
* `tools/build_extension.py --offline` builds the zip (once per session, into a temporary
  folder) from the wheels cached in wheels/, and the zip holds the add-on code and the wheels but
  no tests, docs, tools, venv or caches. The tests never download the wheels (~230 MB): without
  them in wheels/ the zip's tests skip, saying to run `make extension` first (.ci/run runs them
  after its `make extension` step).
* The zip installs with `extensions.package_install_files(repo='user_default',
  enable_on_install=True)` in a child bpy-module Python whose BLENDER_USER_RESOURCES (honoured by
  the bpy module when set before `import bpy`) and HOME point into a temporary folder, so
  ~/.config/blender is never touched; `bl_ext.user_default.facelight` registers its operators and
  the wheels unpack. The child runs tools/blender_real_smoke.py --install-only, the same script
  .ci/run runs in the real Blender 4.3.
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
# operators the installed extension must register
REQUIRED_OPERATORS = {"import_capture"}


def _load_build_tool():
    spec = importlib.util.spec_from_file_location("build_extension", TOOLS / "build_extension.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


build_tool = _load_build_tool()


@pytest.fixture(scope="session")
def manifest() -> dict:
    return tomllib.loads((ROOT / "blender_manifest.toml").read_text())


def uncached_wheels() -> list[str]:
    """The pinned wheels that are not in wheels/ (those building the zip would download)."""
    pins = build_tool.read_pins()
    return [f"{name}=={pins[name]} cp{py.replace('.', '')} {platform}"
            for platform in build_tool.PLATFORMS for name in build_tool.BUNDLED for py in build_tool.PYTHONS
            if build_tool.cached_wheel(name, pins[name], py, platform) is None]


@pytest.fixture(scope="session")
def built_zip(tmp_path_factory) -> Path:
    """The zip, built from the cached wheels only; skipped (not downloaded) when some are missing."""
    missing = uncached_wheels()
    if missing:
        pytest.skip(f"{len(missing)} pinned wheels not in wheels/ (e.g. {missing[0]}): run `make extension` "
                    "once (downloads ~230 MB into wheels/), then the zip's tests run")
    out = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, str(TOOLS / "build_extension.py"), "--offline", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, f"build_extension.py failed:\n{r.stdout}\n{r.stderr}"
    zips = sorted(out.glob("facelight-*.zip"))
    assert len(zips) == 1, (zips, r.stdout)
    return zips[0]


def _wheel_key(name: str) -> tuple[str, str, str]:
    dist, ver, pytag = Path(name).name.split("-")[:3]
    return dist.lower(), ver, pytag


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
    assert manifest["platforms"] == ["linux-x64"]
    for text in (manifest["tagline"], *manifest["permissions"].values()):
        assert len(text) <= 64 and text[-1].isalnum(), text
    assert set(manifest["permissions"]) == {"files"}
    assert "paths_exclude_pattern" in manifest["build"] and "paths" not in manifest["build"]


def test_manifest_lists_the_pinned_wheels(manifest):
    """Exactly scipy, OpenEXR, embreex, numba, llvmlite at the requirements.txt pins, cp311 + cp313,
    sorted, no numpy."""
    pins = {k.lower(): v for k, v in build_tool.read_pins().items()}
    wheels = manifest["wheels"]
    assert wheels == sorted(wheels)
    assert all(w.startswith("./wheels/") and w.endswith(".whl") for w in wheels)
    keys = {_wheel_key(w) for w in wheels}
    assert len(keys) == len(wheels)
    want = {(dist, pins[dist], py) for dist in BUNDLED for py in PYTHON_TAGS}
    assert keys == want, "blender_manifest.toml is stale: run `make extension`"
    assert not any(_wheel_key(w)[0] == "numpy" for w in wheels)
    assert all("x86_64" in w for w in wheels)


def test_zip_contents(built_zip, manifest):
    names = zipfile.ZipFile(built_zip).namelist()
    top = {n.split("/", 1)[0] for n in names}
    for banned in ("tests", "docs", "tools", ".venv", ".ci", ".git", "dist", "build", ".gitignore",
                   ".pytest_cache", "Makefile", "requirements.txt"):
        assert banned not in top, f"{banned} is in the zip"
    assert not [n for n in names if "__pycache__" in n or n.endswith((".pyc", ".blend1"))]
    assert not [n for n in names if n.startswith("sample_scenes/") and n.count("/") > 1]
    for needed in ("__init__.py", "blender_manifest.toml", "facelight_addon/__init__.py"):
        assert needed in names
    zipped_wheels = sorted(n for n in names if n.endswith(".whl"))
    assert ["./" + n for n in zipped_wheels] == manifest["wheels"]
    assert {_wheel_key(n)[2] for n in zipped_wheels} == PYTHON_TAGS
    assert {_wheel_key(n)[0] for n in zipped_wheels} == BUNDLED


def test_zip_passes_blender_validator(built_zip):
    script, tags = build_tool.find_blender_ext()
    cmd = [sys.executable, str(script), "validate", str(built_zip)]
    if tags is not None:
        cmd.insert(3, f"--valid-tags={tags}")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.slow
def test_zip_installs_and_registers_in_bpy(built_zip, tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    env = dict(os.environ, HOME=str(home))
    env.pop("BLENDER_USER_RESOURCES", None)  # the script sets its own
    r = subprocess.run([sys.executable, str(TOOLS / "blender_real_smoke.py"), "--", str(built_zip),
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
    # the user's own Blender folders stay untouched
    assert not (home / ".config" / "blender").exists()
