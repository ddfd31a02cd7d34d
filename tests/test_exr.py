"""facelight_addon.io.exr: round trips, row order, HDR precision, bad files, NaN/inf, determinism,
atomic writes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facelight_addon.base.errors import FaceLightError
from facelight_addon.io import exr

ROOT = Path(__file__).resolve().parents[1]


def rand(shape, seed=0, lo=0.0, hi=4.0):
    return np.random.default_rng(seed).uniform(lo, hi, shape).astype(np.float32)


def assert_one_line_naming(err: FaceLightError, path) -> str:
    text = str(err)
    assert "\n" not in text and "\r" not in text
    assert str(path) in text
    return text


def raises_fl(path, fn, *args, **kw) -> str:
    with pytest.raises(FaceLightError) as info:
        fn(*args, **kw)
    return assert_one_line_naming(info.value, path)


# --- round trips -----------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(1, 1), (5, 7), (7, 5), (1, 1, 3), (5, 7, 3), (3, 2, 4), (7, 5, 1)])
def test_float_round_trip_is_exact(tmp_path, shape):
    a = rand(shape, seed=sum(shape))
    p = exr.write_exr(tmp_path / "a.exr", a)
    b = exr.read_exr(p)
    want = a[:, :, 0] if a.ndim == 3 and a.shape[2] == 1 else a
    assert b.dtype == np.float32 and b.shape == want.shape
    np.testing.assert_array_equal(b, want)
    info = exr.exr_info(p)
    assert (info.width, info.height) == (shape[1], shape[0])
    c = shape[2] if len(shape) == 3 else 1
    assert set(info.channels) == {1: {"Y"}, 3: {"R", "G", "B"}, 4: {"R", "G", "B", "A"}}[c]
    assert set(info.pixel_types.values()) == {"float"}


@pytest.mark.parametrize("shape", [(1, 1), (5, 7, 3), (7, 5, 4)])
def test_half_round_trip_equals_float16_rounding(tmp_path, shape):
    a = rand(shape, seed=3, hi=100.0)
    p = exr.write_exr(tmp_path / "h.exr", a, half=True)
    assert set(exr.exr_info(p).pixel_types.values()) == {"half"}
    b = exr.read_exr(p)
    assert b.dtype == np.float32
    np.testing.assert_array_equal(b, a.astype(np.float16).astype(np.float32))
    assert exr.read_exr(p, dtype=None).dtype == np.float16


def test_float64_is_stored_as_float32_and_uint8_is_refused(tmp_path):
    a = rand((4, 3, 3)).astype(np.float64) + 1e-12
    p = exr.write_exr(tmp_path / "d.exr", a)
    assert set(exr.exr_info(p).pixel_types.values()) == {"float"}
    np.testing.assert_array_equal(exr.read_exr(p), a.astype(np.float32))
    q = tmp_path / "u8.exr"
    msg = raises_fl(q, exr.write_exr, q, np.zeros((2, 2, 3), np.uint8))
    assert "uint8" in msg and not q.exists()


def test_uint32_channel_round_trip(tmp_path):
    ids = np.arange(12, dtype=np.uint32).reshape(3, 4) * 1000
    p = exr.write_exr(tmp_path / "id.exr", ids, channels="id")
    assert exr.exr_info(p).pixel_types == {"id": "uint"}
    np.testing.assert_array_equal(exr.read_exr(p, "id", dtype=None), ids)


def test_hdr_range_half_and_float(tmp_path):
    vals = np.geomspace(1e-6, 1e4, 400).astype(np.float32).reshape(20, 20)
    f = exr.read_exr(exr.write_exr(tmp_path / "f.exr", vals))
    np.testing.assert_array_equal(f, vals)
    h = exr.read_exr(exr.write_exr(tmp_path / "h.exr", vals, half=True))
    err = np.abs(h.astype(np.float64) - vals)
    normal = vals >= 2.0 ** -14                 # half normals: relative error <= 2^-11
    assert normal.sum() > 300
    assert np.all(err[normal] <= 2.0 ** -11 * vals[normal])
    assert np.all(err[~normal] <= 2.0 ** -25)   # subnormals: absolute step 2^-24, half of it
    assert h.min() > 0                          # 1e-6 does not flush to zero


def test_half_overflow_is_refused(tmp_path):
    a = np.ones((2, 3), np.float32)
    a[1, 2] = 7e4
    p = tmp_path / "o.exr"
    msg = raises_fl(p, exr.write_exr, p, a, half=True)
    assert "half" in msg and "row 1, col 2" in msg and not p.exists()
    exr.write_exr(p, a)  # float is fine
    assert exr.read_exr(p)[1, 2] == np.float32(7e4)
    big = np.ones((2, 2), np.float64)
    big[0, 1] = 1e300                      # would become inf as float32
    assert "float range" in raises_fl(p, exr.write_exr, p, big)
    assert exr.read_exr(p)[1, 2] == np.float32(7e4)   # the earlier file is untouched


def test_row_zero_is_top(tmp_path):
    h, w = 6, 4
    grad = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)  # value = row
    grad[0, 3] = 100.0                                                     # top-right marker
    p = exr.write_exr(tmp_path / "g.exr", grad)
    b = exr.read_exr(p)
    assert b[0, 3] == 100.0 and b[h - 1, 0] == h - 1 and b[2, 1] == 2
    # and in the file itself (uncompressed: one scanline per chunk, chunk = y, size, pixels):
    # the first chunk is y = 0 and holds the top row, as any other EXR reader will see it
    p = exr.write_exr(tmp_path / "raw.exr", grad, compression="NONE")
    data = p.read_bytes()
    start = len(data) - h * (8 + 4 * w)          # chunks are the tail of the file
    y0, size0 = np.frombuffer(data, "<i4", count=2, offset=start)
    row0 = np.frombuffer(data, "<f4", count=w, offset=start + 8)
    assert (y0, size0) == (0, 4 * w)
    np.testing.assert_array_equal(row0, grad[0])


def test_strided_channel_slices_are_written_correctly(tmp_path):
    # the binding writes garbage for non-contiguous arrays; write_exr must not
    rgb = rand((5, 6, 3), seed=9)
    p = exr.write_exr(tmp_path / "s.exr", rgb[:, ::-1, :])
    np.testing.assert_array_equal(exr.read_exr(p), rgb[:, ::-1, :])


# --- channel selection -------------------------------------------------------------------------

def test_default_channel_choice(tmp_path):
    a = rand((3, 2, 4))
    p = exr.write_exr(tmp_path / "x.exr", a, channels=["A", "B", "G", "R"])
    np.testing.assert_array_equal(exr.read_exr(p), a[:, :, [3, 2, 1, 0]])       # R,G,B,A
    p = exr.write_exr(tmp_path / "y.exr", a, channels=["Y", "Z", "A", "depth"])
    np.testing.assert_array_equal(exr.read_exr(p), a[:, :, 0])                  # Y alone
    p = exr.write_exr(tmp_path / "z.exr", a[:, :, :2], channels=["v", "u"])
    np.testing.assert_array_equal(exr.read_exr(p), a[:, :, [1, 0]])             # sorted
    np.testing.assert_array_equal(exr.read_exr(p, "v"), a[:, :, 0])
    np.testing.assert_array_equal(exr.read_exr(p, ["v", "u"]), a[:, :, :2])


def test_missing_channel_names_file_wanted_and_present(tmp_path):
    p = exr.write_exr(tmp_path / "rg.exr", rand((2, 2, 2)), channels=["R", "G"])
    msg = raises_fl(p, exr.read_exr, p, ["R", "G", "B"])
    assert "missing channel B" in msg and "present: G, R" in msg


def test_blender_multilayer_names_and_layers(tmp_path):
    a = rand((4, 5, 8), seed=5)
    names = ["ViewLayer.Combined.R", "ViewLayer.Combined.G", "ViewLayer.Combined.B",
             "ViewLayer.Combined.A", "ViewLayer.Depth.Z", "ViewLayer.Normal.X",
             "ViewLayer.Normal.Y", "ViewLayer.Normal.Z"]
    p = exr.write_exr(tmp_path / "ml.exr", a, channels=names)
    assert exr.list_layers(p) == ["ViewLayer.Combined", "ViewLayer.Depth", "ViewLayer.Normal"]
    np.testing.assert_array_equal(exr.read_exr(p, names[:3]), a[:, :, :3])
    np.testing.assert_array_equal(exr.read_exr(p, layer="ViewLayer.Combined"), a[:, :, :4])
    np.testing.assert_array_equal(exr.read_exr(p, "Z", layer="ViewLayer.Depth"), a[:, :, 4])
    raises_fl(p, exr.read_exr, p, layer="ViewLayer.Nope")


def test_multipart_first_part_by_default(tmp_path):
    import OpenEXR
    y = rand((3, 4), seed=1)
    rgb = rand((3, 4, 3), seed=2)
    def hdr():  # one dict per part: the binding stores the part name in the dict it is given
        return {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    parts = [OpenEXR.Part(hdr(), {"Y": y}, "luma"),
             OpenEXR.Part(hdr(), {c: np.ascontiguousarray(rgb[:, :, k]) for k, c in enumerate("RGB")},
                          "beauty")]
    p = tmp_path / "mp.exr"
    OpenEXR.File(parts).write(str(p))
    info = exr.exr_info(p)
    assert info.parts == 2 and info.part_names == ["luma", "beauty"] and info.channels == ["Y"]
    np.testing.assert_array_equal(exr.read_exr(p), y)
    np.testing.assert_array_equal(exr.read_exr(p, part=1), rgb)
    np.testing.assert_array_equal(exr.read_exr(p, part="beauty"), rgb)
    raises_fl(p, exr.read_exr, p, part=2)


# --- bad files ---------------------------------------------------------------------------------

@pytest.fixture
def good(tmp_path):
    return exr.write_exr(tmp_path / "good.exr", rand((40, 30, 3), seed=4))


@pytest.mark.parametrize("keep", [0.999, 0.9, 0.5, 0.2, 0.05])
def test_truncated_file(tmp_path, good, keep):
    data = good.read_bytes()
    p = tmp_path / "cut.exr"
    p.write_bytes(data[:max(1, int(len(data) * keep))])
    msg = raises_fl(p, exr.read_exr, p)
    assert "truncated" in msg or "not an OpenEXR" in msg or "corrupt" in msg
    raises_fl(p, exr.exr_info, p)          # the header scan alone catches it
    probs = exr.check_image(p)
    assert len(probs) == 1 and "\n" not in probs[0]


def test_cut_by_one_byte_is_caught_by_header_scan(tmp_path, good):
    p = tmp_path / "cut1.exr"
    p.write_bytes(good.read_bytes()[:-1])
    assert "truncated" in raises_fl(p, exr.exr_info, p)


def test_corrupt_header_random_bytes(tmp_path, good):
    data = good.read_bytes()
    rng = np.random.default_rng(7)
    p = tmp_path / "hdr.exr"
    p.write_bytes(data[:8] + rng.bytes(300) + data[308:])   # valid magic, garbage header
    raises_fl(p, exr.read_exr, p)
    raises_fl(p, exr.exr_info, p)
    q = tmp_path / "noise.exr"
    q.write_bytes(rng.bytes(2000))
    assert "not an OpenEXR" in raises_fl(q, exr.read_exr, q)


def test_not_an_exr_missing_and_folder(tmp_path):
    png = tmp_path / "photo.exr"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    assert "not an OpenEXR" in raises_fl(png, exr.read_exr, png)
    missing = tmp_path / "nope.exr"
    assert "not found" in raises_fl(missing, exr.read_exr, missing)
    assert "not found" in raises_fl(missing, exr.exr_info, missing)
    assert exr.check_image(missing) == ["file not found"]
    folder = tmp_path / "dir.exr"
    folder.mkdir()
    raises_fl(folder, exr.read_exr, folder)


# --- NaN / inf ---------------------------------------------------------------------------------

def test_nonfinite_report():
    a = np.zeros((4, 5, 3), np.float32)
    assert exr.nonfinite_report(a) is None
    a[2, 1, 2] = np.nan
    a[3, 0, 0] = np.inf
    a[3, 4, 1] = -np.inf
    r = exr.nonfinite_report(a)
    assert (r.count, r.first, r.nan, r.inf) == (3, (2, 1, 2), 1, 2)
    assert exr.nonfinite_report(np.arange(4)) is None


def test_nan_inf_refused_on_write_and_reported_on_read(tmp_path):
    a = np.ones((4, 5, 3), np.float32)
    a[1, 3, 2] = np.nan
    a[2, 0, 0] = np.inf
    p = tmp_path / "nan.exr"
    msg = raises_fl(p, exr.write_exr, p, a)
    assert "2 non-finite" in msg and not p.exists()
    exr.write_exr(p, a, allow_nonfinite=True)
    msg = raises_fl(p, exr.read_exr, p)
    assert "2 non-finite" in msg and "row 1, col 3, channel B" in msg
    b = exr.read_exr(p, allow_nonfinite=True)
    assert np.isnan(b[1, 3, 2]) and np.isposinf(b[2, 0, 0])
    # a single channel names the channel too
    exr.write_exr(p, a[:, :, 0], allow_nonfinite=True)
    assert "row 2, col 0, channel Y" in raises_fl(p, exr.read_exr, p)


# --- check_image -------------------------------------------------------------------------------

def test_check_image(tmp_path):
    a = np.ones((480, 640, 3), np.float32)
    a[10, 20, 1] = np.nan
    p = exr.write_exr(tmp_path / "c.exr", a, allow_nonfinite=True)
    probs = exr.check_image(p, expected_size=(800, 600), channels=["R", "G", "B", "A"],
                            label="camera cam03")
    assert probs[0] == "is 640x480, expected 800x600 (camera cam03)"
    assert probs[1].startswith("missing channel A")
    assert "1 non-finite" in probs[2] and "row 10, col 20, channel G" in probs[2]
    assert len(probs) == 3
    q = exr.write_exr(tmp_path / "ok.exr", np.ones((6, 8, 3), np.float32))
    assert exr.check_image(q, expected_size=(8, 6), channels=["R", "G", "B"]) == []


# --- determinism and atomicity -----------------------------------------------------------------

def test_deterministic_bytes_across_paths_and_processes(tmp_path):
    a = rand((70, 50, 3), seed=11)          # several ZIP chunks
    p1 = exr.write_exr(tmp_path / "one.exr", a)
    p2 = exr.write_exr(tmp_path / "sub" / "two.exr", a.copy())
    assert p1.read_bytes() == p2.read_bytes()
    np.save(tmp_path / "a.npy", a)
    code = ("import numpy as np, sys; from facelight_addon.io import exr; "
            "exr.write_exr(sys.argv[2], np.load(sys.argv[1]))")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "a.npy"), str(tmp_path / "three.exr")],
                   check=True, env=env, timeout=60)
    assert (tmp_path / "three.exr").read_bytes() == p1.read_bytes()
    b = rand((70, 50, 3), seed=12)
    assert exr.write_exr(tmp_path / "four.exr", b).read_bytes() != p1.read_bytes()


def test_failed_write_keeps_previous_file_and_leaves_no_temp(tmp_path, monkeypatch):
    target = tmp_path / "out.exr"
    old = rand((3, 3, 3), seed=1)
    exr.write_exr(target, old)
    before = target.read_bytes()

    def crash(tmp, header, pixels):
        Path(tmp).write_bytes(b"\x76\x2f\x31\x01partial")   # half-written, then the process fails
        raise RuntimeError("disk full (simulated)")

    monkeypatch.setattr(exr, "_encode", crash)
    msg = raises_fl(target, exr.write_exr, target, rand((3, 3, 3), seed=2))
    assert "disk full" in msg
    assert target.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out.exr"]
    monkeypatch.undo()
    new = rand((3, 3, 3), seed=2)
    exr.write_exr(target, new)
    np.testing.assert_array_equal(exr.read_exr(target), new)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out.exr"]


def test_write_argument_errors(tmp_path):
    p = tmp_path / "e.exr"
    assert "channel names" in raises_fl(p, exr.write_exr, p, np.zeros((2, 2, 2), np.float32))
    raises_fl(p, exr.write_exr, p, np.zeros((2, 2, 3), np.float32), channels=["R", "R", "B"])
    raises_fl(p, exr.write_exr, p, np.zeros((2, 2), np.float32), compression="LZMA")
    raises_fl(p, exr.write_exr, p, np.zeros((0, 2), np.float32))
    assert not p.exists()
    for comp in ("NONE", "ZIPS", "PIZ", "RLE"):
        a = rand((9, 4, 3), seed=6)
        np.testing.assert_array_equal(exr.read_exr(exr.write_exr(p, a, compression=comp)), a)
        assert exr.exr_info(p).compression == ("NO" if comp == "NONE" else comp)


def test_truncation_past_the_header_scan_still_raises(tmp_path, good, monkeypatch):
    # if the scan misses a cut, the binding opens it with zero parts; that must still be an error
    monkeypatch.setattr(exr, "_check_offsets", lambda *a, **k: None)
    p = tmp_path / "cut.exr"
    p.write_bytes(good.read_bytes()[:-40])
    assert "truncated or corrupt" in raises_fl(p, exr.read_exr, p)


def test_mutated_headers_give_facelight_errors_only(tmp_path, good):
    """60 headers with 4 random bytes each: every one either reads back the image as written, bit
    for bit (the bytes hit a field that does not matter, e.g. an attribute's value), or raises a
    one-line FaceLightError naming the file; never a wrong image or another exception. Most are
    caught (51 of 60 here), so both outcomes are exercised."""
    written = exr.read_exr(good)
    data = good.read_bytes()
    rng = np.random.default_rng(0)
    p = tmp_path / "m.exr"
    caught = 0
    for _ in range(60):
        d = bytearray(data)
        k = int(rng.integers(8, 300))
        d[k:k + 4] = rng.bytes(4)
        p.write_bytes(bytes(d))
        try:
            a = exr.read_exr(p, allow_nonfinite=True)
        except FaceLightError as e:
            assert_one_line_naming(e, p)
            caught += 1
        else:
            np.testing.assert_array_equal(a, written)
    assert 30 <= caught < 60


def test_tiled_file_read_and_truncation(tmp_path):
    import OpenEXR
    a = rand((37, 29), seed=8)
    tiles = OpenEXR.TileDescription()
    tiles.xSize, tiles.ySize, tiles.mode = 16, 16, OpenEXR.ONE_LEVEL
    p = tmp_path / "tiled.exr"
    OpenEXR.File({"type": OpenEXR.tiledimage, "compression": OpenEXR.ZIP_COMPRESSION,
                  "tiles": tiles}, {"Y": a}).write(str(p))
    assert exr.exr_info(p).tiled
    np.testing.assert_array_equal(exr.read_exr(p), a)
    q = tmp_path / "tiled_cut.exr"
    q.write_bytes(p.read_bytes()[:-30])
    assert "truncated" in raises_fl(q, exr.exr_info, q)
