"""OpenCV calibration files (FileStorage YAML or JSON) -> `Camera`s: the calibration fields of one
camera (K, distortion, image size, R or rvec with T), the layouts of one or several cameras."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ...base.errors import FaceLightError
from ...geometry.camera import Camera
from .files import read_text
from .yaml_subset import opencv_matrix, parse_opencv_yaml


def _json_tags(value, key, where):
    """OpenCV's JSON FileStorage marks matrices with "type_id": "opencv-matrix"."""
    if isinstance(value, dict):
        tid = value.get("type_id")
        if tid == "opencv-matrix":
            return opencv_matrix(value, key, where)
        if tid == "opencv-nd-matrix":
            return opencv_matrix(value, key, where, nd=True)
        return {k: _json_tags(v, f"{key}.{k}" if key else k, where) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_tags(v, f"{key}[{n}]", where) for n, v in enumerate(value)]
    return value


def _parse_opencv_json(path: Path):
    text = read_text(path)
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
        doc = parse_opencv_yaml(path)
    else:
        head = read_text(path).lstrip("\ufeff \t\r\n")[:16]
        if head.startswith("{"):
            doc = _parse_opencv_json(path)
        elif head.startswith("%YAML") or head.startswith("---"):
            doc = parse_opencv_yaml(path)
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
