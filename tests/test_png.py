"""The PNG writer (facelight_addon.io.png): a valid 8-bit RGB PNG (signature, IHDR, CRCs) whose
pixels are the display values rounded to 1/255, read back byte by byte and by matplotlib."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from facelight_addon.io.png import write_png


def _chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    out, i = [], 8
    while i < len(data):
        (n,) = struct.unpack(">I", data[i:i + 4])
        tag, body = data[i + 4:i + 8], data[i + 8:i + 8 + n]
        (crc,) = struct.unpack(">I", data[i + 8 + n:i + 12 + n])
        assert crc == zlib.crc32(tag + body) & 0xFFFFFFFF, tag
        out.append((tag, body))
        i += 12 + n
    return out


def test_round_trip_bytes(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.random((7, 5, 3))
    img[0, 0] = [-0.3, 1.7, 0.5]  # clipped to [0, 1]
    path = write_png(tmp_path / "sub" / "x.png", img)
    assert path == tmp_path / "sub" / "x.png"  # the folder is made
    chunks = _chunks(path.read_bytes())
    assert [t for t, _ in chunks] == [b"IHDR", b"IDAT", b"IEND"]
    assert struct.unpack(">IIBBBBB", chunks[0][1]) == (5, 7, 8, 2, 0, 0, 0)  # 8-bit RGB, no interlace
    raw = np.frombuffer(zlib.decompress(chunks[1][1]), np.uint8).reshape(7, 1 + 5 * 3)
    assert not raw[:, 0].any()  # filter type 0 on every row
    expect = np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)
    assert np.array_equal(raw[:, 1:].reshape(7, 5, 3), expect)  # row 0 = top
    assert tuple(expect[0, 0]) == (0, 255, 128)


def test_round_trip_matplotlib(tmp_path):
    mpimg = pytest.importorskip("matplotlib.image")
    rng = np.random.default_rng(0)
    img = rng.random((7, 5, 3))
    write_png(tmp_path / "x.png", img)
    back = mpimg.imread(tmp_path / "x.png")
    np.testing.assert_allclose(back, np.round(img * 255) / 255, atol=1e-6)
