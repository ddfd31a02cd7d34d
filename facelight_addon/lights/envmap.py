"""The distant-light baseline (Riviere et al. 2020, as in the paper's Sec. 3) and how far it is
from the near-field lights (docs/lights.md).

Directions: `fibonacci_hemisphere` — N (default 450) unit vectors uniformly over the frontal
hemisphere: a Fibonacci spiral with equal-area rings (z_i = 1 − (i + ½)/N about the axis,
azimuth i · golden angle), rotated onto the frontal axis = the mean unit direction from the
sphere centre towards the cameras.

Intensities: `envmap_from_mirror` — from ONE camera's HDR mirror photo (default the most
frontal unpolarized camera): each sphere pixel's radiance × the solid angle of its reflected
rays (mirror_pixels.pixel_footprints) goes to the nearest direction, so a direction's
intensity is the irradiance that a surface facing it receives from its cell; a surface of normal
n then receives Σ_j I_j max(0, n·ω_j). Reflected directions behind the frontal hemisphere are
dropped (their energy is reported).

Parallax. The mirror's reflected rays leave points up to R from the centre and spread as if from
a virtual point ~R/2 behind the surface, so for lights at distance d the naive cells hold
(1 + ~R/(2d))² of the energy seen from the centre (+5 % for R = 5 cm at 1 m, measured).
`parallax_distance=D` instead intersects each pixel's corner rays with the sphere of radius D
about the centre and takes directions and solid angles as seen from the centre: exact for
lights at distance D. The naive map (None) is the paper's baseline; the correction is offered
for fair comparisons of the *direction* error alone.

Evaluation (`distant_model_errors`): for face points (positions, normals), the near lights and
an env map, per bar: the light-direction error (angle between the true direction from each face
point to the bar centre and the env map's direction for that bar, energy-weighted over the face)
and the irradiance error of the distant model against the near point lights (%).
physics.md: errors grow like s/d (direction) and 2 s/d (intensity) for a face of size s.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..base.errors import FaceLightError
from ..base.vectors import unit
from ..geometry.camera import Camera
from .mirror_pixels import as_image, bar_assignment, pixel_footprints, sphere_box, triangle_solid_angle
from .model import EnvMap, Lights

DEFAULT_DIRECTIONS = 450
_GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))
_CHUNK = 1 << 15




def _frame(axis) -> np.ndarray:
    """Rotation (3, 3) whose third column is the unit `axis`."""
    z = unit(axis)
    if not np.all(np.isfinite(z)) or np.linalg.norm(z) == 0:
        raise FaceLightError(f"envmap axis {axis!r} is not a direction")
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = unit(np.cross(helper, z))
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def fibonacci_hemisphere(n: int = DEFAULT_DIRECTIONS, axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(n, 3) unit directions uniformly over the hemisphere about `axis` (equal-area spiral)."""
    if int(n) != n or n < 1:
        raise FaceLightError(f"envmap directions must be a positive integer (got {n!r})")
    i = np.arange(int(n)) + 0.5
    z = 1.0 - i / n  # uniform in z: equal area on the hemisphere (Archimedes)
    rho = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = _GOLDEN_ANGLE * np.arange(int(n))
    local = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)
    return local @ _frame(axis).T


def frontal_axis(cameras: Sequence[Camera], sphere_center) -> np.ndarray:
    """Mean unit direction from the sphere centre towards the cameras."""
    if not cameras:
        raise FaceLightError("envmap: no cameras to define the frontal hemisphere")
    c = np.asarray(sphere_center, dtype=np.float64)
    mean = unit(np.array([cam.center for cam in cameras]) - c).mean(axis=0)
    if np.linalg.norm(mean) < 1e-6:
        raise FaceLightError("envmap: cameras surround the sphere, no frontal direction")
    return unit(mean)


def default_camera(cameras: Sequence[Camera], sphere_center, axis=None) -> Camera:
    """The most frontal unpolarized camera (closest to the frontal axis, seen from the sphere)."""
    plain = [c for c in cameras if not c.cross_polarized]
    if not plain:
        raise FaceLightError("envmap: no unpolarized camera (cross-polarized views barely see the mirror)")
    ax = frontal_axis(cameras, sphere_center) if axis is None else unit(axis)
    c = np.asarray(sphere_center, dtype=np.float64)
    return max(plain, key=lambda cam: float(unit(cam.center - c) @ ax))


def nearest_direction(dirs: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Index of the nearest `table` direction for each of `dirs` (chunked argmax of dots)."""
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    out = np.empty(len(dirs), dtype=np.int64)
    for s in range(0, len(dirs), _CHUNK):
        out[s:s + _CHUNK] = np.argmax(dirs[s:s + _CHUNK] @ table.T, axis=1)
    return out


def _sphere_exit(p, r, center, D):
    """Points where rays (p, r) starting inside the sphere |X - c| = D leave it."""
    oc = p - center
    b = np.einsum("...i,...i->...", r, oc)
    q = np.einsum("...i,...i->...", oc, oc) - D * D
    t = -b + np.sqrt(np.maximum(b * b - q, 0.0))
    return p + t[..., None] * r


def envmap_from_mirror(cam: Camera, image, sphere_center, sphere_radius: float,
                       n_directions: int = DEFAULT_DIRECTIONS, axis=None, reflectance=1.0,
                       threshold: float = 0.0, parallax_distance: float | None = None,
                       info: dict | None = None) -> EnvMap:
    """The baseline env map from one camera's mirror photo (module docstring).

    axis: the frontal direction (default: from the sphere centre towards this camera — pass
    `frontal_axis(all cameras)` for the rig's). threshold: pixels with mean RGB below it are
    ignored (0: everything counts, as a lat-long map would). `info`, if given, receives
    diagnostics: energy total / dropped behind the hemisphere, pixels used, axis.
    """

    center = np.asarray(sphere_center, dtype=np.float64).reshape(3)
    if not (np.isfinite(sphere_radius) and sphere_radius > 0):
        raise FaceLightError(f"envmap: sphere radius must be positive (got {sphere_radius})")
    refl = np.asarray(reflectance, dtype=np.float64).ravel()
    if refl.size not in (1, 3) or not np.all(refl > 0):
        raise FaceLightError(f"envmap: mirror reflectance must be positive, one value or RGB (got {reflectance!r})")
    if parallax_distance is not None and not parallax_distance > 2 * sphere_radius:
        raise FaceLightError(f"envmap: parallax distance {parallax_distance} must exceed the sphere's diameter")
    ax = unit(cam.center - center) if axis is None else unit(axis)
    dirs = fibonacci_hemisphere(n_directions, ax)
    img = as_image(image, cam, "mirror photo")
    inten = np.zeros((len(dirs), 3))
    box = sphere_box(cam, center, sphere_radius)
    total = dropped = 0.0
    used = 0
    if box is not None:
        x0, y0, x1, y1 = box
        p, r, omega, valid, pc, rc = pixel_footprints(cam, box, center, sphere_radius)
        val = img[y0:y1, x0:x1] / np.broadcast_to(refl, (3,))
        if not np.all(np.isfinite(val[valid])):
            raise FaceLightError(f"mirror photo of camera {cam.name!r} has NaN/inf pixels on the sphere")
        if parallax_distance is not None:
            D = float(parallax_distance)
            X = unit(_sphere_exit(pc, rc, center, D) - center)  # corner directions from the centre
            a, b, c, d = X[:-1, :-1], X[:-1, 1:], X[1:, 1:], X[1:, :-1]
            omega = np.where(valid, triangle_solid_angle(a, b, c) + triangle_solid_angle(a, c, d), 0.0)
            r = unit(_sphere_exit(p, r, center, D) - center)
        keep = valid & (val.mean(axis=2) > threshold)
        rv, wv, Lv = r[keep], omega[keep], val[keep]
        energy = Lv * wv[:, None]
        front = rv @ ax >= 0.0
        total = float(energy.mean(axis=1).sum())
        dropped = float(energy[~front].mean(axis=1).sum())
        k = nearest_direction(rv[front], dirs)
        for ch in range(3):
            inten[:, ch] = np.bincount(k, weights=energy[front, ch], minlength=len(dirs))
        used = int(front.sum())
    if info is not None:
        info.update({"camera": cam.name, "axis": ax.tolist(), "pixels": used, "energy_total": total,
                     "energy_dropped_behind": dropped,
                     "dropped_fraction": dropped / total if total > 0 else 0.0,
                     "parallax_distance": parallax_distance})
    return EnvMap(dirs, inten)


def envmap_from_points(positions, intensities, normals, at, n_directions: int = DEFAULT_DIRECTIONS,
                       axis=(0.0, 0.0, 1.0)) -> EnvMap:
    """The ideal distant model of point lights as seen from the point `at`: each light's
    irradiance there on a surface facing it, I · max(0, cos θ_emit) / d², binned into the nearest
    Fibonacci direction. (What a perfect, infinitely small mirror ball would give.)"""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    I = np.asarray(intensities, dtype=np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    v = pos - np.asarray(at, dtype=np.float64)
    d = np.linalg.norm(v, axis=1)
    if np.any(d <= 0):
        raise FaceLightError("envmap: a light sits at the evaluation point")
    u = v / d[:, None]
    e = I * np.maximum(-(u * nrm).sum(axis=1), 0.0)[:, None] / (d * d)[:, None]
    dirs = fibonacci_hemisphere(n_directions, axis)
    k = nearest_direction(u, dirs)
    inten = np.stack([np.bincount(k, weights=e[:, ch], minlength=len(dirs)) for ch in range(3)], axis=1)
    return EnvMap(dirs, inten)


# --- irradiance ---------------------------------------------------------------------------
def irradiance_near(points, normals, positions, intensities, light_normals, raycaster=None) -> np.ndarray:
    """(N, 3) irradiance at surface points from point lights: Σ I max(0, n·l) max(0, n_k·(−l)) / d²
    (times visibility if a RayCaster is given). Chunked over points."""
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = unit(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    I = np.asarray(intensities, dtype=np.float64).reshape(-1, 3)
    ln = np.asarray(light_normals, dtype=np.float64).reshape(-1, 3)
    out = np.zeros((len(x), 3))
    step = max(1, _CHUNK // max(len(pos), 1))
    for s in range(0, len(x), step):
        xs, ns = x[s:s + step], n[s:s + step]
        v = pos[None] - xs[:, None]
        d2 = np.einsum("npi,npi->np", v, v)
        d = np.sqrt(d2)
        l = v / np.where(d > 0, d, 1.0)[..., None]
        g = np.maximum(np.einsum("npi,ni->np", l, ns), 0.0) * np.maximum(-np.einsum("npi,pi->np", l, ln), 0.0)
        g = np.where(d2 > 0, g / np.where(d2 > 0, d2, 1.0), 0.0)
        if raycaster is not None:
            need = g > 0
            start = np.broadcast_to(raycaster.offset_points(xs, ns)[:, None], v.shape)
            vis = np.zeros_like(need)
            vis[need] = ~raycaster.occluded(start[need], l[need], tfar=d[need] - raycaster.epsilon)
            g = g * vis
        out[s:s + step] = g @ I
    return out


def irradiance_env(normals, envmap: EnvMap, points=None, raycaster=None) -> np.ndarray:
    """(N, 3) irradiance from the distant lights: Σ_j I_j max(0, n·ω_j) (times visibility along
    ω_j from `points` if a RayCaster is given)."""
    n = unit(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    dirs = np.asarray(envmap.directions, dtype=np.float64)
    I = np.asarray(envmap.intensities, dtype=np.float64)
    out = np.zeros((len(n), 3))
    step = max(1, _CHUNK // max(len(dirs), 1))
    for s in range(0, len(n), step):
        c = np.maximum(n[s:s + step] @ dirs.T, 0.0)
        if raycaster is not None:
            x = np.asarray(points, dtype=np.float64).reshape(-1, 3)[s:s + step]
            need = c > 0
            start = np.broadcast_to(raycaster.offset_points(x, n[s:s + step])[:, None], c.shape + (3,))
            vis = np.zeros_like(need)
            vis[need] = ~raycaster.occluded(start[need], np.broadcast_to(dirs, c.shape + (3,))[need])
            c = c * vis
        out[s:s + step] = c @ I
    return out


def assign_cells_to_bars(envmap: EnvMap, lights: Lights, margin_rad: float = np.deg2rad(8.0)) -> np.ndarray:
    """(N,) index into lights.bars of the bar each env-map direction belongs to (-1: none): the
    rectangle a ray from the sphere centre along the direction passes nearest, angularly."""

    c = np.asarray(lights.sphere_center, dtype=np.float64)
    dirs = np.asarray(envmap.directions, dtype=np.float64)
    bar, _ = bar_assignment(np.broadcast_to(c, dirs.shape), dirs, [b.rect for b in lights.bars], margin_rad)
    return bar


def _lum(a):
    return np.asarray(a, dtype=np.float64).mean(axis=-1)


def distant_model_errors(points, normals, lights: Lights, envmap: EnvMap | None = None,
                         raycaster=None, min_share: float = 0.05) -> dict:
    """How far the distant model is from the near point lights over a face.

    points, normals: (N, 3) face samples. lights: the near lights (bars with points and
    intensities; sphere centre). envmap: the distant model (default: the ideal one of these
    lights seen from the sphere centre, `envmap_from_points`). Per bar b:
      direction_error_deg: angle between unit(bar centre − x) and the env map's direction of
        the bar (energy-weighted mean of its cells' directions), weighted over the face by the
        bar's near irradiance at x (mean, and max over points receiving ≥ `min_share` of the
        bar's median lit irradiance);
      irradiance_error_percent: 100 (E_env,b − E_near,b) / E_near,b at those points (mean of
        |.|, energy-weighted; rms; max |.|), E_env,b from the bar's cells only.
    "total": the irradiance error with all bars on together (errors of bars on opposite sides
    largely cancel: a point moved towards one bar moves away from its mirror twin), and the
    per-bar direction and irradiance (rms) errors averaged over bars weighted by their energy:
    the figures for frames with single bars or pairs on.
    """
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = unit(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    if len(x) != len(n) or len(x) == 0:
        raise FaceLightError(f"distant-model errors need as many normals as points (got {len(x)}, {len(n)})")
    if not lights.bars:
        raise FaceLightError("distant-model errors: the lights have no bars")
    if envmap is None:
        pos, I, ln = lights.point_lights()
        towards = np.mean([unit(b.rect.center - lights.sphere_center) for b in lights.bars], axis=0)
        envmap = envmap_from_points(pos, I, ln, lights.sphere_center, axis=towards)
    cell_bar = assign_cells_to_bars(envmap, lights)
    bars = {}
    E_near_all = np.zeros((len(x), 3))
    dir_acc = irr_acc = wsum_acc = 0.0
    for b, bar in enumerate(lights.bars):
        E_near = irradiance_near(x, n, bar.positions, bar.intensities,
                                 np.broadcast_to(bar.rect.normal, bar.positions.shape), raycaster)
        E_near_all += E_near
        cells = cell_bar == b
        sub = EnvMap(envmap.directions[cells], envmap.intensities[cells])
        E_env = irradiance_env(n, sub, x, raycaster) if cells.any() else np.zeros_like(E_near)
        w = _lum(E_near)
        lit = w > 0
        entry = {"cells": int(cells.sum())}
        if not cells.any() or not lit.any():
            entry["note"] = "no env-map cells for this bar" if not cells.any() else "the bar lights no face point"
            bars[bar.name] = entry
            continue
        strong = lit & (w >= min_share * np.median(w[lit]))
        cw = _lum(envmap.intensities[cells])
        d_env = unit((envmap.directions[cells] * cw[:, None]).sum(axis=0)) if cw.sum() > 0 else \
            unit(envmap.directions[cells].mean(axis=0))
        d_true = unit(bar.rect.center - x)
        ang = np.degrees(np.arccos(np.clip(d_true @ d_env, -1.0, 1.0)))
        rel = 100.0 * (_lum(E_env) - w) / np.where(lit, w, 1.0)
        ws = w[strong]
        entry.update({
            "direction_error_deg": {"mean": float(np.sum(ang[strong] * ws) / ws.sum()),
                                    "max": float(ang[strong].max())},
            "irradiance_error_percent": {"mean_abs": float(np.sum(np.abs(rel[strong]) * ws) / ws.sum()),
                                         "rms": float(np.sqrt(np.sum(rel[strong] ** 2 * ws) / ws.sum())),
                                         "max_abs": float(np.abs(rel[strong]).max())},
            "energy": float(w.sum()),
        })
        dir_acc += entry["direction_error_deg"]["mean"] * w.sum()
        irr_acc += entry["irradiance_error_percent"]["rms"] * w.sum()
        wsum_acc += w.sum()
        bars[bar.name] = entry
    E_env_all = irradiance_env(n, envmap, x, raycaster)
    w = _lum(E_near_all)
    lit = w > 0
    total = {"points": int(len(x)), "lit_points": int(lit.sum())}
    if lit.any():
        strong = lit & (w >= min_share * np.median(w[lit]))
        rel = 100.0 * (_lum(E_env_all) - w) / np.where(lit, w, 1.0)
        ws = w[strong]
        total["irradiance_error_percent"] = {"mean_abs": float(np.sum(np.abs(rel[strong]) * ws) / ws.sum()),
                                             "rms": float(np.sqrt(np.sum(rel[strong] ** 2 * ws) / ws.sum())),
                                             "max_abs": float(np.abs(rel[strong]).max())}
    if wsum_acc > 0:
        total["direction_error_deg_mean"] = dir_acc / wsum_acc
        total["bar_irradiance_error_percent_rms"] = irr_acc / wsum_acc
    return {"bars": bars, "total": total}
