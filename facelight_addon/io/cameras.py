"""Camera importers: COLMAP sparse models and OpenCV calibration files -> lists of `Camera`.

Entry points: `load_colmap(path)`, `load_opencv(path)` and `load_cameras(path)` (dispatches on
the file or folder). Every importer returns `Camera`s in FaceLight's conventions (see camera.py):
OpenCV pixel coordinates with pixel centres at integers, world_to_camera in OpenCV camera axes
(x right, y down, z forward), distortion (k1, k2, p1, p2, k3). Bad input raises FaceLightError
whose `where` names the file and the line (text formats), the byte offset (binary) or the field.

Pixel-centre conventions, per format:

- COLMAP puts the upper-left image corner at (0, 0) and the centre of the upper-left pixel at
  (0.5, 0.5) (COLMAP documentation, feature import: "by convention the upper left corner of an
  image has coordinate (0, 0) and the center of the upper left most pixel has coordinate
  (0.5, 0.5)"; the FAQ on OpenCV calibrations states cx_colmap = cx_opencv + 0.5). So on import
  cx = cx_colmap - 0.5 and cy = cy_colmap - 0.5; focal lengths and distortion are unchanged.
  COLMAP's camera axes are OpenCV's, and images.txt/bin store world-to-camera poses as a unit
  quaternion (QW, QX, QY, QZ) and a translation: X_cam = R(q) X_world + t.
- OpenCV calibrations (cv::calibrateCamera, cv::FileStorage) use pixel centres at integers, as
  FaceLight does: K is taken as it is. R/T (or rvec/tvec) map world to camera: X_cam = R X + T.
"""

from __future__ import annotations

import json
import math
import re
import struct
from pathlib import Path

import numpy as np

from ..base.errors import FaceLightError
from ..geometry.camera import Camera

__all__ = ["load_cameras", "load_colmap", "load_opencv", "COLMAP_SUPPORTED_MODELS", "COLMAP_PIXEL_CENTRE"]

#: COLMAP pixel coordinate of the centre of the upper-left pixel (OpenCV: 0).
COLMAP_PIXEL_CENTRE = 0.5

# --- COLMAP ---------------------------------------------------------------------------------
#: model id -> (name, number of parameters), as COLMAP numbers them (sensor/models.h).
_COLMAP_MODELS = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
_COLMAP_PARAM_NAMES = {
    "SIMPLE_PINHOLE": "f, cx, cy",
    "PINHOLE": "fx, fy, cx, cy",
    "SIMPLE_RADIAL": "f, cx, cy, k",
    "RADIAL": "f, cx, cy, k1, k2",
    "OPENCV": "fx, fy, cx, cy, k1, k2, p1, p2",
}
COLMAP_SUPPORTED_MODELS = tuple(_COLMAP_PARAM_NAMES)
_COLMAP_NPARAMS = {name: n for name, n in _COLMAP_MODELS.values()}


def _colmap_intrinsics(model: str, params, where: str):
    """COLMAP model parameters -> (K in OpenCV pixels, distortion k1, k2, p1, p2, k3)."""
    if model not in _COLMAP_PARAM_NAMES:
        raise FaceLightError(f"COLMAP camera model {model} is not supported "
                             f"(supported: {', '.join(COLMAP_SUPPORTED_MODELS)})", where)
    p = [float(v) for v in params]
    if len(p) != _COLMAP_NPARAMS[model]:
        raise FaceLightError(f"COLMAP model {model} needs {_COLMAP_NPARAMS[model]} parameters "
                             f"({_COLMAP_PARAM_NAMES[model]}), got {len(p)}", where)
    dist = np.zeros(5)
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist[: len(p) - 3] = p[3:]  # k (SIMPLE_RADIAL) or k1, k2 (RADIAL)
    else:  # PINHOLE, OPENCV
        fx, fy, cx, cy = p[:4]
        dist[:4] = p[4:] + [0.0] * (8 - len(p))
    if not all(math.isfinite(v) for v in p) or not (fx > 0 and fy > 0):
        raise FaceLightError(f"COLMAP {model} parameters must be finite with positive focal lengths (got {p})",
                             where)
    K = np.array([[fx, 0.0, cx - COLMAP_PIXEL_CENTRE], [0.0, fy, cy - COLMAP_PIXEL_CENTRE], [0.0, 0.0, 1.0]])
    return K, dist


def _quaternion_to_rotation(q, where: str) -> np.ndarray:
    """Unit quaternion (w, x, y, z), Hamilton convention as COLMAP stores it -> rotation matrix."""
    q = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not (math.isfinite(n) and n > 1e-12):
        raise FaceLightError(f"quaternion QW QX QY QZ = {q.tolist()} is not a rotation", where)
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _camera_name_from_image(image_name: str) -> str:
    """COLMAP image names are paths relative to the image folder: drop the extension only."""
    p = Path(image_name.replace("\\", "/"))
    return str(p.with_suffix("")) if p.suffix else str(p)


def _parse_numbers(tokens, kind, where, field):
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise FaceLightError(f"{field} must be {'integers' if kind is int else 'numbers'}, got {' '.join(tokens)!r}",
                             where) from None


def _read_colmap_cameras_txt(path: Path) -> dict:
    cams = {}
    for lineno, line in enumerate(_read_text(path).splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{lineno}"
        tok = line.split()
        if len(tok) < 4:
            raise FaceLightError(f"camera line needs CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {line!r}", where)
        (cid,) = _parse_numbers(tok[:1], int, where, "CAMERA_ID")
        w, h = _parse_numbers(tok[2:4], int, where, "WIDTH, HEIGHT")
        params = _parse_numbers(tok[4:], float, where, "PARAMS")
        if cid in cams:
            raise FaceLightError(f"CAMERA_ID {cid} appears twice", where)
        cams[cid] = (tok[1].upper(), w, h, params, where)
    return cams


def _read_colmap_images_txt(path: Path) -> list:
    """(image_id, qvec, tvec, camera_id, name, where) per image. Like COLMAP's reader, the line after
    an image line is its POINTS2D line, whatever it holds (it is empty for images without points)."""
    lines = _read_text(path).splitlines()
    images, i = [], 0
    while i < len(lines):
        line = lines[i].strip()
        lineno = i + 1
        i += 1
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{lineno}"
        tok = line.split(maxsplit=9)
        if len(tok) < 10:
            raise FaceLightError("image line needs IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                                 f"got {len(tok)} fields", where)
        (iid,) = _parse_numbers(tok[:1], int, where, "IMAGE_ID")
        qt = _parse_numbers(tok[1:8], float, where, "QW QX QY QZ TX TY TZ")
        (cid,) = _parse_numbers(tok[8:9], int, where, "CAMERA_ID")
        images.append((iid, qt[:4], qt[4:], cid, tok[9].strip(), where))
        i += 1  # skip the POINTS2D line
    return images


class _Bin:
    """Little-endian reader over bytes that names the file and offset when it runs out."""

    def __init__(self, path: Path):
        self.path = path
        self.data = _read_bytes(path)
        self.pos = 0

    def where(self, pos=None) -> str:
        return f"{self.path}: byte {self.pos if pos is None else pos}"

    def read(self, fmt: str, what: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise FaceLightError(f"file ends inside {what} (truncated; {len(self.data)} bytes)", self.where())
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def skip(self, size: int, what: str):
        if self.pos + size > len(self.data):
            raise FaceLightError(f"file ends inside {what} (truncated; {len(self.data)} bytes)", self.where())
        self.pos += size

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise FaceLightError(f"file ends inside {what} (no terminating NUL)", self.where())
        raw = self.data[self.pos:end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise FaceLightError(f"{what} is not UTF-8", self.where(end - len(raw))) from None

    def finish(self):
        if self.pos != len(self.data):
            raise FaceLightError(f"{len(self.data) - self.pos} unexpected bytes after the last record",
                                 self.where())


_MAX_RECORDS = 10_000_000  # a count above this is a corrupt header, not a rig


def _read_colmap_cameras_bin(path: Path) -> dict:
    b = _Bin(path)
    (n,) = b.read("Q", "the camera count")
    if n > _MAX_RECORDS:
        raise FaceLightError(f"camera count {n} is not plausible (corrupt file?)", b.where(0))
    cams = {}
    for k in range(n):
        start = b.pos
        cid, model_id, w, h = b.read("iiQQ", f"camera record {k}")
        where = b.where(start)
        if model_id not in _COLMAP_MODELS:
            raise FaceLightError(f"camera {cid}: unknown COLMAP model id {model_id}", where)
        name, nparams = _COLMAP_MODELS[model_id]
        params = list(b.read(f"{nparams}d", f"the parameters of camera {cid}"))
        if cid in cams:
            raise FaceLightError(f"CAMERA_ID {cid} appears twice", where)
        cams[cid] = (name, w, h, params, where)
    b.finish()
    return cams


def _read_colmap_images_bin(path: Path) -> list:
    b = _Bin(path)
    (n,) = b.read("Q", "the image count")
    if n > _MAX_RECORDS:
        raise FaceLightError(f"image count {n} is not plausible (corrupt file?)", b.where(0))
    images = []
    for k in range(n):
        start = b.pos
        rec = b.read("I7dI", f"image record {k}")
        name = b.cstring(f"the name of image {rec[0]}")
        (npts,) = b.read("Q", f"the point count of image {rec[0]}")
        b.skip(24 * npts, f"the POINTS2D of image {rec[0]}")  # x, y (double), POINT3D_ID (int64)
        images.append((rec[0], list(rec[1:5]), list(rec[5:8]), rec[8], name, b.where(start)))
    b.finish()
    return images


def _colmap_folder(path: Path) -> tuple[Path, str]:
    """The model folder and 'bin' or 'txt' (binary preferred when both exist, as COLMAP does)."""
    folder = path if path.is_dir() else path.parent
    for ext in ("bin", "txt"):
        if (folder / f"cameras.{ext}").is_file() and (folder / f"images.{ext}").is_file():
            return folder, ext
    for sub in ("sparse/0", "sparse", "0"):
        if (folder / sub).is_dir() and folder / sub != folder:
            try:
                return _colmap_folder(folder / sub)
            except FaceLightError:
                pass
    raise FaceLightError("not a COLMAP sparse model: expected cameras.bin + images.bin or cameras.txt + images.txt",
                         str(path))


def load_colmap(path) -> list[Camera]:
    """Cameras of a COLMAP sparse model: one `Camera` per registered image, sorted by name.

    `path`: the model folder (or any file in it, or a folder holding `sparse/0`). Binary files
    are preferred over text when both exist. Camera names are the image names without their
    extension (`cam00.png` -> `cam00`, `rig/cam00.jpg` -> `rig/cam00`); they must be unique.
    Supported models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV; a registered image
    on any other model is an error naming the model. Principal points move by -0.5 px (COLMAP
    centres pixels at +0.5, see the module docstring); poses are world-to-camera in OpenCV axes.
    """
    folder, ext = _colmap_folder(Path(path))
    if ext == "bin":
        cams = _read_colmap_cameras_bin(folder / "cameras.bin")
        images = _read_colmap_images_bin(folder / "images.bin")
    else:
        cams = _read_colmap_cameras_txt(folder / "cameras.txt")
        images = _read_colmap_images_txt(folder / "images.txt")
    if not images:
        raise FaceLightError("the model has no registered images", str(folder / f"images.{ext}"))
    out, seen = [], {}
    for iid, q, t, cid, image_name, where in images:
        if cid not in cams:
            raise FaceLightError(f"image {image_name!r} uses CAMERA_ID {cid}, which cameras.{ext} does not define",
                                 where)
        model, w, h, params, cam_where = cams[cid]
        if not (w > 0 and h > 0):
            raise FaceLightError(f"camera {cid}: WIDTH and HEIGHT must be positive (got {w} x {h})", cam_where)
        K, dist = _colmap_intrinsics(model, params, cam_where)
        if not all(math.isfinite(v) for v in t):
            raise FaceLightError(f"image {image_name!r}: TX TY TZ must be finite (got {t})", where)
        w2c = np.eye(4)
        w2c[:3, :3] = _quaternion_to_rotation(q, where)
        w2c[:3, 3] = t
        name = _camera_name_from_image(image_name)
        if not name:
            raise FaceLightError(f"image {iid} has an empty NAME", where)
        if name in seen:
            raise FaceLightError(f"two images give the camera name {name!r} ({seen[name]!r} and {image_name!r})",
                                 where)
        seen[name] = image_name
        out.append(Camera(name, w, h, K, w2c, dist))
    return sorted(out, key=lambda c: c.name)


# --- OpenCV FileStorage YAML (the subset OpenCV writes) ----------------------------------------
class _Map(dict):
    """A mapping that remembers the line of each key (for error messages)."""

    def __init__(self):
        super().__init__()
        self.lines: dict = {}


_KEY_RE = re.compile(r"""^("(?:[^"\\]|\\.)*"|'(?:[^']|'')*'|[^\s\-\[\]{},#"'][^:#]*?|-[^\s:#][^:#]*?)\s*:(?:\s+|$)""")


class _YamlSubset:
    """Block mappings and sequences by indentation, flow [..] / {..} (also over several lines),
    plain and quoted scalars, comments, the `%YAML` directive and `---`, and OpenCV's
    `!!opencv-matrix` / `!!opencv-nd-matrix` tags. Anchors, aliases, multi-line scalars and other
    YAML features are refused with the line number."""

    def __init__(self, text: str, path: Path):
        self.path = path
        self.lines = []  # (lineno, indent, content)
        for lineno, raw in enumerate(text.splitlines(), 1):
            if "\t" in raw[: len(raw) - len(raw.lstrip())]:
                raise FaceLightError("tabs are not allowed in YAML indentation", self.where(lineno))
            content = _strip_comment(raw).rstrip()
            stripped = content.strip()
            if stripped.startswith("--- "):
                raise FaceLightError("content on the '---' line is not supported", self.where(lineno))
            if not stripped or stripped.startswith("%") or stripped in ("---", "..."):
                continue
            self.lines.append([lineno, len(content) - len(content.lstrip()), stripped])

    def where(self, lineno) -> str:
        return f"{self.path}:{lineno}"

    def parse(self):
        if not self.lines:
            raise FaceLightError("the file holds no data", str(self.path))
        value, i = self.block(0, self.lines[0][1])
        if i < len(self.lines):
            raise FaceLightError("unexpected content (bad indentation?)", self.where(self.lines[i][0]))
        return value

    def block(self, i, indent):
        content = self.lines[i][2]
        if content == "-" or content.startswith("- "):
            return self.sequence(i, indent)
        if _KEY_RE.match(content):
            return self.mapping(i, indent)
        if len(self.lines) == 1 or content[0] in "[{":
            value, i2 = self.inline_value(i, content, self.lines[i][0])
            return value, i2
        raise FaceLightError(f"expected 'key: value', got {content!r}", self.where(self.lines[i][0]))

    def mapping(self, i, indent):
        out = _Map()
        while i < len(self.lines) and self.lines[i][1] == indent:
            lineno, _, content = self.lines[i]
            m = _KEY_RE.match(content)
            if content == "-" or content.startswith("- ") or not m:
                raise FaceLightError(f"expected 'key: value', got {content!r}", self.where(lineno))
            key = _unquote(m.group(1).strip(), self.where(lineno))
            rest = content[m.end():].strip()
            if key in out:
                raise FaceLightError(f"key {key!r} appears twice (first on line {out.lines[key]})", self.where(lineno))
            tag = None
            if rest.startswith("!"):
                tag, _, rest = rest.partition(" ")
                rest = rest.strip()
            if rest:
                value, i = self.inline_value(i, rest, lineno)
            else:
                i += 1
                nxt = self.lines[i] if i < len(self.lines) else None
                if nxt is not None and nxt[1] > indent:
                    value, i = self.block(i, nxt[1])
                elif nxt is not None and nxt[1] == indent and (nxt[2] == "-" or nxt[2].startswith("- ")):
                    value, i = self.sequence(i, indent)
                else:
                    value = None
            out[key] = _apply_tag(tag, value, key, self.where(lineno))
            out.lines[key] = lineno
        if i < len(self.lines) and self.lines[i][1] > indent:
            raise FaceLightError("unexpected indentation", self.where(self.lines[i][0]))
        return out, i

    def sequence(self, i, indent):
        out = []
        while i < len(self.lines) and self.lines[i][1] == indent:
            lineno, _, content = self.lines[i]
            if not (content == "-" or content.startswith("- ")):
                break
            rest = content[1:].strip()
            if not rest:
                i += 1
                nxt = self.lines[i] if i < len(self.lines) else None
                if nxt is not None and nxt[1] > indent:
                    value, i = self.block(i, nxt[1])
                else:
                    value = None
            elif _KEY_RE.match(rest) and rest[0] not in "[{":
                # '- key: value' opens a mapping whose keys line up with 'key'
                self.lines[i] = [lineno, indent + (len(content) - len(rest)), rest]
                value, i = self.mapping(i, self.lines[i][1])
            else:
                value, i = self.inline_value(i, rest, lineno)
            out.append(value)
        if i < len(self.lines) and self.lines[i][1] > indent:
            raise FaceLightError("unexpected indentation", self.where(self.lines[i][0]))
        return out, i

    def inline_value(self, i, text, lineno):
        """A scalar, or a flow collection that may continue on the following lines."""
        if text[0] in "&*|>":
            raise FaceLightError(f"YAML feature {text[0]!r} is not supported here", self.where(lineno))
        if text[0] not in "[{":
            return _scalar(text, self.where(lineno)), i + 1
        owner_indent = self.lines[i][1]
        parts, i = [text], i + 1
        while _flow_depth("".join(parts), self.where(lineno)) > 0:
            # continuation lines are indented deeper than the line that opened the collection
            if i >= len(self.lines) or self.lines[i][1] <= owner_indent:
                raise FaceLightError(f"unclosed {text[0]!r}", self.where(lineno))
            parts.append(" " + self.lines[i][2])
            i += 1
        return _Flow("".join(parts), self.where(lineno)).parse(), i


def _strip_comment(line: str) -> str:
    quote = None
    for k, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'" and (k == 0 or line[k - 1] in " \t[{,:"):
            quote = ch
        elif ch == "#" and (k == 0 or line[k - 1] in " \t"):
            return line[:k]
    return line


def _flow_depth(text: str, where: str) -> int:
    depth, quote = 0, None
    for ch in text:
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
            if depth < 0:
                raise FaceLightError(f"unbalanced {ch!r}", where)
    return depth


class _Flow:
    """Recursive descent over a flow collection: [a, b], {k: v}, nested, quoted strings."""

    def __init__(self, text: str, where: str):
        self.s, self.k, self.where = text, 0, where

    def parse(self):
        value = self.value()
        self.ws()
        if self.k != len(self.s):
            raise FaceLightError(f"unexpected {self.s[self.k:]!r} after a flow collection", self.where)
        return value

    def ws(self):
        while self.k < len(self.s) and self.s[self.k] in " \t":
            self.k += 1

    def value(self):
        self.ws()
        if self.k >= len(self.s):
            raise FaceLightError("a flow collection ends early", self.where)
        ch = self.s[self.k]
        if ch == "[":
            return self.collection("]", self.value)
        if ch == "{":
            return self.collection("}", self.pair)
        return _scalar(self.token(), self.where)

    def collection(self, close, item):
        self.k += 1
        items = []
        self.ws()
        if self.k < len(self.s) and self.s[self.k] == close:
            self.k += 1
            return _map_from_pairs(items, self.where) if close == "}" else items
        while True:
            items.append(item())
            self.ws()
            if self.k >= len(self.s):
                raise FaceLightError(f"missing {close!r}", self.where)
            if self.s[self.k] == ",":
                self.k += 1
                self.ws()
                if self.k < len(self.s) and self.s[self.k] == close:  # trailing comma
                    self.k += 1
                    break
                continue
            if self.s[self.k] == close:
                self.k += 1
                break
            raise FaceLightError(f"expected ',' or {close!r} at {self.s[self.k:self.k + 20]!r}", self.where)
        return _map_from_pairs(items, self.where) if close == "}" else items

    def pair(self):
        self.ws()
        key = _unquote(self.token(stop=":,}"), self.where)
        self.ws()
        if self.k >= len(self.s) or self.s[self.k] != ":":
            raise FaceLightError(f"expected ':' after key {key!r}", self.where)
        self.k += 1
        return key, self.value()

    def token(self, stop=",]}"):
        self.ws()
        if self.k < len(self.s) and self.s[self.k] in "\"'":
            q = self.s[self.k]
            end = self.s.find(q, self.k + 1)
            if end < 0:
                raise FaceLightError("unclosed quote", self.where)
            tok, self.k = self.s[self.k:end + 1], end + 1
            return tok
        start = self.k
        while self.k < len(self.s) and self.s[self.k] not in stop:
            self.k += 1
        return self.s[start:self.k].strip()


def _map_from_pairs(pairs, where):
    out = _Map()
    for key, value in pairs:
        if key in out:
            raise FaceLightError(f"key {key!r} appears twice", where)
        out[key] = value
    return out


def _unquote(text: str, where: str) -> str:
    if len(text) >= 2 and text[0] == text[-1] == '"':
        try:
            return json.loads(text)
        except ValueError:
            raise FaceLightError(f"bad quoted string {text}", where) from None
    if len(text) >= 2 and text[0] == text[-1] == "'":
        return text[1:-1].replace("''", "'")
    return text


_SPECIAL_FLOATS = {".nan": math.nan, ".inf": math.inf, "+.inf": math.inf, "-.inf": -math.inf}
_INT_RE = re.compile(r"^[-+]?\d+$")
_FLOAT_RE = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def _scalar(text: str, where: str):
    text = text.strip()
    if not text or text == "~" or text.lower() == "null":
        return None
    if text[0] in "\"'":
        return _unquote(text, where)
    if _INT_RE.match(text):
        return int(text)
    if _FLOAT_RE.match(text):
        return float(text)
    if text.lower() in _SPECIAL_FLOATS:
        return _SPECIAL_FLOATS[text.lower()]
    if text in ("true", "false"):
        return text == "true"
    return text


_DT_RE = re.compile(r"^(\d*)([ucwsifdrh])$")


def _opencv_matrix(value, key: str, where: str, nd: bool = False) -> np.ndarray:
    """The array of an `!!opencv-matrix` (rows, cols, dt, data) or `!!opencv-nd-matrix`
    (sizes, dt, data) mapping; OpenCV's JSON writes the same fields with "type_id"."""
    if not isinstance(value, dict):
        raise FaceLightError(f"{key}: an opencv-matrix must be a mapping with rows, cols, dt, data", where)
    need = ("sizes", "dt", "data") if nd else ("rows", "cols", "dt", "data")
    missing = [k for k in need if k not in value]
    if missing:
        raise FaceLightError(f"{key}: opencv-matrix lacks {', '.join(missing)}", where)
    dt = value["dt"]
    m = _DT_RE.match(str(dt))
    if not m:
        raise FaceLightError(f"{key}: unsupported opencv-matrix dt {dt!r}", where)
    channels = int(m.group(1) or 1)
    if nd:
        shape = tuple(value["sizes"]) if isinstance(value["sizes"], list) else (value["sizes"],)
    else:
        shape = (value["rows"], value["cols"])
    if not all(isinstance(s, int) and s >= 0 for s in shape):
        raise FaceLightError(f"{key}: opencv-matrix sizes must be non-negative integers (got {shape})", where)
    if channels > 1:
        shape = shape + (channels,)
    data = value["data"]
    if not isinstance(data, list):
        data = [data]
    try:
        arr = np.array(data, dtype=np.float64)
    except (TypeError, ValueError):
        raise FaceLightError(f"{key}: opencv-matrix data must be numbers", where) from None
    if arr.ndim != 1 or arr.size != int(np.prod(shape)):
        raise FaceLightError(f"{key}: opencv-matrix has {arr.size} data values, rows x cols x channels = "
                             f"{int(np.prod(shape))}", where)
    return arr.reshape(shape)


def _apply_tag(tag, value, key, where):
    if tag is None:
        return value
    if tag == "!!opencv-matrix":
        return _opencv_matrix(value, key, where)
    if tag == "!!opencv-nd-matrix":
        return _opencv_matrix(value, key, where, nd=True)
    if tag in ("!!str", "!!float", "!!int", "!!seq", "!!map"):
        return value
    raise FaceLightError(f"{key}: unsupported YAML tag {tag}", where)


def _parse_opencv_yaml(path: Path):
    text = _read_text(path)
    first = text.lstrip("\ufeff").split("\n", 1)[0].strip()
    if first.startswith("%YAML") and not re.match(r"^%YAML[: ]1\.\d+$", first):
        raise FaceLightError(f"unsupported YAML version directive {first!r} (expected %YAML:1.0)", f"{path}:1")
    return _YamlSubset(text.lstrip("\ufeff"), path).parse()


def _json_tags(value, key, where):
    """OpenCV's JSON FileStorage marks matrices with "type_id": "opencv-matrix"."""
    if isinstance(value, dict):
        tid = value.get("type_id")
        if tid == "opencv-matrix":
            return _opencv_matrix(value, key, where)
        if tid == "opencv-nd-matrix":
            return _opencv_matrix(value, key, where, nd=True)
        return {k: _json_tags(v, f"{key}.{k}" if key else k, where) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_tags(v, f"{key}[{n}]", where) for n, v in enumerate(value)]
    return value


def _parse_opencv_json(path: Path):
    text = _read_text(path)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise FaceLightError(f"not valid JSON: {err.msg}", f"{path}:{err.lineno}") from None
    return _json_tags(doc, "", str(path))


# --- OpenCV calibration fields -> Camera ------------------------------------------------------
_K_KEYS = ("camera_matrix", "K", "cameraMatrix", "intrinsic_matrix", "intrinsics")
_D_KEYS = ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs", "distortion", "dist")
_R_KEYS = ("R", "rotation_matrix", "rotation")
_RVEC_KEYS = ("rvec", "rvecs", "rotation_vector")
_T_KEYS = ("T", "tvec", "tvecs", "t", "translation", "translation_vector")
_W_KEYS = ("image_width", "width")
_H_KEYS = ("image_height", "height")
_SIZE_KEYS = ("image_size", "imageSize", "size")


def _find(m: dict, keys):
    found = [k for k in keys if k in m]
    return found[0] if found else None


def _field_where(m, key, path: Path, ctx: str) -> str:
    lines = getattr(m, "lines", None)
    if lines and key in lines:
        return f"{path}:{lines[key]}"
    return f"{path}: {ctx}{key}" if key else f"{path}: {ctx.rstrip('.')}"


def _as_array(value, key, where, shapes) -> np.ndarray:
    """Matrix fields may be opencv-matrix arrays, nested lists or flat lists."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FaceLightError(f"{key} must be a matrix of numbers", where) from None
    for shape in shapes:
        if arr.size == int(np.prod(shape)):
            arr = arr.reshape(shape)
            if not np.all(np.isfinite(arr)):
                raise FaceLightError(f"{key} has non-finite values", where)
            return arr
    raise FaceLightError(f"{key} must have {' or '.join('x'.join(map(str, s)) for s in shapes)} values, "
                         f"got {arr.size}", where)


def _rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, radians) -> rotation matrix, as cv::Rodrigues."""
    theta = float(np.linalg.norm(rvec))
    Kx = np.array([[0.0, -rvec[2], rvec[1]], [rvec[2], 0.0, -rvec[0]], [-rvec[1], rvec[0], 0.0]])
    if theta < 1e-8:  # series to second order; exact to double precision this close to 0
        return np.eye(3) + Kx + 0.5 * Kx @ Kx
    Kx /= theta
    return np.eye(3) + math.sin(theta) * Kx + (1.0 - math.cos(theta)) * Kx @ Kx


def _int_field(value, key, where) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or value <= 0:
        raise FaceLightError(f"{key} must be a positive integer (got {value!r})", where)
    return int(value)


def _opencv_camera(m: dict, name: str, path: Path, ctx: str) -> Camera:
    """One camera from a mapping of OpenCV calibration fields; ctx prefixes field names in errors."""
    wf = lambda key: _field_where(m, key, path, ctx)  # noqa: E731
    kk = _find(m, _K_KEYS)
    if kk is None:
        raise FaceLightError(f"camera {name!r}: no camera matrix (expected one of {', '.join(_K_KEYS)})", wf(None))
    K = _as_array(m[kk], kk, wf(kk), [(3, 3)])
    if not (K[0, 0] > 0 and K[1, 1] > 0) or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise FaceLightError(f"{kk} must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 "
                             f"(got {K.tolist()})", wf(kk))
    dist = np.zeros(5)
    dk = _find(m, _D_KEYS)
    if dk is not None and m[dk] is not None:
        try:
            d = None if isinstance(m[dk], (str, dict)) else np.array(m[dk], dtype=np.float64).ravel()
        except (TypeError, ValueError):
            d = None
        if d is None or d.size > 14 or not np.all(np.isfinite(d)):
            raise FaceLightError(f"{dk} must be up to 14 finite numbers (k1, k2, p1, p2[, k3[, k4, k5, k6...]])",
                                 wf(dk))
        if np.any(d[5:] != 0):
            raise FaceLightError(f"{dk}: coefficients beyond k3 (rational k4-k6, thin prism, tilt) are not "
                                 "supported; recalibrate with 5 coefficients", wf(dk))
        dist[: min(5, d.size)] = d[:5]
    # size
    wk, hk, sk = _find(m, _W_KEYS), _find(m, _H_KEYS), _find(m, _SIZE_KEYS)
    if wk is not None and hk is not None:
        width, height = _int_field(m[wk], wk, wf(wk)), _int_field(m[hk], hk, wf(hk))
    elif sk is not None:
        size = m[sk]
        if not (isinstance(size, (list, np.ndarray)) and np.size(size) == 2):
            raise FaceLightError(f"{sk} must be [width, height]", wf(sk))
        width, height = (_int_field(v, sk, wf(sk)) for v in np.ravel(size).tolist())
    else:
        raise FaceLightError(f"camera {name!r}: image size missing (need image_width and image_height, "
                             "or image_size: [width, height])", wf(kk))
    # pose
    rk, rvk, tk = _find(m, _R_KEYS), _find(m, _RVEC_KEYS), _find(m, _T_KEYS)
    if rk is not None and rvk is not None:
        raise FaceLightError(f"camera {name!r}: both {rk} and {rvk} given; keep one", wf(rvk))
    w2c = np.eye(4)
    if (rk or rvk) and tk is None:
        raise FaceLightError(f"camera {name!r}: rotation {rk or rvk} without a translation (T or tvec)",
                             wf(rk or rvk))
    if tk is not None and not (rk or rvk):
        raise FaceLightError(f"camera {name!r}: translation {tk} without a rotation (R or rvec)", wf(tk))
    if rk is not None:
        R = _as_array(m[rk], rk, wf(rk), [(3, 3)])
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
            raise FaceLightError(f"{rk} is not a rotation matrix (orthonormal, det +1)", wf(rk))
        w2c[:3, :3] = R
    elif rvk is not None:
        w2c[:3, :3] = _rodrigues(_as_array(m[rvk], rvk, wf(rvk), [(3,)]))
    if tk is not None:
        w2c[:3, 3] = _as_array(m[tk], tk, wf(tk), [(3,)])
    return Camera(name, width, height, K, w2c, dist)


def load_opencv(path) -> list[Camera]:
    """Cameras of an OpenCV calibration file: FileStorage YAML (`%YAML:1.0`, `!!opencv-matrix`)
    or JSON (OpenCV's JSON FileStorage, `"type_id": "opencv-matrix"`, or plain nested lists).

    Pixel centres at integers (OpenCV's convention, FaceLight's): K is used as it is.
    Fields of one camera: `camera_matrix` (or `K`), `distortion_coefficients` (or `D`; 4, 5, 8,
    12 or 14 values, those beyond k3 must be zero), `image_width` + `image_height` (or
    `image_size: [w, h]`; required), optional pose `R` (3x3) or `rvec` (Rodrigues) with `T` /
    `tvec`: X_cam = R X_world + T (identity when absent). Layouts:
    - one camera at the top level, named by its `name` field or else the file's stem;
    - `cameras:` a list of camera mappings (each with `name`, else `<stem>_<index>`) or a mapping
      of name -> camera;
    - top-level keys naming cameras, each holding a camera mapping (`cam00: {camera_matrix: ...}`).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".json":
        doc = _parse_opencv_json(path)
    elif suffix in (".yml", ".yaml"):
        doc = _parse_opencv_yaml(path)
    else:
        head = _read_text(path).lstrip("\ufeff \t\r\n")[:16]
        if head.startswith("{"):
            doc = _parse_opencv_json(path)
        elif head.startswith("%YAML") or head.startswith("---"):
            doc = _parse_opencv_yaml(path)
        elif head.startswith("<?xml") or head.startswith("<opencv"):
            raise FaceLightError("OpenCV XML calibration files are not supported: save as YAML or JSON", str(path))
        else:
            raise FaceLightError("not an OpenCV calibration file (expected YAML with %YAML:1.0, or JSON)", str(path))
    if not isinstance(doc, dict):
        raise FaceLightError("the top level must be a mapping of fields", str(path))
    stem = path.stem
    cams: list[Camera] = []
    if _find(doc, _K_KEYS) is not None:
        name = doc.get("name") if isinstance(doc.get("name"), str) else stem
        cams.append(_opencv_camera(doc, name, path, ""))
    elif "cameras" in doc:
        entries = doc["cameras"]
        if isinstance(entries, dict):
            items = list(entries.items())
        elif isinstance(entries, list):
            items = []
            for n, e in enumerate(entries):
                if not isinstance(e, dict):
                    raise FaceLightError(f"cameras[{n}] must be a mapping of camera fields",
                                         _field_where(doc, "cameras", path, ""))
                items.append((e.get("name") if isinstance(e.get("name"), str) else f"{stem}_{n}", e))
        else:
            raise FaceLightError("cameras must be a list or a mapping", _field_where(doc, "cameras", path, ""))
        for name, e in items:
            if not isinstance(e, dict):
                raise FaceLightError(f"cameras.{name} must be a mapping of camera fields",
                                     _field_where(entries, name, path, "cameras."))
            cams.append(_opencv_camera(e, str(name), path, f"cameras.{name}."))
    else:
        for key, value in doc.items():
            if isinstance(value, dict) and _find(value, _K_KEYS) is not None:
                name = value.get("name") if isinstance(value.get("name"), str) else str(key)
                cams.append(_opencv_camera(value, name, path, f"{key}."))
    if not cams:
        raise FaceLightError(f"no camera found (expected a camera matrix field: {', '.join(_K_KEYS)})", str(path))
    names = [c.name for c in cams]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise FaceLightError(f"camera names must be unique; repeated: {', '.join(dup)}", str(path))
    return cams


# --- dispatch ---------------------------------------------------------------------------------
_COLMAP_FILES = {"cameras.txt", "images.txt", "points3D.txt", "cameras.bin", "images.bin", "points3D.bin"}


def load_cameras(path) -> list[Camera]:
    """Cameras from a COLMAP model (a folder, or one of its files) or an OpenCV calibration file
    (.yml/.yaml/.json, or a file starting with %YAML or '{')."""
    p = Path(path)
    if not p.exists():
        raise FaceLightError("no such file or folder", str(p))
    if p.is_dir() or p.name in _COLMAP_FILES:
        return load_colmap(p)
    if p.suffix.lower() == ".xml":
        raise FaceLightError("OpenCV XML calibration files are not supported: save as YAML or JSON", str(p))
    return load_opencv(p)


def _read_text(path: Path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FaceLightError("file not found", str(path)) from None
    except UnicodeDecodeError:
        raise FaceLightError("not a UTF-8 text file", str(path)) from None
    except OSError as err:
        raise FaceLightError(f"cannot read: {err.strerror}", str(path)) from None


def _read_bytes(path: Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise FaceLightError("file not found", str(path)) from None
    except OSError as err:
        raise FaceLightError(f"cannot read: {err.strerror}", str(path)) from None
