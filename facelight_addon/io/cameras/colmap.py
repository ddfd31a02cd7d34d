"""COLMAP sparse models (cameras/images, .txt or .bin) -> `Camera`s: the supported camera models,
the pixel-centre shift (COLMAP centres pixels at +0.5), quaternion poses, errors naming the file and
line or byte offset."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np

from ...base.errors import FaceLightError
from ...geometry.camera import Camera
from .files import read_bytes, read_text

#: COLMAP pixel coordinate of the centre of the upper-left pixel (OpenCV: 0).
COLMAP_PIXEL_CENTRE = 0.5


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
    for lineno, line in enumerate(read_text(path).splitlines(), 1):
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
    lines = read_text(path).splitlines()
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
        self.data = read_bytes(path)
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
