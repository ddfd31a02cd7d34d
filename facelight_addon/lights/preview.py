"""Preview images of a light calibration (the paper's Fig. 2): each camera's mirror photo with the
annotated or detected corners and the reconstructed rectangles reprojected onto the sphere."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..base.atomic import atomic_path
from ..base.errors import FaceLightError
from .mirror_sphere import outline_pixels, project_reflection
from .model import Lights

#: samples per rectangle edge for the reprojected outline
EDGE_SAMPLES = 32


def reprojected_outline(cam, lights: Lights, bar) -> np.ndarray | None:
    """The reconstructed rectangle's reflection outline in `cam`'s mirror photo (closed polyline)."""
    c = bar.rect.corners()
    t = np.linspace(0.0, 1.0, EDGE_SAMPLES, endpoint=False)[:, None]
    pts = np.concatenate([c[k] + t * (c[(k + 1) % 4] - c[k]) for k in range(4)] + [c[:1]])
    uv, ok = project_reflection(cam, lights.sphere_center, lights.sphere_radius, pts)
    return uv if ok.all() else None


def tone_map(img: np.ndarray) -> np.ndarray:
    """HDR -> [0, 1] display: exposure at the 99.5th percentile, gamma 2.2."""
    rgb = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)
    rgb = np.clip(rgb[..., :3], 0.0, None)
    scale = np.percentile(rgb, 99.5) or 1.0
    return np.clip(rgb / scale, 0.0, 1.0) ** (1.0 / 2.2)


def write_previews(capture, images: dict, annotations: dict, lights: Lights, folder: Path) -> list[Path]:
    """One PNG per camera: photo, annotated corners (green dots, corner 0 ringed), reprojected
    rectangles (magenta) with bar names, and the sphere outline (cyan)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise FaceLightError("previews need matplotlib (in the FaceLight venv; not bundled inside Blender, "
                             "where the annotation overlay shows the same)") from None
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    corners = annotations.get("corners") or {}
    for cam in capture.cameras:
        if cam.name not in images:
            continue
        fig = plt.figure(figsize=(cam.width / 100, cam.height / 100), dpi=100)
        ax = fig.add_axes([0, 0, 1, 1])
        ax.imshow(tone_map(images[cam.name]), interpolation="nearest")
        ring = outline_pixels(cam, lights.sphere_center, lights.sphere_radius, n=180)
        ax.plot(np.r_[ring[:, 0], ring[:1, 0]], np.r_[ring[:, 1], ring[:1, 1]], color="cyan", lw=0.6)
        for bar in lights.bars:
            uv = reprojected_outline(cam, lights, bar)
            if uv is not None:
                ax.plot(uv[:, 0], uv[:, 1], color="magenta", lw=0.7)
                ax.text(uv[0, 0], uv[0, 1], bar.name, color="magenta", fontsize=5)
        for bar, quad in (corners.get(cam.name) or {}).items():
            q = np.asarray(quad)
            ax.plot(q[:, 0], q[:, 1], "o", ms=2, color="lime", mfc="none", mew=0.6)
            ax.plot(q[0, 0], q[0, 1], "o", ms=4, color="lime", mfc="none", mew=0.6)
        ax.set_xlim(-0.5, cam.width - 0.5)
        ax.set_ylim(cam.height - 0.5, -0.5)
        ax.axis("off")
        path = folder / f"{cam.name}.png"
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=100, format="png")
        plt.close(fig)
        written.append(path)
    return written
