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

Modules: colmap (`load_colmap`), opencv (`load_opencv`), yaml_subset (the YAML that OpenCV
writes), files (reading a file with errors that name it); `load_cameras` here."""

from __future__ import annotations

from pathlib import Path

from ...base.errors import FaceLightError
from ...geometry.camera import Camera
from .colmap import COLMAP_PIXEL_CENTRE, COLMAP_SUPPORTED_MODELS, load_colmap
from .opencv import load_opencv

__all__ = ["load_cameras", "load_colmap", "load_opencv", "COLMAP_SUPPORTED_MODELS", "COLMAP_PIXEL_CENTRE"]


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
