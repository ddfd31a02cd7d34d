"""A small OpenEXR codec in numpy + zlib, for where the OpenEXR binding cannot be used.

Written from the public OpenEXR file-format documents ("OpenEXR File Layout", "Technical
Introduction"): scanline images, and for reading also multi-part files of scanline parts (Blender
5 writes a multilayer render that way).

* read: compression NONE, RLE, ZIPS, ZIP and PIZ; pixel types HALF, FLOAT, UINT; any channels;
  any data window; any line order; any part of a multi-part file.
* write: compression NONE, ZIPS and ZIP; HALF, FLOAT or UINT channels; header with only the
  required attributes, so the same pixels give the same bytes (for one zlib build).
* refused with a one-line FaceLightError: tiled and deep files (or parts), subsampled channels,
  the lossy/newer compressions (PXR24, B44, B44A, DWAA, DWAB, HTJ2K, ZSTD).

Used by `facelight_addon.io.exr` inside a real Blender executable, whose own OpenEXR library clashes
with the binding's (docs/exr.md). Everything is vectorized with numpy except the unavoidable
sequential parts: one zlib call per chunk, the run headers of RLE, and the Huffman chain of PIZ.

File layout in brief: magic, version, header (name, type, size, value attributes; a zero byte
ends it), a table of one uint64 offset per chunk, then chunks of `int32 y, int32 size, data`.
A chunk holds `lines` scanlines; each scanline holds each channel (in channel-list order, which is
alphabetical) for the whole width, little-endian. A compressed chunk whose size equals the
uncompressed size is stored uncompressed.
"""

from __future__ import annotations

import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ..base.errors import FaceLightError
from ..base.threads import default_threads

__all__ = ["ExrHeader", "read_header", "header_list", "attributes", "read", "write", "COMPRESSION_NAMES",
           "READ_COMPRESSIONS", "WRITE_COMPRESSIONS"]

MAGIC = b"\x76\x2f\x31\x01"
_PTYPE = {0: ("uint", np.dtype("<u4")), 1: ("half", np.dtype("<f2")), 2: ("float", np.dtype("<f4"))}
_PTYPE_CODE = {"uint": 0, "half": 1, "float": 2}
COMPRESSION_NAMES = {0: "NONE", 1: "RLE", 2: "ZIPS", 3: "ZIP", 4: "PIZ", 5: "PXR24", 6: "B44",
                     7: "B44A", 8: "DWAA", 9: "DWAB", 10: "HTJ2K256", 11: "HTJ2K32", 12: "LJ2K",
                     13: "ZSTD"}
_CODE = {v: k for k, v in COMPRESSION_NAMES.items()}
LINES_PER_CHUNK = {0: 1, 1: 1, 2: 1, 3: 16, 4: 32, 5: 16, 6: 32, 7: 32, 8: 32, 9: 256}
READ_COMPRESSIONS = ("NONE", "RLE", "ZIPS", "ZIP", "PIZ")
WRITE_COMPRESSIONS = ("NONE", "ZIPS", "ZIP")
ZIP_LEVEL = 4  # zlib level for ZIP/ZIPS (the OpenEXR library's default is also 4)
_MAX_PIXELS = 1 << 31  # samples in one image, against absurd sizes in corrupt headers


def _map(fn, items: list) -> list:
    """fn over items, in order; on a few threads when there is enough work (zlib releases the
    GIL, so ZIP chunks compress and inflate in parallel)."""
    total = sum(len(x) for x in items)
    if len(items) < 4 or total < (1 << 20):
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=default_threads()) as pool:
        return list(pool.map(fn, items, chunksize=max(1, len(items) // 16)))


def _err(path, message: str) -> FaceLightError:
    return FaceLightError(" ".join(str(message).split()), str(path))


def _corrupt(path, detail: str) -> FaceLightError:
    return _err(path, f"truncated or corrupt OpenEXR pixel data ({detail})")


# ---------------------------------------------------------------------------------------------
# header


@dataclass
class ExrHeader:
    channels: list            # [(name, 'half' | 'float' | 'uint', xsampling, ysampling)], file order
    data_window: tuple        # (xmin, ymin, xmax, ymax)
    compression: int
    line_order: int = 0
    attributes: dict = field(default_factory=dict)  # name -> (type name, raw value bytes)
    table_start: int = 0      # file offset of the chunk offset table
    part: int | None = None   # the part's index in a multi-part file (its chunks start with it), else None

    @property
    def width(self) -> int:
        return self.data_window[2] - self.data_window[0] + 1

    @property
    def height(self) -> int:
        return self.data_window[3] - self.data_window[1] + 1

    @property
    def compression_name(self) -> str:
        return COMPRESSION_NAMES.get(self.compression, str(self.compression))


def c_string(buf, pos: int, limit: int, path) -> tuple[str, int]:
    """The NUL-terminated header string at `pos` (before `limit`) and the position after it."""
    end = buf.find(b"\0", pos, min(limit, len(buf)))
    if end < 0:
        raise _err(path, "not a readable OpenEXR file (corrupt or truncated header)")
    return bytes(buf[pos:end]).decode("latin-1"), end + 1


def channel_list(value: bytes, path) -> list:
    """A `chlist` attribute's channels: [(name, "uint" | "half" | "float", x sampling, y sampling)]."""
    chans, pos = [], 0
    while pos < len(value) and value[pos] != 0:
        name, pos = c_string(value, pos, len(value), path)
        if pos + 16 > len(value):
            raise _err(path, "not a readable OpenEXR file (corrupt channel list)")
        ptype, _plinear, xs, ys = struct.unpack_from("<iB3xii", value, pos)
        pos += 16
        if ptype not in _PTYPE:
            raise _err(path, f"not a readable OpenEXR file (channel {name!r} has pixel type {ptype})")
        chans.append((name, _PTYPE[ptype][0], xs, ys))
    return chans


def attributes(buf: bytes, pos: int, name_limit: int, path) -> tuple[dict, int]:
    """One header's attributes {name: (type, raw value)} from `pos` up to and past its
    terminating zero byte."""
    attrs = {}
    while True:
        if pos >= len(buf):
            raise _err(path, "not a readable OpenEXR file (corrupt or truncated header)")
        if buf[pos] == 0:
            return attrs, pos + 1
        name, pos = c_string(buf, pos, pos + name_limit, path)
        typ, pos = c_string(buf, pos, pos + name_limit, path)
        if pos + 4 > len(buf):
            raise _err(path, "not a readable OpenEXR file (truncated header)")
        n, = struct.unpack_from("<i", buf, pos)
        pos += 4
        if n < 0 or pos + n > len(buf):
            raise _err(path, "not a readable OpenEXR file (corrupt or truncated header)")
        attrs[name] = (typ, bytes(buf[pos:pos + n]))
        pos += n


def header_list(buf: bytes, multipart: bool, name_limit: int, path) -> tuple[list[dict], int]:
    """Every part's attributes (`attributes`), from byte 8, and the position after the header:
    one header, or for a multi-part file the list that an empty header ends. Also the header
    scan of `facelight_addon.io.exr` (exr_info, the truncation checks)."""
    headers, pos = [], 8
    while True:
        if multipart and headers and pos < len(buf) and buf[pos] == 0:
            return headers, pos + 1
        attrs, pos = attributes(buf, pos, name_limit, path)
        headers.append(attrs)
        if not multipart:
            return headers, pos


def read_header(buf: bytes, path="<bytes>", part: int = 0) -> ExrHeader:
    """Parse the header of a scanline file, or of part `part` of a multi-part one (every part a
    scanline image, as Blender 5 writes its multilayer renders); refuse what the codec cannot read."""
    if len(buf) < 8 or buf[:4] != MAGIC:
        raise _err(path, "not an OpenEXR file (no EXR magic number)")
    version, = struct.unpack_from("<I", buf, 4)
    if version & 0xFF != 2:
        raise _err(path, f"not a readable OpenEXR file (file format version {version & 0xFF})")
    if version & 0x800:
        raise _err(path, "deep OpenEXR files are not supported by the built-in reader")
    if version & 0x200:
        raise _err(path, "tiled OpenEXR files are not supported by the built-in reader; "
                         "re-save as a scanline file")
    multipart = bool(version & 0x1000)
    headers, pos = header_list(buf, multipart, 256 if version & 0x400 else 32, path)
    if not multipart:
        if part:
            raise _err(path, f"has one part, not a part {part}")
        return _part_header(headers[0], pos, None, path)
    if not 0 <= part < len(headers):
        raise _err(path, f"has {len(headers)} parts, no part {part}")
    counts = []
    for i, attrs in enumerate(headers[:part + 1]):
        t, v = attrs.get("chunkCount", ("", b""))
        if t != "int" or len(v) != 4:
            raise _err(path, f"not a readable OpenEXR file (part {i} has no chunkCount)")
        counts.append(struct.unpack("<i", v)[0])
    return _part_header(headers[part], pos + 8 * sum(counts[:part]), part, path)


def _part_header(attrs: dict, table_start: int, part: int | None, path) -> ExrHeader:
    def get(name, typ, size=None):
        if name not in attrs:
            raise _err(path, f"not a readable OpenEXR file (header has no {name})")
        t, v = attrs[name]
        if t != typ or (size is not None and len(v) != size):
            raise _err(path, f"not a readable OpenEXR file (bad {name} attribute)")
        return v

    channels = channel_list(get("channels", "chlist"), path)
    dw = struct.unpack("<iiii", get("dataWindow", "box2i", 16))
    compression = get("compression", "compression", 1)[0]
    line_order = attrs["lineOrder"][1][0] if "lineOrder" in attrs and attrs["lineOrder"][1] else 0
    storage = attrs.get("type", ("", b""))[1].rstrip(b"\0").decode("latin-1")
    if storage and storage != "scanlineimage":
        raise _err(path, f"{storage} OpenEXR files are not supported by the built-in reader; "
                         "re-save as a scanline file")
    if not channels:
        raise _err(path, "not a readable OpenEXR file (no channels)")
    if dw[2] < dw[0] or dw[3] < dw[1]:
        raise _err(path, f"not a readable OpenEXR file (empty data window {dw})")
    sub = [c[0] for c in channels if (c[2], c[3]) != (1, 1)]
    if sub:
        raise _err(path, f"subsampled channels ({', '.join(sub)}) are not supported")
    h = ExrHeader(channels=channels, data_window=dw, compression=compression,
                  line_order=line_order, attributes=attrs, table_start=table_start, part=part)
    if h.width * h.height * len(channels) > _MAX_PIXELS:
        raise _err(path, f"not a readable OpenEXR file (implausible size {h.width}x{h.height})")
    return h


# ---------------------------------------------------------------------------------------------
# ZIP / RLE helpers: byte interleave + delta predictor


def _undo_predictor(d: np.ndarray) -> np.ndarray:
    """Inverse of the predictor and the even/odd byte split, on one chunk's bytes."""
    t = d - np.uint8(128)
    t[0] = d[0]
    t = np.cumsum(t, dtype=np.uint8)   # wraps modulo 256, as the format wants
    out = np.empty_like(t)
    half = (t.size + 1) // 2
    out[0::2] = t[:half]
    out[1::2] = t[half:]
    return out


def _apply_predictor(rows: np.ndarray) -> np.ndarray:
    """Even/odd byte split and delta predictor of each row of a (chunks, bytes) uint8 array."""
    t = np.concatenate([rows[:, 0::2], rows[:, 1::2]], axis=1)
    d = np.empty_like(t)
    d[:, 0] = t[:, 0]
    np.subtract(t[:, 1:], t[:, :-1], out=d[:, 1:])
    d[:, 1:] += np.uint8(128)
    return d


def _inflate(data: bytes, expected: int, path, k: int) -> np.ndarray:
    try:
        z = zlib.decompressobj()
        out = z.decompress(data, expected + 1)
    except zlib.error as e:
        raise _corrupt(path, f"chunk {k}: {e}") from None
    if len(out) != expected:
        raise _corrupt(path, f"chunk {k} inflates to {len(out)} bytes, expected {expected}")
    return np.frombuffer(out, np.uint8).copy()


def _rle_decode(data: bytes, expected: int, path, k: int) -> np.ndarray:
    parts, pos, total, n = [], 0, 0, len(data)
    while pos < n:
        c = data[pos]
        if c >= 128:          # negative count: that many literal bytes follow
            run = 256 - c
            piece = data[pos + 1:pos + 1 + run]
            if len(piece) != run:
                raise _corrupt(path, f"chunk {k}: RLE literal run cut short")
            pos += 1 + run
        else:                 # count + 1 copies of the next byte
            if pos + 1 >= n:
                raise _corrupt(path, f"chunk {k}: RLE run cut short")
            run = c + 1
            piece = data[pos + 1:pos + 2] * run
            pos += 2
        total += run
        if total > expected:
            raise _corrupt(path, f"chunk {k}: RLE data longer than {expected} bytes")
        parts.append(piece)
    if total != expected:
        raise _corrupt(path, f"chunk {k}: RLE data gives {total} bytes, expected {expected}")
    return np.frombuffer(b"".join(parts), np.uint8).copy()


# ---------------------------------------------------------------------------------------------
# reading


def _chunk_table(buf: bytes, h: ExrHeader, path) -> tuple[np.ndarray, int]:
    lines = LINES_PER_CHUNK[h.compression]
    count = -(-h.height // lines)
    start = h.table_start
    if start + 8 * count > len(buf):
        raise _err(path, "truncated OpenEXR file (offset table cut short)")
    offsets = np.frombuffer(buf, "<u8", count=count, offset=start).astype(np.int64)
    bad = (offsets < start + 8 * count) | (offsets + 8 > len(buf))
    if bad.any():
        raise _err(path, f"truncated or incomplete OpenEXR file ({int(bad.sum())} of {count} "
                         f"chunks missing, file is {len(buf)} bytes)")
    return offsets, lines


def read(path, channels=None, *, data: bytes | None = None, part: int = 0) -> dict[str, np.ndarray]:
    """Decode a file, or part `part` of a multi-part file: {channel name: (H, W) array of float16 /
    float32 / uint32}, row 0 = top.

    `channels` limits the channels returned (all by default); `data` gives the file's bytes
    instead of reading `path` (then `path` only names it in errors).
    """
    if data is None:
        try:
            with open(path, "rb") as fh:
                data = fh.read()
        except FileNotFoundError:
            raise _err(path, "file not found") from None
        except IsADirectoryError:
            raise _err(path, "is a folder, not an OpenEXR file") from None
        except OSError as e:
            raise _err(path, f"cannot read: {e.strerror or e}") from None
    h = read_header(data, path, part)
    name = h.compression_name
    if name not in READ_COMPRESSIONS:
        raise _err(path, f"compression {name} is not supported by the built-in reader; "
                         "re-save with ZIP")
    present = [c[0] for c in h.channels]
    wanted = present if channels is None else list(channels)
    missing = [c for c in wanted if c not in present]
    if missing:
        raise _err(path, f"missing channel{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                         f"(channels present: {', '.join(sorted(present))})")
    offsets, lines = _chunk_table(data, h, path)
    width, height = h.width, h.height
    sizes = [_PTYPE[_PTYPE_CODE[c[1]]][1].itemsize for c in h.channels]
    row_bytes = width * sum(sizes)
    raw = np.empty((height, row_bytes), np.uint8)
    ymin = h.data_window[1]
    n = len(data)
    lead = 0 if h.part is None else 4  # a multi-part file's chunks start with their part's index
    for k, off in enumerate(offsets.tolist()):
        if lead:
            if off + 12 > n:
                raise _err(path, f"truncated OpenEXR file (chunk {k} of part {h.part} is cut short)")
            owner, = struct.unpack_from("<i", data, off)
            if owner != h.part:
                raise _corrupt(path, f"chunk {k} of part {h.part} belongs to part {owner}")
            off += 4
        y, size = struct.unpack_from("<ii", data, off)
        if y != ymin + k * lines:
            raise _corrupt(path, f"chunk {k} starts at line {y}, expected {ymin + k * lines}")
        if size < 0 or off + 8 + size > n:
            raise _err(path, f"truncated OpenEXR file (chunk {k} needs {off + 8 + max(size, 0)} "
                             f"bytes, file is {n})")
        nl = min(lines, height - k * lines)
        expected = nl * row_bytes
        body = data[off + 8:off + 8 + size]
        if size == expected:      # stored uncompressed (always so for NONE)
            block = np.frombuffer(body, np.uint8)
        elif h.compression == 0:
            raise _corrupt(path, f"chunk {k} has {size} bytes, expected {expected}")
        elif h.compression in (2, 3):
            block = _undo_predictor(_inflate(body, expected, path, k))
        elif h.compression == 1:
            block = _undo_predictor(_rle_decode(body, expected, path, k))
        else:  # PIZ
            block = _piz_decode(body, h.channels, sizes, width, nl, path, k)
        raw[k * lines:k * lines + nl] = block.reshape(nl, row_bytes)
    out, col = {}, 0
    for (cname, ptype, _xs, _ys), size in zip(h.channels, sizes):
        if cname in wanted:
            dt = _PTYPE[_PTYPE_CODE[ptype]][1]
            plane = np.ascontiguousarray(raw[:, col:col + width * size]).view(dt)
            out[cname] = plane.reshape(height, width).astype(dt.newbyteorder("="), copy=False)
        col += width * size
    return {c: out[c] for c in wanted}


# ---------------------------------------------------------------------------------------------
# writing


def _attr(name: str, typ: str, value: bytes) -> bytes:
    return name.encode("latin-1") + b"\0" + typ.encode("latin-1") + b"\0" + \
        struct.pack("<i", len(value)) + value


def encode(planes: dict, compression: str = "ZIP") -> bytes:
    """The bytes of a single-part scanline file holding `planes` ({name: (H, W) array of
    float16, float32 or uint32}, all the same shape)."""
    comp = str(compression).upper().replace("_COMPRESSION", "")
    if comp == "NO":
        comp = "NONE"
    if comp not in WRITE_COMPRESSIONS:
        raise ValueError(f"compression {comp} is not supported by the built-in writer "
                         f"(use {', '.join(WRITE_COMPRESSIONS)})")
    if not planes:
        raise ValueError("no channels to write")
    names = sorted(planes)          # the channel list (and the pixel data) in name order
    shape = np.shape(planes[names[0]])
    if len(shape) != 2 or shape[0] < 1 or shape[1] < 1:
        raise ValueError(f"channel planes must be (H, W), got {shape}")
    height, width = shape
    cols, chlist = [], b""
    for name in names:
        a = np.asarray(planes[name])
        if a.shape != shape:
            raise ValueError(f"channel {name} has shape {a.shape}, not {shape}")
        kind = {np.dtype(np.float16): "half", np.dtype(np.float32): "float",
                np.dtype(np.uint32): "uint"}.get(a.dtype.newbyteorder("="))
        if kind is None:
            raise ValueError(f"channel {name} has dtype {a.dtype} (want float16, float32 or uint32)")
        raw_name = name.encode("latin-1")
        if not 0 < len(raw_name) < 256 or b"\0" in raw_name:
            raise ValueError(f"bad channel name {name!r}")
        dt = _PTYPE[_PTYPE_CODE[kind]][1]
        cols.append(np.ascontiguousarray(a, dtype=dt).view(np.uint8).reshape(height, -1))
        chlist += raw_name + b"\0" + struct.pack("<iB3xii", _PTYPE_CODE[kind], 0, 1, 1)
    chlist += b"\0"
    raw = np.concatenate(cols, axis=1) if len(cols) > 1 else cols[0]
    code = _CODE[comp]
    box = struct.pack("<iiii", 0, 0, width - 1, height - 1)
    header = b"".join([
        _attr("channels", "chlist", chlist),
        _attr("compression", "compression", bytes([code])),
        _attr("dataWindow", "box2i", box),
        _attr("displayWindow", "box2i", box),
        _attr("lineOrder", "lineOrder", b"\0"),
        _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
        _attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
    ]) + b"\0"
    long_names = any(len(n.encode("latin-1")) > 31 for n in names)
    version = 2 | (0x400 if long_names else 0)
    lines = LINES_PER_CHUNK[code]
    nchunks = -(-height // lines)
    nfull = height // lines
    groups = [raw[:nfull * lines].reshape(nfull, -1)] if nfull else []
    if height % lines:
        groups.append(raw[nfull * lines:].reshape(1, -1))
    if code:
        preds = [_apply_predictor(g) for g in groups]
        rows = [p[i] for p in preds for i in range(p.shape[0])]
        packed = _map(lambda r: zlib.compress(r, ZIP_LEVEL), rows)
    plain = [g[i] for g in groups for i in range(g.shape[0])]
    chunks = []
    for k in range(nchunks):
        body = plain[k].tobytes()
        if code and len(packed[k]) < len(body):
            body = packed[k]
        chunks.append(struct.pack("<ii", k * lines, len(body)))
        chunks.append(body)
    start = 8 + len(header) + 8 * nchunks
    sizes = np.array([len(c) for c in chunks], np.int64).reshape(nchunks, 2).sum(axis=1)
    offsets = start + np.concatenate([[0], np.cumsum(sizes)[:-1]])
    return b"".join([MAGIC, struct.pack("<I", version), header, offsets.astype("<u8").tobytes()]
                    + chunks)


def write(path, planes: dict, compression: str = "ZIP") -> None:
    """Write `planes` (see `encode`) to `path` (not atomically: the caller renames)."""
    data = encode(planes, compression)
    with open(path, "wb") as fh:
        fh.write(data)


# ---------------------------------------------------------------------------------------------
# PIZ (read only): a value bitmap + lookup table, a Haar-like wavelet per 16-bit plane, and a
# canonical Huffman code with a run-length pseudo-symbol. Blocks of 32 scanlines.

_USHORT_RANGE = 1 << 16
_HUF_ENCSIZE = _USHORT_RANGE + 1
_HUF_MAXLEN = 58
_LUT_BITS = 16


def _windows16(data: bytes, nbits: int) -> np.ndarray:
    """For every bit position p < nbits of an MSB-first bit stream: the 16 bits starting at p."""
    nbytes = -(-nbits // 8)
    b = np.frombuffer(bytes(data[:nbytes]) + bytes(4), np.uint8).astype(np.uint32)
    b24 = (b[:-2] << 16) | (b[1:-1] << 8) | b[2:]
    w = (b24[:nbytes, None] >> (8 - np.arange(8, dtype=np.uint32))) & np.uint32(0xFFFF)
    return w.reshape(-1)[:nbits]


def _windows64(data: bytes, pos: np.ndarray) -> np.ndarray:
    """The 64 bits starting at each of the bit positions `pos` (uint64)."""
    b = np.frombuffer(bytes(data) + bytes(16), np.uint8).astype(np.uint64)
    k, r = pos >> 3, (pos & 7).astype(np.uint64)
    w = np.zeros(len(pos), np.uint64)
    for i in range(8):
        w = (w << np.uint64(8)) | b[k + i]
    nxt = b[k + 8] >> (np.uint64(8) - r)
    return (w << r) | np.where(r > 0, nxt, np.uint64(0))


def _follow(step: np.ndarray, n: int, hop: int = 6) -> tuple[np.ndarray, int]:
    """The chain 0, step[0], step[step[0]], ... of a variable-length bit stream, up to bit n.

    `step` has n + 2 entries, each > its index and <= n + 1; step[n] = n (the end) and
    step[n + 1] = n + 1 (an error). Returns the positions below n and where the chain ends
    (n, or n + 1 after a bad code). Jumps of 2**hop steps (by repeated squaring) keep the one
    sequential Python loop 2**hop times shorter; the rest is numpy gathers.
    """
    jump = step
    for _ in range(hop):
        jump = np.take(jump, jump)
    far = memoryview(jump)
    starts, p = [], 0
    while p < n:
        starts.append(p)
        p = far[p]
    if not starts:
        return np.zeros(0, step.dtype), 0
    m = np.empty((len(starts), 1 << hop), step.dtype)
    m[:, 0] = starts
    for i in range(1, 1 << hop):
        m[:, i] = np.take(step, m[:, i - 1])
    flat = m.reshape(-1)
    pos = flat[:int(np.searchsorted(flat, n))] if flat[-1] >= n else flat
    # the chain is increasing until it ends, so the positions below n are a prefix
    return pos, int(step[pos[-1]])


def _huf_table(buf: bytes, start: int, im: int, iM: int, path, k: int) -> tuple[np.ndarray, int]:
    """Code lengths of symbols im..iM (6 bits each; 59..62 = a short run of zero lengths,
    63 + 8 bits = a long run); returns the lengths and the byte position after the table."""
    need = -(-(iM - im + 1) * 14 // 8) + 4
    region = buf[start:start + need]
    nbits = 8 * len(region)
    total = iM - im + 1
    if nbits < 6:
        raise _corrupt(path, f"chunk {k}: PIZ Huffman table cut short")
    win = np.concatenate([_windows16(region, nbits), np.zeros(2, np.uint32)]).astype(np.int32)
    code = win >> 10
    long_run = code == 63
    step = np.arange(nbits + 2, dtype=np.int32) + 6 + 8 * long_run
    step[nbits:] = (nbits, nbits + 1)
    np.minimum(step, nbits + 1, out=step)
    pos, _end = _follow(step, nbits)
    c = code[pos]
    # symbols each entry covers: 1 length, a short zero run (59..62: 2..5) or a long one
    inc = np.where(c < 59, 1, c - 57)
    lr = c == 63
    if lr.any():
        inc[lr] = (win[np.minimum(pos[lr] + 6, nbits)] >> 8) + 6  # checked below if used
    done = np.cumsum(inc)
    n_entries = int(np.searchsorted(done, total)) + 1
    if n_entries > len(pos) or pos[n_entries - 1] + 6 + 8 * int(lr[n_entries - 1]) > nbits:
        raise _corrupt(path, f"chunk {k}: PIZ Huffman table cut short")
    if done[n_entries - 1] != total:
        raise _corrupt(path, f"chunk {k}: PIZ Huffman table overruns its range")
    c, done, pos = c[:n_entries], done[:n_entries], pos[:n_entries]
    used = c < 59
    lengths = np.zeros(_HUF_ENCSIZE, np.int64)
    lengths[im + done[used] - 1] = c[used]
    end_bit = int(pos[-1]) + 6 + 8 * int(c[-1] == 63)
    return lengths, start + -(-end_bit // 8)


def _huf_decode(buf: bytes, n_out: int, path, k: int) -> np.ndarray:
    """The 16-bit values of a PIZ chunk's Huffman stream."""
    if len(buf) < 20:
        raise _corrupt(path, f"chunk {k}: PIZ Huffman header cut short")
    im, iM, _table_len, nbits, _ = struct.unpack_from("<iiiii", buf, 0)
    if not (0 <= im <= iM < _HUF_ENCSIZE) or nbits < 0:
        raise _corrupt(path, f"chunk {k}: bad PIZ Huffman header")
    lengths, pos = _huf_table(buf, 20, im, iM, path, k)
    data = buf[pos:]
    if nbits > 8 * len(data):
        raise _corrupt(path, f"chunk {k}: PIZ Huffman data cut short")
    rlc = iM  # the run-length pseudo-symbol: the next 8 bits repeat the previous value
    # canonical codes: longest codes get the smallest values; within a length, symbol order
    count = np.bincount(lengths, minlength=_HUF_MAXLEN + 1)
    if len(count) > _HUF_MAXLEN + 1:
        raise _corrupt(path, f"chunk {k}: PIZ Huffman code too long")
    first = np.zeros(_HUF_MAXLEN + 2, np.int64)
    c = 0
    for ln in range(_HUF_MAXLEN, 0, -1):
        first[ln] = c
        c = (c + int(count[ln])) >> 1
    syms = np.nonzero(lengths)[0]
    if syms.size == 0:
        raise _corrupt(path, f"chunk {k}: empty PIZ Huffman table")
    lens = lengths[syms]
    order = np.lexsort((syms, lens))
    syms, lens = syms[order], lens[order]
    group_start = np.searchsorted(lens, lens, side="left")
    codes = first[lens] + (np.arange(len(syms)) - group_start)
    # decoding table on 16-bit windows for codes of up to 16 bits
    lut_len = np.zeros(1 << _LUT_BITS, np.int32)
    lut_sym = np.zeros(1 << _LUT_BITS, np.int32)
    short = lens <= _LUT_BITS
    if short.any():
        sc, sl, ss = codes[short], lens[short], syms[short]
        span = np.left_shift(1, _LUT_BITS - sl)
        if (sc >= np.left_shift(1, sl)).any():
            raise _corrupt(path, f"chunk {k}: bad PIZ Huffman code table")
        at = np.repeat(sc * span, span) + (np.arange(int(span.sum())) - np.repeat(np.cumsum(span) - span, span))
        lut_len[at] = np.repeat(sl, span)
        lut_sym[at] = np.repeat(ss, span)
    if nbits == 0:
        raise _corrupt(path, f"chunk {k}: empty PIZ Huffman data")
    # bits each code takes, with the 8 count bits after a run symbol; 0 = no short code here
    lut_step = np.where(lut_len > 0, lut_len + 8 * (lut_sym == rlc), 0).astype(np.int32)
    win = _windows16(data, nbits)
    st = np.take(lut_step, win)
    long_at = long_sym = None
    if not short.all():  # a long code starts where the 16-bit window is no short code
        at = np.nonzero(st == 0)[0]
        if at.size:
            w64 = _windows64(data[:-(-nbits // 8)], at)
            long_sym = np.full(at.size, -1, np.int64)
            for ln in np.unique(lens[~short]).tolist():
                v = (w64 >> np.uint64(64 - ln)).astype(np.int64) - first[ln]
                hit = (v >= 0) & (v < count[ln])
                if hit.any():
                    sym = syms[int(np.searchsorted(lens, ln)) + v[hit]]
                    long_sym[hit] = sym
                    st[at[hit]] = ln + 8 * (sym == rlc)
            long_at = at
    idx = np.int64 if nbits > (1 << 30) else np.int32
    step = np.empty(nbits + 2, idx)
    np.add(np.arange(nbits, dtype=idx), st, out=step[:nbits], casting="unsafe")
    step[:nbits][st == 0] = nbits + 1      # not a code: an error if the chain gets here
    step[nbits:] = (nbits, nbits + 1)
    np.minimum(step, nbits + 1, out=step)
    at, end = _follow(step, nbits, hop=3)
    if end != nbits:
        raise _corrupt(path, f"chunk {k}: bad PIZ Huffman data")
    tok = lut_sym[win[at]].astype(np.int64)
    if long_at is not None:
        j = np.searchsorted(long_at, at)
        is_long = (j < long_at.size) & (long_at[np.minimum(j, long_at.size - 1)] == at)
        tok[is_long] = long_sym[j[is_long]]
    run = tok == rlc
    reps = np.ones(len(tok), np.int64)
    if run.any():
        if run[0]:
            raise _corrupt(path, f"chunk {k}: PIZ run without a value")
        reps[run] = win[step[at[run]] - 8] >> 8
        last = np.maximum.accumulate(np.where(run, 0, np.arange(len(tok))))
        tok = tok[last]
    if int(reps.sum()) != n_out:
        raise _corrupt(path, f"chunk {k}: PIZ data gives {int(reps.sum())} values, expected {n_out}")
    return np.repeat(tok, reps).astype(np.uint16)


def _wdec(l: np.ndarray, h: np.ndarray, w14: bool):
    if w14:
        ls = (l ^ 0x8000) - 0x8000          # as signed 16-bit
        hs = (h ^ 0x8000) - 0x8000
        ai = ls + (hs & 1) + (hs >> 1)
        return ai & 0xFFFF, (ai - hs) & 0xFFFF
    b = (l - (h >> 1)) & 0xFFFF
    return (h + b - 0x8000) & 0xFFFF, b


def _wav2_decode(a: np.ndarray, maxval: int) -> None:
    """Undo the 2D wavelet of one (ny, nx) int64 plane, in place, level by level."""
    ny, nx = a.shape
    w14 = maxval < (1 << 14)
    n = min(nx, ny)
    p = 1
    while p <= n:
        p <<= 1
    p >>= 1
    p2, p = p, p >> 1
    while p >= 1:
        ye, xe = (ny // p2) * p2, (nx // p2) * p2   # rows/cols 0, p2, ... while <= n - p2
        a00 = a[0:ye:p2, 0:xe:p2]
        a01 = a[0:ye:p2, p:xe:p2]
        a10 = a[p:ye:p2, 0:xe:p2]
        a11 = a[p:ye:p2, p:xe:p2]
        i00, i10 = _wdec(a00, a10, w14)
        i01, i11 = _wdec(a01, a11, w14)
        a00[...], a01[...] = _wdec(i00, i01, w14)
        a10[...], a11[...] = _wdec(i10, i11, w14)
        if nx & p:   # the odd column, vertical pairs
            c0, c1 = a[0:ye:p2, xe], a[p:ye:p2, xe]
            c0[...], c1[...] = _wdec(c0, c1, w14)
        if ny & p:   # the odd row, horizontal pairs
            r0, r1 = a[ye, 0:xe:p2], a[ye, p:xe:p2]
            r0[...], r1[...] = _wdec(r0, r1, w14)
        p2, p = p, p >> 1


def _piz_decode(body: bytes, channels, sizes, width: int, nlines: int, path, k: int) -> np.ndarray:
    if len(body) < 4:
        raise _corrupt(path, f"chunk {k}: PIZ data cut short")
    lo, hi = struct.unpack_from("<HH", body, 0)
    pos = 4
    bitmap = np.zeros(_USHORT_RANGE // 8, np.uint8)
    if lo <= hi:
        if hi >= len(bitmap) or pos + hi - lo + 1 > len(body):
            raise _corrupt(path, f"chunk {k}: bad PIZ bitmap")
        bitmap[lo:hi + 1] = np.frombuffer(body, np.uint8, hi - lo + 1, pos)
        pos += hi - lo + 1
    bits = np.unpackbits(bitmap, bitorder="little")
    bits[0] = 1                       # zero is always in the table
    lut = np.nonzero(bits)[0].astype(np.uint16)
    maxval = len(lut) - 1
    if pos + 4 > len(body):
        raise _corrupt(path, f"chunk {k}: PIZ data cut short")
    length, = struct.unpack_from("<i", body, pos)
    pos += 4
    if length < 0 or pos + length > len(body):
        raise _corrupt(path, f"chunk {k}: PIZ data cut short")
    words_per_line = width * sum(sizes) // 2
    values = _huf_decode(body[pos:pos + length], nlines * words_per_line, path, k)
    rows, at = [], 0
    for size in sizes:               # per channel: nlines x width x (size / 2) words
        m = size // 2
        plane = values[at:at + nlines * width * m].astype(np.int64).reshape(nlines, width, m)
        at += nlines * width * m
        for j in range(m):
            comp = np.ascontiguousarray(plane[:, :, j])
            _wav2_decode(comp, maxval)
            plane[:, :, j] = comp
        if int(plane.max(initial=0)) > maxval:
            raise _corrupt(path, f"chunk {k}: PIZ value outside its lookup table")
        rows.append(lut[plane].reshape(nlines, width * m))
    return np.concatenate(rows, axis=1).astype("<u2").view(np.uint8).reshape(-1)
