"""OpenEXR images in and out: the one place FaceLight touches the OpenEXR binding.

Two backends (docs/exr.md): the OpenEXR binding, normally, and the built-in numpy + zlib codec
(`exr_codec`) where the process already holds another OpenEXR core library in its global symbol
scope (a Blender that links its own OpenEXR: the binding's calls would bind to it; found by
symbol and version, `openexr_clash()`), or when FACELIGHT_EXR_BACKEND=builtin (=openexr forces
the binding). `backend()` says which one is in use; the binding is imported only when it is the
one used.

Conventions (docs/exr.md): arrays are (H, W) or (H, W, C), row 0 = top row of the image (the
smallest y of the data window), linear values. Bad files raise FaceLightError with a one-line
message naming the file. Writes are atomic and byte-deterministic.

Two things about the OpenEXR 3.5 Python binding shape this module:

* a truncated file does not raise on open: the binding prints warnings to stderr and returns a
  File with zero parts (so `channels()` fails with "file has 0 parts"); and `header_only=True`
  gives no pixel types (`Channel.type()` fails without pixels). So the header is also parsed here
  (`_scan`), which gives the pixel types cheaply and checks the chunk offset table against the file
  size, catching truncated and half-written files before the binding sees them.
* `File(header, channels).write()` silently writes wrong pixels for non-contiguous arrays (a
  slice like `rgb[..., 0]`), so every channel is made contiguous before writing.
"""

from __future__ import annotations

import ctypes
import functools
import os
import struct
import sys
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..base.atomic import atomic_path
from ..base.errors import FaceLightError
from . import exr_codec

_exr = None            # the OpenEXR module, once imported (never inside a real Blender)
_exr_missing = False   # set when importing it failed

__all__ = [
    "ExrInfo", "NonFinite", "exr_info", "read_exr", "write_exr", "list_layers", "nonfinite_report",
    "check_image", "HALF_MAX", "backend", "backend_reason", "openexr_clash", "loaded_openexr_core",
]

HALF_MAX = 65504.0
_MAGIC = b"\x76\x2f\x31\x01"
# scanlines per chunk for the compression codes of the EXR 2 spec (others: not checked)
_LINES_PER_CHUNK = {0: 1, 1: 1, 2: 1, 3: 16, 4: 32, 5: 16, 6: 32, 7: 32, 8: 32, 9: 256}
# the names exr_info reports (as the binding's enum, without _COMPRESSION)
_COMPRESSION_NAMES = {0: "NO", 1: "RLE", 2: "ZIPS", 3: "ZIP", 4: "PIZ", 5: "PXR24", 6: "B44",
                      7: "B44A", 8: "DWAA", 9: "DWAB", 10: "HTJ2K256", 11: "HTJ2K32", 12: "LJ2K",
                      13: "ZSTD"}
_COMPRESSIONS = {
    "NONE": "NO_COMPRESSION", "RLE": "RLE_COMPRESSION", "ZIPS": "ZIPS_COMPRESSION",
    "ZIP": "ZIP_COMPRESSION", "PIZ": "PIZ_COMPRESSION", "PXR24": "PXR24_COMPRESSION",
    "B44": "B44_COMPRESSION", "B44A": "B44A_COMPRESSION", "DWAA": "DWAA_COMPRESSION",
    "DWAB": "DWAB_COMPRESSION", "ZSTD": "ZSTD_COMPRESSION",
}


@dataclass
class ExrInfo:
    width: int
    height: int
    channels: list[str]
    pixel_types: dict[str, str]  # channel -> 'half' | 'float' | 'uint'
    # extras (not part of the contract's positional fields)
    parts: int = 1
    part_names: list[str] = field(default_factory=list)
    compression: str = ""
    tiled: bool = False


@dataclass
class NonFinite:
    count: int    # number of NaN or +-inf values
    first: tuple  # index of the first one in C order: (row, col) or (row, col, channel)
    nan: int = 0
    inf: int = 0


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _err(path, message: str) -> FaceLightError:
    return FaceLightError(_one_line(message), str(path))


# ---------------------------------------------------------------------------------------------
# backend choice

BACKEND_ENV = "FACELIGHT_EXR_BACKEND"


def loaded_openexr_core(platform: str = sys.platform) -> str | None:
    """The version ("3.1.5") of an OpenEXR core library already in this process's global symbol
    scope, found by its `exr_get_library_version` symbol; None when there is none.

    Linux and macOS: dlsym over the global scope (the executable and what it links, and libraries
    loaded RTLD_GLOBAL). Python loads extension modules RTLD_LOCAL, so the binding's own copy is
    not seen here, nor the libraries of the bpy module. Windows: None, since a DLL's imports bind
    to the DLL it names, so another OpenEXR in the process cannot take the binding's calls."""
    if platform.startswith("win"):
        return None
    try:
        fn = ctypes.CDLL(None).exr_get_library_version
    except (OSError, AttributeError):
        return None
    fn.restype = None
    fn.argtypes = [ctypes.POINTER(ctypes.c_int)] * 3 + [ctypes.POINTER(ctypes.c_char_p)]
    major, minor, patch, extra = ctypes.c_int(), ctypes.c_int(), ctypes.c_int(), ctypes.c_char_p()
    fn(ctypes.byref(major), ctypes.byref(minor), ctypes.byref(patch), ctypes.byref(extra))
    tail = (extra.value or b"").decode("ascii", "replace")
    return f"{major.value}.{minor.value}.{patch.value}{tail}"


@functools.lru_cache(maxsize=1)
def _binding_version() -> str | None:
    """The installed binding's version, from its metadata: without importing it (read once: a
    metadata lookup walks sys.path, and backend() runs for every file)."""
    try:
        return metadata.version("OpenEXR")
    except metadata.PackageNotFoundError:
        return None


def openexr_clash() -> str | None:
    """Why the binding must not be used in this process, or None. It must not when another OpenEXR
    core of a different version is in the global symbol scope: the binding exports its own exr_*
    functions with default visibility, so the dynamic linker binds its calls to the loaded copy
    (in Debian's Blender 4.3, OpenEXR 3.1 under the binding's 3.5: writes fail, then segfault,
    and reading a Blender-written file crashes). The same version is the same code: no clash."""
    loaded = loaded_openexr_core()
    if loaded is None:
        return None
    mine = _binding_version()
    if mine is not None and loaded.split("-")[0] == mine.split("+")[0]:
        return None
    return (f"this process already holds OpenEXR core {loaded} in its global symbol scope and the "
            f"binding is {mine or 'of unknown version'}: the binding's calls would bind to the loaded copy")


def _load_binding() -> bool:
    global _exr, _exr_missing
    if _exr is None and not _exr_missing:
        try:
            import OpenEXR
        except ImportError:
            _exr_missing = True
        else:
            _exr = OpenEXR
    return _exr is not None


def backend() -> str:
    """'openexr' (the binding) or 'builtin' (exr_codec), chosen at each call: the environment
    variable FACELIGHT_EXR_BACKEND (builtin | openexr) if set, else 'builtin' when the process
    holds a clashing OpenEXR (`openexr_clash`, a dlsym: checked before the binding is imported)
    or the binding cannot be imported, else 'openexr'."""
    return _choose()[0]


def backend_reason() -> str:
    """One line on why backend() chose what it did (for logs and the smoke test)."""
    which, why = _choose()
    return f"{which}: {why}"


def _choose() -> tuple[str, str]:
    forced = os.environ.get(BACKEND_ENV, "").strip().lower()
    if forced in ("builtin", "openexr"):
        return forced, f"forced by {BACKEND_ENV}"
    if forced:
        raise FaceLightError(f"{BACKEND_ENV}={forced!r} is not a backend (use builtin or openexr)")
    clash = openexr_clash()
    if clash:
        return "builtin", clash
    if not _load_binding():
        return "builtin", "the OpenEXR binding is not installed"
    return "openexr", "no other OpenEXR core in the global symbol scope"


def _require_binding(path):
    if not _load_binding():
        raise _err(path, "the OpenEXR Python module is not installed (pip install OpenEXR, or "
                         f"set {BACKEND_ENV}=builtin)")


# ---------------------------------------------------------------------------------------------
# header scan (pure Python): pixel types and a truncation check without decoding pixels


@dataclass
class _Part:
    name: str = ""
    channels: dict = field(default_factory=dict)  # name -> (pixel type str, xs, ys)
    data_window: tuple | None = None              # (xmin, ymin, xmax, ymax)
    compression: int = -1
    storage: str = ""
    chunk_count: int | None = None
    tiles: tuple | None = None                    # (xsize, ysize, mode byte)


def _parse_chlist(value: bytes, path) -> dict:
    return {name: (kind, xs, ys) for name, kind, xs, ys in exr_codec.channel_list(value, path)}


def _part_of(attrs: dict, path) -> _Part:
    """The fields FaceLight reads from one part's attributes (exr_codec.attributes)."""
    part = _Part()
    for name, (typ, value) in attrs.items():
        n = len(value)
        if name == "channels" and typ == "chlist":
            part.channels = _parse_chlist(value, path)
        elif name == "dataWindow" and typ == "box2i" and n == 16:
            part.data_window = struct.unpack("<iiii", value)
        elif name == "compression" and n == 1:
            part.compression = value[0]
        elif name == "type" and typ == "string":
            part.storage = value.decode("latin-1")
        elif name == "name" and typ == "string":
            part.name = value.decode("latin-1")
        elif name == "chunkCount" and n == 4:
            part.chunk_count, = struct.unpack("<i", value)
        elif name == "tiles" and typ == "tiledesc" and n == 9:
            part.tiles = struct.unpack("<IIB", value)
    if part.data_window is None or not part.channels:
        raise _err(path, "not a readable OpenEXR file (header has no dataWindow or channels)")
    return part


def _parse_headers(head: bytes, multipart: bool, long_names: bool, path):
    headers, pos = exr_codec.header_list(head, multipart, 256 if long_names else 32, path)
    return [_part_of(attrs, path) for attrs in headers], pos


def _scan(path) -> list[_Part]:
    """Parse the headers and check the chunk offset table against the file size."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as fh:
            head = fh.read(min(size, 1 << 20))
            if len(head) < 8 or head[:4] != _MAGIC:
                raise _err(path, "not an OpenEXR file (no EXR magic number)")
            version, = struct.unpack_from("<I", head, 4)
            multipart, long_names = bool(version & 0x1000), bool(version & 0x400)
            if version & 0xFF != 2:
                raise _err(path, f"not a readable OpenEXR file (file format version {version & 0xFF})")
            try:
                parts, pos = _parse_headers(head, multipart, long_names, path)
            except FaceLightError:
                if len(head) == size:
                    raise
                fh.seek(0)  # a header over 1 MiB (big preview image): parse the whole file
                head = fh.read()
                parts, pos = _parse_headers(head, multipart, long_names, path)
            if not multipart and version & 0x200:
                parts[0].storage = parts[0].storage or "tiledimage"
            _check_offsets(fh, path, size, pos, parts, multipart)
    except OSError as e:
        if isinstance(e, FileNotFoundError):
            raise _err(path, "file not found") from None
        if isinstance(e, IsADirectoryError):
            raise _err(path, "is a folder, not an OpenEXR file") from None
        raise _err(path, f"cannot read: {e.strerror or e}") from None
    return parts


def _check_offsets(fh, path, size: int, pos: int, parts: list[_Part], multipart: bool) -> None:
    counts = []
    for p in parts:
        xmin, ymin, xmax, ymax = p.data_window
        if xmax < xmin or ymax < ymin:
            raise _err(path, f"not a readable OpenEXR file (empty data window {p.data_window})")
        if p.chunk_count is not None:
            counts.append(p.chunk_count)
        elif not p.storage.startswith("tiled") and not p.storage.startswith("deep") \
                and p.compression in _LINES_PER_CHUNK:
            lines = _LINES_PER_CHUNK[p.compression]
            counts.append(-(-(ymax - ymin + 1) // lines))
        elif p.storage == "tiledimage" and p.tiles is not None and p.tiles[2] & 0x0F == 0 \
                and p.tiles[0] > 0 and p.tiles[1] > 0:  # one level: a plain grid of tiles
            counts.append(-(-(xmax - xmin + 1) // p.tiles[0]) * -(-(ymax - ymin + 1) // p.tiles[1]))
        else:
            return  # mip/rip-mapped tiles or newer codecs: leave the check to the binding
    total = sum(counts)
    if total <= 0 or pos + 8 * total > size:
        raise _err(path, "truncated OpenEXR file (offset table cut short)")
    fh.seek(pos)
    offsets = np.frombuffer(fh.read(8 * total), dtype="<i8")
    table_end = pos + 8 * total
    bad = (offsets < table_end) | (offsets >= size)
    if bad.any():
        raise _err(path, f"truncated or incomplete OpenEXR file ({int(bad.sum())} of {total} "
                         f"chunks missing, file is {size} bytes)")
    # the chunk that starts last must end inside the file
    start = int(offsets.max())
    k = int(np.argmax(offsets))
    part_i = int(np.searchsorted(np.cumsum(counts), k, side="right"))
    p = parts[part_i]
    lead = (4 if multipart else 0) + (16 if p.storage.startswith("tiled") else 4)
    fh.seek(start + lead)
    raw = fh.read(4)
    if p.storage.startswith("deep") or len(raw) < 4:
        if len(raw) < 4:
            raise _err(path, f"truncated OpenEXR file (last chunk cut, file is {size} bytes)")
        return
    packed, = struct.unpack("<i", raw)
    if packed < 0 or start + lead + 4 + packed > size:
        raise _err(path, f"truncated OpenEXR file (last chunk needs {start + lead + 4 + packed} "
                         f"bytes, file is {size})")


def _compression_name(code: int) -> str:
    return _COMPRESSION_NAMES.get(code, str(code))


def _pick_part(path, parts: list[_Part], part: int | str) -> int:
    if isinstance(part, str):
        names = [p.name for p in parts]
        if part not in names:
            raise _err(path, f"no part named {part!r} (parts: {', '.join(map(repr, names))})")
        return names.index(part)
    if not (-len(parts) <= int(part) < len(parts)):
        raise _err(path, f"no part {part} (file has {len(parts)} part(s))")
    return int(part) % len(parts)


# ---------------------------------------------------------------------------------------------
# public API


def exr_info(path, *, part: int | str = 0) -> ExrInfo:
    """Size, channel names and pixel types of one part (the first by default), from the header.

    Reads no pixels; also checks the chunk offset table so a truncated file fails here.
    """
    parts = _scan(path)
    i = _pick_part(path, parts, part)
    p = parts[i]
    xmin, ymin, xmax, ymax = p.data_window
    names = sorted(p.channels)
    return ExrInfo(width=xmax - xmin + 1, height=ymax - ymin + 1, channels=names,
                   pixel_types={c: p.channels[c][0] for c in names}, parts=len(parts),
                   part_names=[q.name for q in parts], compression=_compression_name(p.compression),
                   tiled=p.storage.startswith("tiled"))


def default_channels(names: Iterable[str]) -> list[str]:
    """The channels read when none are asked for: R,G,B(,A) if present, else Y, else the only
    channel, else all of them sorted."""
    names = set(names)
    if {"R", "G", "B"} <= names:
        return ["R", "G", "B", "A"] if "A" in names else ["R", "G", "B"]
    if "Y" in names:
        return ["Y"]
    return sorted(names)


def list_layers(path, *, part: int | str = 0) -> list[str]:
    """Layer/pass names of a (Blender multilayer) file: the channel names up to their last dot,
    e.g. 'ViewLayer.Combined' for 'ViewLayer.Combined.R'; '' stands for undotted channels."""
    seen = []
    for name in exr_info(path, part=part).channels:
        layer = name.rpartition(".")[0]
        if layer not in seen:
            seen.append(layer)
    return seen


def _resolve_channels(path, present: Sequence[str], channels, layer: str | None) -> list[str]:
    if channels is None:
        if layer is None:
            return default_channels(present)
        prefix = f"{layer}." if layer else ""
        inside = [c[len(prefix):] for c in present
                  if c.startswith(prefix) and (layer or "." not in c) and c != prefix]
        if not inside:
            raise _err(path, f"no layer {layer!r} (layers: "
                             f"{', '.join(repr(x) for x in sorted({c.rpartition('.')[0] for c in present}))})")
        return [prefix + c for c in default_channels(inside)]
    wanted = [channels] if isinstance(channels, str) else list(channels)
    if not wanted:
        raise _err(path, "no channels requested")
    if layer:
        wanted = [f"{layer}.{c}" for c in wanted]
    missing = [c for c in wanted if c not in present]
    if missing:
        shown = ", ".join(present) if len(present) <= 24 else ", ".join(present[:24]) + ", ..."
        raise _err(path, f"missing channel{'s' if len(missing) > 1 else ''} "
                         f"{', '.join(missing)} (channels present: {shown or 'none'})")
    return wanted


def read_exr(path, channels=None, *, allow_nonfinite: bool = False, dtype=np.float32,
             part: int | str = 0, layer: str | None = None) -> np.ndarray:
    """Pixels of `channels` of one part: (H, W) for one channel, (H, W, C) otherwise; row 0 = top.

    `channels`: None (R,G,B[,A] / Y / the only channel / all sorted), a name, or a list of names
    (full names for multilayer files, e.g. 'ViewLayer.Combined.R'). `layer`: a layer prefix such
    as 'ViewLayer.Combined'; channel names are then relative to it. `dtype=None` keeps the stored
    type. NaN/inf raise FaceLightError unless `allow_nonfinite`.
    """
    parts = _scan(path)
    i = _pick_part(path, parts, part)
    p = parts[i]
    if p.storage.startswith("deep"):
        raise _err(path, "deep OpenEXR images are not supported")
    present = sorted(p.channels)
    wanted = _resolve_channels(path, present, channels, layer)
    sub = [c for c in wanted if p.channels[c][1:] != (1, 1)]
    if sub:
        raise _err(path, f"channel {sub[0]} is subsampled {p.channels[sub[0]][1:]}; not supported")
    planes = _read_planes(path, i, wanted)
    xmin, ymin, xmax, ymax = p.data_window
    shape = (ymax - ymin + 1, xmax - xmin + 1)
    for c, a in zip(wanted, planes):
        if a.shape != shape:
            raise _err(path, f"channel {c} has {a.shape} pixels, header says {shape}")
    if dtype is None:
        dtype = np.result_type(*planes)
    out = planes[0].astype(dtype, copy=True) if len(planes) == 1 else \
        np.stack([a.astype(dtype, copy=False) for a in planes], axis=-1)
    if not allow_nonfinite and out.dtype.kind == "f":
        bad = nonfinite_report(out)
        if bad is not None:
            raise _err(path, _nonfinite_message(bad, wanted))
    return out


def read_layers(path: Path, layers: list[str], channels=("R", "G", "B")) -> dict[str, np.ndarray]:
    """Several layers of one of Blender's multilayer EXRs (Cycles renders) in one decode: read_exr
    decodes the whole file for each part it returns, and a raw render has one part per light
    group. Blender 5.0 writes each layer as its own part; Blender 4.x writes one part that holds
    every layer's channels ("ViewLayer.Combined_lg00.R"): both are read. Without the OpenEXR
    binding, or where it clashes (backend() is 'builtin'), part by part through read_exr. A
    one-channel layer keeps its channel axis."""
    if backend() != "openexr":
        single = exr_info(path).parts == 1
        out = {name: read_exr(path, list(channels), part=0 if single else name, layer=name) for name in layers}
        return {name: a[..., None] if a.ndim == 2 else a for name, a in out.items()}  # one channel: (H, W, 1)
    f = _exr.File(str(path), separate_channels=True)
    parts = {part.name(): part for part in f.parts}
    out = {}
    for name in layers:
        if name in parts:
            ch = parts[name].channels
        elif len(f.parts) == 1:  # Blender 4.x: one part, every layer's channels
            ch = f.parts[0].channels
        else:
            ch = {}
        if any(f"{name}.{c}" not in ch for c in channels):
            raise FaceLightError(f"Cycles render has no pass {name!r}", str(path))
        out[name] = np.stack([np.asarray(ch[f"{name}.{c}"].pixels, dtype=np.float32) for c in channels], axis=-1)
    return out


def _read_planes(path, part_index: int, wanted: list[str]) -> list[np.ndarray]:
    if backend() == "builtin":
        try:
            planes = exr_codec.read(path, wanted, part=part_index)
        except FaceLightError:
            raise
        except (ValueError, IndexError, KeyError, struct.error, MemoryError) as e:
            raise _err(path, f"unreadable OpenEXR file ({_one_line(e)})") from None
        return [planes[c] for c in wanted]
    _require_binding(path)
    try:
        f = _exr.File(str(path), separate_channels=True)
        if len(f.parts) <= part_index:
            raise _err(path, "truncated or corrupt OpenEXR pixel data (the OpenEXR library could "
                             "not read it)")
        chans = f.parts[part_index].channels
        return [np.asarray(chans[c].pixels) for c in wanted]
    except FaceLightError:
        raise
    except (RuntimeError, ValueError, KeyError, IndexError, OSError) as e:
        raise _err(path, f"unreadable OpenEXR file ({_one_line(e)})") from None


def _nonfinite_message(bad: NonFinite, names: Sequence[str]) -> str:
    where = f"row {bad.first[0]}, col {bad.first[1]}"
    if len(bad.first) > 2:
        where += f", channel {names[bad.first[2]]}"
    elif len(names) == 1:
        where += f", channel {names[0]}"
    kinds = ", ".join(k for k, n in (("NaN", bad.nan), ("inf", bad.inf)) if n)
    return f"{bad.count} non-finite value{'s' if bad.count != 1 else ''} ({kinds}); first at {where}"


def nonfinite_report(array) -> NonFinite | None:
    """None if every value is finite, else the count and the index of the first NaN/inf."""
    a = np.asarray(array)
    if a.dtype.kind not in "fc":
        return None
    finite = np.isfinite(a)
    if finite.all():
        return None
    bad = ~finite
    count = int(bad.sum())
    nan = int(np.isnan(a).sum())
    first = tuple(int(x) for x in np.unravel_index(int(np.argmax(bad)), a.shape))
    return NonFinite(count=count, first=first, nan=nan, inf=count - nan)


def _compression_key(compression, path) -> str:
    """'ZIP', 'NONE', ... from a name ('zip', 'ZIP_COMPRESSION') or an OpenEXR.Compression."""
    if not isinstance(compression, str):
        try:  # an OpenEXR.Compression member
            code = int(compression)
        except (TypeError, ValueError):
            raise _err(path, f"unknown compression {compression!r}") from None
        key = {0: "NONE"}.get(code, _COMPRESSION_NAMES.get(code, ""))
    else:
        key = compression.upper().replace("_COMPRESSION", "")
        key = "NONE" if key == "NO" else key
    if key not in _COMPRESSIONS:
        raise _err(path, f"unknown compression {compression!r} (use one of {', '.join(_COMPRESSIONS)})")
    return key


def write_exr(path, array, *, channels=None, half: bool = False, compression="ZIP",
              allow_nonfinite: bool = False) -> Path:
    """Write (H, W[, C]) pixels as a single-part scanline EXR, atomically; return the path.

    Default names: C=1 -> Y, 3 -> R,G,B, 4 -> R,G,B,A; other C need `channels`. float64 is stored
    as float32 (or half with `half=True`); uint32 is stored as uint; other integer types are
    refused. Same array -> same bytes (no timestamps or other varying attributes).
    With the built-in backend (inside Blender) only NONE, ZIPS and ZIP can be written.
    """
    which = backend()
    key = _compression_key(compression, path)
    if which == "builtin":
        if key not in exr_codec.WRITE_COMPRESSIONS:
            raise _err(path, f"compression {key} is not supported by the built-in writer (used "
                             f"inside Blender); use {', '.join(exr_codec.WRITE_COMPRESSIONS)}")
    else:
        _require_binding(path)
    a = np.asarray(array)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[0] < 1 or a.shape[1] < 1 or a.shape[2] < 1:
        raise _err(path, f"cannot write an array of shape {np.shape(array)} (want (H, W) or (H, W, C))")
    h, w, c = a.shape
    if channels is None:
        names = {1: ["Y"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}.get(c)
        if names is None:
            raise _err(path, f"{c} channels need explicit channel names (channels=[...])")
    else:
        names = [channels] if isinstance(channels, str) else list(channels)
        if len(names) != c:
            raise _err(path, f"{len(names)} channel names for {c} channels")
        if len(set(names)) != len(names) or not all(isinstance(n, str) and n and n.isprintable()
                                                     for n in names):
            raise _err(path, f"channel names must be unique, non-empty and printable: {names}")
    if a.dtype.kind == "f" and a.dtype.itemsize in (2, 4, 8):
        target = np.float16 if half else np.float32
        if not allow_nonfinite:
            bad = nonfinite_report(a)
            if bad is not None:
                raise _err(path, "refusing to write " + _nonfinite_message(bad, names))
            limit = HALF_MAX if half else float(np.finfo(np.float32).max)
            if a.dtype.itemsize > np.dtype(target).itemsize:
                over = np.abs(a) > limit
                if over.any():
                    r, col, ch = np.unravel_index(int(np.argmax(over)), a.shape)
                    raise _err(path, f"{int(over.sum())} values exceed the {'half' if half else 'float'} "
                                     f"range ({limit:g}); first {float(a[r, col, ch]):g} at row {r}, "
                                     f"col {col}, channel {names[ch]}"
                                     + (" (write float instead)" if half else ""))
        with np.errstate(over="ignore"):
            a = a.astype(target, copy=False)
    elif a.dtype == np.uint32:
        pass
    else:
        raise _err(path, f"cannot write pixels of type {a.dtype} (use float16/float32/float64, or "
                         f"uint32; convert 8-bit images to linear float first)")
    pixels = {n: np.ascontiguousarray(a[:, :, k]) for k, n in enumerate(names)}
    if which == "builtin":
        header = {"backend": "builtin", "compression": key}
    else:
        header = {"backend": "openexr", "compression": getattr(_exr.Compression, _COMPRESSIONS[key]),
                  "type": _exr.scanlineimage}
    try:
        with atomic_path(path, suffix=".exr.tmp") as tmp:
            _encode(tmp, header, pixels)
    except FaceLightError:
        raise
    except (RuntimeError, ValueError, OSError) as e:
        raise _err(path, f"cannot write OpenEXR file ({_one_line(e)})") from None
    return Path(path)


def _encode(tmp: Path, header: dict, pixels: dict) -> None:
    header = dict(header)
    if header.pop("backend") == "builtin":
        exr_codec.write(tmp, pixels, header["compression"])
    else:
        _exr.File(header, pixels).write(str(tmp))


def check_image(path, expected_size=None, channels=None, *, label: str | None = None,
                part: int | str = 0) -> list[str]:
    """Problems of one image as short strings (empty list: fine), for the capture validator.

    `expected_size` is (width, height); `channels` the names that must be present; `label` is
    appended in parentheses to the size message, e.g. "camera cam03". Messages do not repeat the
    file name: the caller prefixes it. Checks: readable, size, channels, NaN/inf in all channels.
    """
    problems = []
    try:
        info = exr_info(path, part=part)
    except FaceLightError as e:
        return [e.message]
    if expected_size is not None:
        ew, eh = (int(x) for x in expected_size)
        if (info.width, info.height) != (ew, eh):
            problems.append(f"is {info.width}x{info.height}, expected {ew}x{eh}"
                            + (f" ({label})" if label else ""))
    if channels is not None:
        wanted = [channels] if isinstance(channels, str) else list(channels)
        missing = [c for c in wanted if c not in info.channels]
        if missing:
            problems.append(f"missing channel{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                            f"(has {', '.join(info.channels) or 'none'})")
    try:
        names = info.channels
        pix = read_exr(path, names, allow_nonfinite=True, dtype=None, part=part)
    except FaceLightError as e:
        problems.append(e.message)
        return problems
    bad = nonfinite_report(pix)  # uint channels, cast to float, are always finite
    if bad is not None:
        problems.append(_nonfinite_message(bad, names))
    return problems
