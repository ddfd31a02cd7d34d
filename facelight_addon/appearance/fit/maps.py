"""The fit's output folder: the maps (EXR) and fit.json, written atomically."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ...base.atomic import atomic_dir, write_json_atomic
from ...base.errors import FaceLightError
from ...base.vectors import unit
from ...io.exr import write_exr
from .report import peak_bytes

MAP_FILES = ("diffuse.exr", "specular.exr", "normal.exr", "normal_tangent.exr", "mask.exr", "specular_confidence.exr")


def _tangent_space(geom, normal):
    T = geom.tangent.astype(np.float64)
    B = geom.bitangent()
    N = geom.normal
    t = np.stack([np.einsum("ij,ij->i", normal, T), np.einsum("ij,ij->i", normal, B),
                  np.einsum("ij,ij->i", normal, N)], axis=1)
    return unit(t)


def write_maps(out_dir, geom, normal, albedo, rho_s, solved, report, clock, t0, confidence=None):
    for name, a in (("normal", normal), ("diffuse", albedo), ("specular", rho_s),
                    ("specular confidence", np.zeros(1) if confidence is None else confidence)):
        if not np.all(np.isfinite(a)):
            raise FaceLightError(f"internal error: the fitted {name} map has NaN/inf; nothing was written")
    with atomic_dir(out_dir) as tmp:
        write_exr(tmp / "diffuse.exr", geom.to_image(albedo.astype(np.float32)))
        write_exr(tmp / "specular.exr", geom.to_image(rho_s.astype(np.float32)))
        write_exr(tmp / "normal.exr", geom.to_image(normal.astype(np.float32)))
        tn = _tangent_space(geom, normal)
        img = geom.to_image((0.5 * tn + 0.5).astype(np.float32), fill=0.5)
        img[geom.to_image(np.ones(geom.n_texels, np.float32), fill=0.0) == 0] = (0.5, 0.5, 1.0)
        write_exr(tmp / "normal_tangent.exr", img)
        write_exr(tmp / "mask.exr", geom.to_image(solved.astype(np.float32), dilate=False))
        if confidence is None:
            confidence = np.zeros(geom.n_texels)
        write_exr(tmp / "specular_confidence.exr", geom.to_image(confidence.astype(np.float32), dilate=False))
        clock.add("write", time.perf_counter() - t0)
        report["stages"] = clock.stages
        report["total_seconds"] = round(clock.elapsed(), 3)
        report["peak_memory_bytes"] = peak_bytes()
        write_json_atomic(tmp / "fit.json", report)
    return {n.split(".")[0]: Path(out_dir) / n for n in MAP_FILES + ("fit.json",)}
