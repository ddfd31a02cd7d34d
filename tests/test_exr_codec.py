"""facelight_addon.io.exr_codec (the built-in numpy + zlib OpenEXR codec) against the OpenEXR binding,
the backend switch of facelight_addon.io.exr, bad files, and the codec inside a real Blender 4.3."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

OpenEXR = pytest.importorskip("OpenEXR")

from facelight_addon.base.errors import FaceLightError  # noqa: E402
from facelight_addon.io import (
    exr,
    exr_codec,  # noqa: E402
)

ROOT = Path(__file__).resolve().parents[1]
BINDING_COMPRESSIONS = ["NONE", "RLE", "ZIPS", "ZIP", "PIZ"]   # lossless: read bit-exact
LONG = "ViewLayer.SomeRatherLongPassName.Combined.R"           # > 31 bytes: long-names flag
CHANNEL_SETS = {
    "Y": ["Y"], "RGB": ["R", "G", "B"], "RGBA": ["R", "G", "B", "A"],
    "other": ["depth", "id.x", "ViewLayer.Combined.R", "a", LONG],
}


def _enum(name):
    return getattr(OpenEXR, "NO_COMPRESSION" if name == "NONE" else f"{name}_COMPRESSION")


def planes_for(names, shape, dtype, seed=0, kind="random"):
    rng = np.random.default_rng(seed)
    out = {}
    for i, n in enumerate(names):
        if dtype == np.uint32:
            a = rng.integers(0, 2 ** 32, shape, dtype=np.uint64).astype(np.uint32)
        elif kind == "smooth":   # compresses: exercises long runs, the Huffman table, wavelet
            y, x = np.mgrid[0:shape[0], 0:shape[1]]
            a = (np.sin(x / 7.0 + i) * np.cos(y / 5.0) + 2.0).astype(dtype)
        else:                    # random bits, including NaN/inf patterns: the codec is bit-exact
            bits = rng.integers(0, 2 ** (8 * np.dtype(dtype).itemsize), shape, dtype=np.uint64)
            a = bits.astype(np.uint16 if dtype == np.float16 else np.uint32).view(dtype)
        a.flat[: min(a.size, shape[1] * 2)] = a.flat[0]    # a flat stretch (runs for RLE)
        out[n] = np.ascontiguousarray(a)
    return out


def binding_write(path, planes, compression, **header):
    hdr = {"compression": _enum(compression), "type": OpenEXR.scanlineimage, **header}
    OpenEXR.File(hdr, dict(planes)).write(str(path))   # the binding replaces the dict's values


def binding_read(path):
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {n: np.asarray(c.pixels) for n, c in f.channels().items()}


def assert_bit_exact(got: dict, want: dict):
    assert sorted(got) == sorted(want)
    for n in want:
        assert got[n].dtype == want[n].dtype and got[n].shape == want[n].shape, n
        np.testing.assert_array_equal(got[n].view(np.uint8), want[n].view(np.uint8), err_msg=n)


def raises_fl(path, fn, *args, **kw) -> str:
    with pytest.raises(FaceLightError) as info:
        fn(*args, **kw)
    text = str(info.value)
    assert "\n" not in text and str(path) in text
    return text


# --- cross-checks with the binding ---------------------------------------------------------------

DTYPES = {"half": np.float16, "float": np.float32, "uint": np.uint32}


@pytest.mark.parametrize("compression", BINDING_COMPRESSIONS)
@pytest.mark.parametrize("dtype", ["half", "float", "uint"])
@pytest.mark.parametrize("chans", list(CHANNEL_SETS))
def test_binding_written_files_read_bit_exact(tmp_path, compression, dtype, chans):
    shapes = [(1, 1), (3, 5), (37, 70)]       # 37 rows: several ZIP/PIZ blocks plus a short one
    for i, shape in enumerate(shapes):
        for kind in ("random", "smooth"):
            planes = planes_for(CHANNEL_SETS[chans], shape, DTYPES[dtype], seed=i, kind=kind)
            p = tmp_path / f"{i}{kind}.exr"
            binding_write(p, planes, compression)
            assert_bit_exact(exr_codec.read(p), planes)


@pytest.mark.parametrize("compression", exr_codec.WRITE_COMPRESSIONS)
@pytest.mark.parametrize("dtype", ["half", "float", "uint"])
@pytest.mark.parametrize("chans", list(CHANNEL_SETS))
def test_builtin_written_files_read_bit_exact_by_binding(tmp_path, compression, dtype, chans):
    for i, shape in enumerate([(1, 1), (2, 9), (41, 33)]):
        for kind in ("random", "smooth"):
            planes = planes_for(CHANNEL_SETS[chans], shape, DTYPES[dtype], seed=10 + i, kind=kind)
            p = tmp_path / f"{i}{kind}.exr"
            exr_codec.write(p, planes, compression)
            assert_bit_exact(binding_read(p), planes)
            assert_bit_exact(exr_codec.read(p), planes)
            info = exr.exr_info(p)
            assert (info.width, info.height) == (shape[1], shape[0])
            assert info.compression == ("NO" if compression == "NONE" else compression)


def test_big_image_both_ways_and_deterministic(tmp_path):
    # over 1 MiB: the threaded zlib path; the same pixels must still give the same bytes
    planes = planes_for("RGB", (300, 257), np.float32, seed=3, kind="smooth")
    a, b = tmp_path / "a.exr", tmp_path / "b.exr"
    exr_codec.write(a, planes, "ZIP")
    exr_codec.write(b, {k: v.copy() for k, v in planes.items()}, "ZIP")
    assert a.read_bytes() == b.read_bytes()
    assert_bit_exact(binding_read(a), planes)
    for comp in ("ZIP", "PIZ"):
        binding_write(tmp_path / "c.exr", planes, comp)
        assert_bit_exact(exr_codec.read(tmp_path / "c.exr"), planes)


def test_line_order_decreasing_and_channel_subset(tmp_path):
    planes = planes_for("RGBA", (40, 13), np.float32, seed=5)
    p = tmp_path / "dec.exr"
    binding_write(p, planes, "ZIP", lineOrder=OpenEXR.DECREASING_Y)
    got = exr_codec.read(p, ["B", "R"])
    assert list(got) == ["B", "R"]
    assert_bit_exact(got, {"B": planes["B"], "R": planes["R"]})
    assert "missing channel Q" in raises_fl(p, exr_codec.read, p, ["Q"])


def test_compressed_chunk_stored_raw_when_smaller(tmp_path):
    # random floats do not compress: ZIP chunks are stored uncompressed (size == raw size)
    planes = planes_for("RGB", (20, 20), np.float32, seed=6)
    p = tmp_path / "raw.exr"
    exr_codec.write(p, planes, "ZIP")
    assert_bit_exact(binding_read(p), planes)
    binding_write(p, planes, "PIZ")
    assert_bit_exact(exr_codec.read(p), planes)


# --- unsupported files: clear one-line errors --------------------------------------------------

@pytest.mark.parametrize("compression", ["PXR24", "B44", "DWAA", "DWAB"])
def test_lossy_compressions_are_refused_clearly(tmp_path, compression):
    p = tmp_path / "lossy.exr"
    binding_write(p, planes_for("RGB", (8, 8), np.float16, kind="smooth"), compression)
    msg = raises_fl(p, exr_codec.read, p)
    assert f"compression {compression} is not supported by the built-in reader; re-save with ZIP" in msg


def test_tiled_is_refused_clearly(tmp_path):
    tiles = OpenEXR.TileDescription()
    tiles.xSize, tiles.ySize, tiles.mode = 16, 16, OpenEXR.ONE_LEVEL
    t = tmp_path / "tiled.exr"
    OpenEXR.File({"type": OpenEXR.tiledimage, "compression": OpenEXR.ZIP_COMPRESSION, "tiles": tiles},
                 {"Y": np.zeros((20, 20), np.float32)}).write(str(t))
    assert "tiled OpenEXR files are not supported by the built-in reader" in raises_fl(t, exr_codec.read, t)


@pytest.mark.parametrize("compression", ["NO", "ZIP", "ZIPS", "PIZ", "RLE"])
def test_multipart_parts_read_as_the_binding_reads_them(tmp_path, compression, monkeypatch):
    """Blender 5 writes a multilayer render as one scanline part per layer: the built-in codec
    reads each part (its own channels, size and data window) bit for bit as the binding does, and
    so do read_exr(part=NAME) and read_layers through the built-in backend."""
    rng = np.random.default_rng(7)
    mode = getattr(OpenEXR, f"{compression}_COMPRESSION")
    hdr = lambda: {"compression": mode, "type": OpenEXR.scanlineimage}  # noqa: E731
    layers = {"ViewLayer.Combined": ("RGBA", np.float32), "ViewLayer.Diffuse": ("RGB", np.float16),
              "ViewLayer.Depth": ("Z", np.float32)}  # Blender 5: a part per layer, its channels "LAYER.C"
    parts = {name: {f"{name}.{c}": rng.random((37, 21)).astype(dt) for c in cs} for name, (cs, dt) in layers.items()}
    m = tmp_path / "mp.exr"
    OpenEXR.File([OpenEXR.Part(hdr(), {k: v.copy() for k, v in chans.items()}, name)
                  for name, chans in parts.items()]).write(str(m))
    for i, (name, chans) in enumerate(parts.items()):
        got = exr_codec.read(m, part=i)
        assert sorted(got) == sorted(chans)
        for c, want in chans.items():
            np.testing.assert_array_equal(got[c], want)
            assert got[c].dtype == want.dtype
    assert "has 3 parts, no part 3" in raises_fl(m, exr_codec.read, m, part=3)
    monkeypatch.setenv(exr.BACKEND_ENV, "builtin")
    diffuse = np.stack([parts["ViewLayer.Diffuse"][f"ViewLayer.Diffuse.{c}"] for c in "RGB"], -1)
    np.testing.assert_array_equal(exr.read_exr(m, ["R", "G", "B"], part="ViewLayer.Diffuse", layer="ViewLayer.Diffuse"),
                                  diffuse.astype(np.float32))
    got = exr.read_layers(m, ["ViewLayer.Combined", "ViewLayer.Diffuse"], ("R", "G", "B"))
    np.testing.assert_array_equal(got["ViewLayer.Diffuse"], diffuse.astype(np.float32))
    np.testing.assert_array_equal(got["ViewLayer.Combined"],
                                  np.stack([parts["ViewLayer.Combined"][f"ViewLayer.Combined.{c}"] for c in "RGB"], -1))


def test_a_chunk_of_another_part_is_corruption(tmp_path):
    hdr = lambda: {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}  # noqa: E731
    m = tmp_path / "mp.exr"
    OpenEXR.File([OpenEXR.Part(hdr(), {"Y": np.zeros((3, 3), np.float32)}, "a"),
                  OpenEXR.Part(hdr(), {"Y": np.ones((3, 3), np.float32)}, "b")]).write(str(m))
    h = exr_codec.read_header(m.read_bytes(), m, part=1)
    d = bytearray(m.read_bytes())
    first = int(np.frombuffer(bytes(d), "<u8", count=1, offset=h.table_start)[0])
    d[first:first + 4] = (0).to_bytes(4, "little")  # part b's first chunk now claims to be part a's
    m.write_bytes(bytes(d))
    assert "belongs to part 0" in raises_fl(m, exr_codec.read, m, part=1)


def test_builtin_writer_refuses_what_it_cannot_write():
    with pytest.raises(ValueError, match="PIZ is not supported by the built-in writer"):
        exr_codec.encode({"Y": np.zeros((2, 2), np.float32)}, "PIZ")
    with pytest.raises(ValueError, match="dtype"):
        exr_codec.encode({"Y": np.zeros((2, 2), np.float64)}, "ZIP")


# --- truncated and corrupt files ----------------------------------------------------------------

@pytest.fixture(params=["NONE", "RLE", "ZIPS", "ZIP", "PIZ"])
def sample(request, tmp_path):
    p = tmp_path / f"s_{request.param}.exr"
    binding_write(p, planes_for("RGB", (40, 30), np.float16, seed=2, kind="smooth"), request.param)
    return p


def test_truncated_files_give_facelight_errors(tmp_path, sample):
    data = sample.read_bytes()
    p = tmp_path / "cut.exr"
    for keep in sorted({1, 4, 8, 20, 100, len(data) // 3, len(data) // 2, len(data) - 40,
                        len(data) - 1}):
        p.write_bytes(data[:keep])
        msg = raises_fl(p, exr_codec.read, p)
        assert any(w in msg for w in ("truncated", "not an OpenEXR", "not a readable", "corrupt")), msg


def test_corrupt_pixel_data_gives_facelight_errors_only(tmp_path, sample):
    """4 random bytes inside the chunks, 40 times: a one-line FaceLightError naming the file, or the
    file's own channels at its own size (the values may be wrong: flipped pixel bytes decode);
    never another exception."""
    data = sample.read_bytes()
    rng = np.random.default_rng(1)
    p = tmp_path / "bad.exr"
    start = len(data) - (len(data) - 400) // 2      # somewhere inside the chunks
    for _ in range(40):
        d = bytearray(data)
        k = int(rng.integers(start, len(d) - 4))
        d[k:k + 4] = rng.bytes(4)
        p.write_bytes(bytes(d))
        try:
            planes = exr_codec.read(p)
        except FaceLightError as e:
            assert "\n" not in str(e) and str(p) in str(e)
        else:
            assert {name: plane.shape for name, plane in planes.items()} == {c: (40, 30) for c in "RGB"}


def test_corrupt_header_and_offsets(tmp_path):
    p = tmp_path / "h.exr"
    good = tmp_path / "g.exr"
    exr_codec.write(good, {"Y": np.ones((5, 5), np.float32)}, "ZIP")
    data = good.read_bytes()
    p.write_bytes(b"\x89PNG" + data[4:])
    assert "not an OpenEXR" in raises_fl(p, exr_codec.read, p)
    h = exr_codec.read_header(data)
    d = bytearray(data)
    d[h.table_start:h.table_start + 8] = (10 ** 9).to_bytes(8, "little")   # offset past the end
    p.write_bytes(bytes(d))
    assert "truncated or incomplete" in raises_fl(p, exr_codec.read, p)
    d = bytearray(data)
    d[h.table_start:h.table_start + 8] = bytes(8)                          # never written
    p.write_bytes(bytes(d))
    assert "truncated or incomplete" in raises_fl(p, exr_codec.read, p)
    assert "not found" in raises_fl(tmp_path / "no.exr", exr_codec.read, tmp_path / "no.exr")


# --- the backend switch in facelight_addon.io.exr ----------------------------------------------------

def test_backend_env_variable(tmp_path, monkeypatch):
    a = np.random.default_rng(0).uniform(0, 3, (9, 11, 3)).astype(np.float32)
    monkeypatch.setenv(exr.BACKEND_ENV, "builtin")
    assert exr.backend() == "builtin"
    p1 = exr.write_exr(tmp_path / "builtin.exr", a)
    np.testing.assert_array_equal(exr.read_exr(p1), a)
    assert exr.exr_info(p1).compression == "ZIP"
    assert "not supported by the built-in writer" in raises_fl(
        tmp_path / "x.exr", exr.write_exr, tmp_path / "x.exr", a, compression="PIZ")
    monkeypatch.setenv(exr.BACKEND_ENV, "openexr")
    assert exr.backend() == "openexr"
    np.testing.assert_array_equal(exr.read_exr(p1), a)            # builtin -> binding
    p2 = exr.write_exr(tmp_path / "binding.exr", a, half=True, compression="PIZ")
    monkeypatch.setenv(exr.BACKEND_ENV, "builtin")
    np.testing.assert_array_equal(exr.read_exr(p2), a.astype(np.float16).astype(np.float32))
    # same messages for missing channels and NaN, whichever backend
    assert "missing channel A" in raises_fl(p1, exr.read_exr, p1, ["R", "A"])
    b = a.copy()
    b[2, 3, 1] = np.nan
    p3 = exr.write_exr(tmp_path / "nan.exr", b, allow_nonfinite=True)
    assert "row 2, col 3, channel G" in raises_fl(p3, exr.read_exr, p3)
    monkeypatch.setenv(exr.BACKEND_ENV, "fast")
    with pytest.raises(FaceLightError, match="not a backend"):
        exr.backend()
    monkeypatch.delenv(exr.BACKEND_ENV)
    assert exr.backend() == "openexr"


def test_builtin_backend_writes_deterministic_bytes(tmp_path, monkeypatch):
    monkeypatch.setenv(exr.BACKEND_ENV, "builtin")
    a = np.random.default_rng(4).uniform(0, 3, (70, 50, 3)).astype(np.float32)
    one = exr.write_exr(tmp_path / "one.exr", a).read_bytes()
    two = exr.write_exr(tmp_path / "sub" / "two.exr", a.copy()).read_bytes()
    assert one == two
    ids = np.arange(12, dtype=np.uint32).reshape(3, 4)
    p = exr.write_exr(tmp_path / "id.exr", ids, channels="id")
    np.testing.assert_array_equal(exr.read_exr(p, "id", dtype=None), ids)


def test_no_clash_in_plain_python_and_the_bpy_module(monkeypatch):
    """Python loads extension modules (the binding, the bpy module's libraries) RTLD_LOCAL: no
    OpenEXR core in the global symbol scope, so the binding is used."""
    monkeypatch.delenv(exr.BACKEND_ENV, raising=False)
    assert exr.loaded_openexr_core() is None and exr.openexr_clash() is None
    assert exr.backend() == "openexr" and exr.backend_reason().startswith("openexr: no other OpenEXR core")
    assert exr.loaded_openexr_core(platform="win32") is None  # a DLL's imports cannot be taken over


CLASH_SCRIPT = r"""
import ctypes, importlib.util, json, sys
import numpy as np
from facelight_addon.io import exr
# what a Blender that links OpenEXR does: an OpenEXR core in the global symbol scope. The binding's
# own library loaded RTLD_GLOBAL (not imported as a module) exports the real exr_* symbols.
ctypes.CDLL(importlib.util.find_spec("OpenEXR").origin, mode=ctypes.RTLD_GLOBAL)
res = {"loaded": exr.loaded_openexr_core(), "same_version_clash": exr.openexr_clash()}
exr._binding_version = lambda: "9.9.9"  # a binding of another version than the loaded core
res["clash"] = exr.openexr_clash()
res["backend"] = exr.backend()
p = exr.write_exr(sys.argv[1], np.ones((4, 5, 3), np.float32))
res["roundtrip"] = exr.read_exr(p).shape == (4, 5, 3) and exr.exr_info(p).compression == "ZIP"
res["binding_imported"] = "OpenEXR" in sys.modules
print(json.dumps(res))
"""


def test_a_loaded_openexr_core_of_another_version_is_found_by_symbol(tmp_path):
    """The clash is found by the exr_get_library_version symbol and its version, in a child
    process: the same version is no clash; another version selects the built-in codec, and the
    binding is then never imported."""
    env = {k: v for k, v in os.environ.items() if k != exr.BACKEND_ENV}
    env["PYTHONPATH"] = str(ROOT)
    out = subprocess.run([sys.executable, "-c", CLASH_SCRIPT, str(tmp_path / "b.exr")], env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.splitlines()[-1])
    from importlib.metadata import version

    assert res["loaded"] == version("OpenEXR")            # read through the symbol, 3.5.3
    assert res["same_version_clash"] is None
    assert "OpenEXR core 3.5.3" in res["clash"] and "9.9.9" in res["clash"]
    assert res["backend"] == "builtin" and res["roundtrip"] and not res["binding_imported"]


# --- the real Blender 4.3 -------------------------------------------------------------------------

BLENDER_SCRIPT = r'''
import json, os, sys
import bpy
import numpy as np
work = sys.argv[sys.argv.index("--") + 1]
sys.path.insert(0, os.path.join(work, "repo"))
from facelight_addon.io import exr
res = {"binary_path": bpy.app.binary_path, "version": bpy.app.version_string,
       "backend": exr.backend(), "backend_reason": exr.backend_reason(),
       "loaded_core": exr.loaded_openexr_core(), "openexr_imported": "OpenEXR" in sys.modules}
h, w = 13, 21
y, x = np.mgrid[0:h, 0:w]
rgba = np.stack([x / w, y / h, (x * y) % 7 / 7.0, np.ones((h, w))], -1).astype(np.float32)  # A = 1: no premultiply
rgba[0, 0, 0] = 12345.0            # top-left marker (row 0 = top)
p = exr.write_exr(os.path.join(work, "core.exr"), rgba)
res["core_roundtrip"] = bool(np.array_equal(exr.read_exr(p), rgba))
res["core_check"] = exr.check_image(p, expected_size=(w, h), channels=["R", "G", "B", "A"])
# Blender reads the core's file (its pixel rows start at the bottom)
img = bpy.data.images.load(str(p))
px = np.array(img.pixels[:], np.float32).reshape(h, w, 4)[::-1]
res["blender_reads_core"] = bool(np.array_equal(px, rgba))
# Blender writes: the default image save, and render-settings saves with each codec
src = bpy.data.images.new("src", w, h, float_buffer=True, alpha=True)
src.pixels.foreach_set(rgba[::-1].ravel())
src.update()
scene = bpy.context.scene
saved = {}
src.filepath_raw = os.path.join(work, "blender_default.exr")
src.file_format = "OPEN_EXR"
src.save()
saved["image.save default"] = src.filepath_raw
scene.render.image_settings.file_format = "OPEN_EXR"
res["render_default_codec"] = scene.render.image_settings.exr_codec
for codec in ("ZIP", "PIZ", "NONE", "RLE", "ZIPS"):
    for depth in ("32", "16"):
        scene.render.image_settings.exr_codec = codec
        scene.render.image_settings.color_depth = depth
        f = os.path.join(work, f"blender_{codec}_{depth}.exr")
        src.save_render(f, scene=scene)
        saved[f"save_render {codec} {depth}"] = f
res["files"] = {}
for label, f in saved.items():
    info = exr.exr_info(f)
    try:
        got = exr.read_exr(f)
        want = rgba if info.pixel_types["R"] == "float" else rgba.astype(np.float16).astype(np.float32)
        own = bpy.data.images.load(f)           # what Blender itself reads from the file
        theirs = np.array(own.pixels[:], np.float32).reshape(h, w, 4)[::-1]
        ok = {"same_as_blenders_read": bool(np.array_equal(got, theirs)),
              "close_to_pixels": bool(np.allclose(got, want, rtol=1e-5, atol=1e-7)),
              "max_diff_to_pixels": float(np.abs(got - want).max())}
    except Exception as e:
        ok = f"{type(e).__name__}: {e}"
    res["files"][label] = {"compression": info.compression, "type": info.pixel_types["R"], "ok": ok}
print("FACELIGHT_RESULT " + json.dumps(res), flush=True)
'''


def _blender_real():
    tool = Path(os.environ.get("FACELIGHT_BLENDER_REAL") or ROOT.parent / "shared" / "tools" / "blender-real")
    if not tool.is_file():
        pytest.skip(f"blender-real is not available ({tool})")
    if os.geteuid() != 0:
        pytest.skip("blender-real needs root (chroot)")
    chroot = Path(os.environ.get("BLENDER_REAL_ROOT", "/var/cache/blender-real/trixie"))
    if not (chroot / ".blender-real-ok").exists():
        pytest.skip(f"blender-real is not set up ({chroot}; run `blender-real setup`, ~5 min)")
    return tool


@pytest.mark.blender
def test_core_exr_module_inside_real_blender(tmp_path):
    tool = _blender_real()
    # blender-real shows only its current folder inside the chroot (and unmounts it on exit), so
    # the run gets its own folder with a copy of the core package rather than the shared checkout
    shutil.copytree(ROOT / "facelight_addon", tmp_path / "repo" / "facelight_addon",
                    ignore=shutil.ignore_patterns("__pycache__"))
    script = tmp_path / "exr_in_blender.py"
    script.write_text(BLENDER_SCRIPT)
    run = subprocess.run([str(tool), "blender", "--background", "--factory-startup",
                          "--python-exit-code", "1", "--python", str(script), "--", str(tmp_path)],
                         cwd=tmp_path, capture_output=True, text=True, timeout=600)
    lines = [l for l in run.stdout.splitlines() if l.startswith("FACELIGHT_RESULT ")]
    assert run.returncode == 0 and lines, (run.returncode, run.stdout[-3000:], run.stderr[-3000:])
    res = json.loads(lines[-1].split(" ", 1)[1])
    print(json.dumps(res, indent=1))
    assert res["binary_path"] and res["backend"] == "builtin" and not res["openexr_imported"]
    # found by symbol: Debian's Blender 4.3 links the system OpenEXR 3.1 (not the binding's 3.5)
    assert res["loaded_core"] and res["loaded_core"].startswith("3.") and res["loaded_core"] != "3.5.3", res
    assert "OpenEXR core" in res["backend_reason"], res
    assert res["core_roundtrip"] and res["core_check"] == [] and res["blender_reads_core"]
    assert res["render_default_codec"] == "ZIP"
    assert res["files"]["image.save default"]["compression"] == "NO"
    for label, r in res["files"].items():   # the core reads what Blender reads, bit for bit
        assert isinstance(r["ok"], dict) and r["ok"]["same_as_blenders_read"], (label, r)
        if label.startswith("save_render"):   # and there the pixels saved, up to rounding (Blender's
            assert r["ok"]["close_to_pixels"], (label, r)   # colour conversion on save)
    # the file the built-in codec wrote inside Blender reads bit-exact with the binding here
    got = binding_read(tmp_path / "core.exr")
    assert got["R"][0, 0] == np.float32(12345.0) and got["A"].dtype == np.float32
