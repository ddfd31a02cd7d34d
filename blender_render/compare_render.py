"""The `compare` step: Cycles renders of a capture's maps under its lights, beside its photos.

`run_compare(capture, out=None, cameras=None, frame=None, lights=None, maps=None, samples=32, ...)`
builds the capture in Blender (cameras with exact intrinsics and pose, the mesh: import_capture's
`build_scene`), adds each LED bar of lights.json as a rectangular area light of the bar's size and
pose, gives the mesh the Principled material made from the maps (synth_render's mapping), renders
each requested camera for one frame, composes the polarized image exactly as the synthetic photos
are composed (synth.compose), and writes into `out` (default CAPTURE/renders, replaced atomically):

    <frame>/<camera>.exr            the render (RGBA float32, photo units; A = mesh coverage)
    <frame>/<camera>_compare.png    photo | render | signed error (render - photo)
    compare.json                    per frame and camera: RMSE, relative errors, times, settings

Render route (the one of the synthetic captures, docs/synthetic-captures.md): per camera a
diffuse-only and a specular-only render with one light group per set of bars always lit together
(the capture's frames define these sets: a pair of the synthetic rig is one), then per pixel the
polarization factors of each group (1 - s0 on the diffuse, polarized over unpolarized Fresnel on
the specular, the leak through a crossed analyzer) from the Position and Normal passes.

Light units (lights.json, design.md): a point's intensity is radiant intensity along the bar normal
with a cosine fall-off, so a bar of area w h emitting uniformly has radiance
L = (sum of its points' intensities) / (w h) and Blender power P = pi w h L
(synth_render.area_light; tests/test_cycles_units.py measures that Cycles then emits L). Bars whose
points are the cell centres of a grid on the rectangle (Rectangle.sample_points) and whose
intensities differ are split into one area light per cell, so the render keeps the fitted
variation along the bar; otherwise one uniform area light per bar.

docs/compare.md describes the outputs, the tone mapping and the error images.
"""

from __future__ import annotations

import json
import shutil
import struct
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import bpy
import numpy as np

from . import synth_render as sr
from .cameras import apply_render_settings
from .core import import_names, module
from .import_capture import build_scene

synth_core = module("synth")
atomic_dir, write_json_atomic = import_names("base.atomic", "atomic_dir", "write_json_atomic")
FaceLightError = module("base.errors").FaceLightError
to_blender = module("geometry.camera").to_blender
CAPTURE_FILE, Capture, load_capture = import_names("io.capture", "CAPTURE_FILE", "Capture", "load_capture")
read_exr, write_exr = import_names("io.exr", "read_exr", "write_exr")
load_obj = module("io.obj").load_obj
BarLight, Lights, grid_columns, load_lights = import_names(
    "lights.model", "BarLight", "Lights", "grid_columns", "load_lights")
compose = module("synth.compose")

COMPARE_VERSION = 1
#: Cycles seed of the comparison renders: fixed (deterministic output) and unlike the small seeds
#: synthetic captures are made with, so render noise and photo noise are independent.
DEFAULT_SEED = 4_000_037
#: Defaults when neither the capture's ground truth nor the maps' fit.json gives them.
DEFAULT_ROUGHNESS = synth_core.ROUGHNESS  # 0.45, Principled Roughness (GGX alpha = r^2)
DEFAULT_IOR = synth_core.IOR  # 1.4
DEFAULT_POINTS_PER_BAR = 4  # points along a bar for the per-pixel polarization ratios
DEFAULT_BOUNCES = (4, 3, 2)  # max, diffuse, glossy (the synthetic captures' settings)
#: Pixels count as face pixels when the mesh covers them fully (render alpha) and, if the maps'
#: mask.exr has holes, the texel seen there is observed (mask > 0.5).
COVERAGE_MIN = 0.999
#: Tone mapping of the PNG panels: linear x EXPOSURE_KEY / (99th percentile of the photo's face
#: pixels, max over RGB), clipped, then the sRGB curve. Photo and render share the factor.
EXPOSURE_KEY = 0.9
#: Signed error panel: luminance of (render - photo), full colour at +-ERROR_SCALE_REL x the mean
#: face luminance of the photo (red: render brighter, blue: darker); non-face pixels grey.
ERROR_SCALE_REL = 0.25
LUMA = np.array([0.2126, 0.7152, 0.0722])
MAP_FILES = ("diffuse", "specular", "normal_tangent", "mask")


# --- record ----------------------------------------------------------------------------------
@dataclass
class CameraResult:
    frame: str
    camera: str
    cross_polarized: bool
    width: int
    height: int
    face_pixels: int
    photo_mean: float  # mean over face pixels and RGB, photo units
    rmse: float  # over face pixels and RGB, photo units
    rmse_rel: float  # rmse / photo_mean
    bias_rel: float  # (sum render - sum photo) / sum photo over face pixels (signed)
    mean_abs_rel_error: float  # mean |render - photo| / mean photo over face pixels
    exposure: float  # tone-mapping factor of the PNG (linear multiplier)
    error_scale: float  # luminance error shown at full colour in the PNG (photo units)
    render: str  # paths relative to the output folder
    compare_png: str
    seconds: dict[str, float] = field(default_factory=dict)
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class CompareRecord:
    capture: str
    out: str
    frame: str
    samples: int
    seed: int
    lights_source: str  # "given", "capture" (CAPTURE/lights.json) or "ground_truth"
    lights_path: str
    maps_source: str  # "given", "capture" (CAPTURE/maps) or "ground_truth"
    maps_path: str
    params: dict  # roughness, ior, specular_scale, points_per_bar, bounces and where they came from
    cameras: list[CameraResult] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        cams = ", ".join(f"{c.camera} RMSE {100 * c.rmse_rel:.1f} % bias {100 * c.bias_rel:+.1f} %"
                         for c in self.cameras)
        return (f"compared {self.frame} ({self.samples} spp): {cams} (of the photo's face mean; "
                f"lights: {self.lights_source} {self.lights_path}; maps: {self.maps_source} {self.maps_path}); "
                f"wrote {self.out} in {self.seconds.get('total', 0.0):.1f} s")

    def to_dict(self) -> dict:
        return asdict(self)


# --- inputs ----------------------------------------------------------------------------------
@dataclass
class Maps:
    diffuse: np.ndarray  # (H, W, 3)
    specular: np.ndarray  # (H, W)
    normal_tangent: np.ndarray  # (H, W, 3), 0.5 n + 0.5
    mask: np.ndarray | None  # (H, W) or None (all observed)


def _rel(path: Path, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(root.resolve()))
    except ValueError:
        return str(path)


def choose_lights(capture: Capture, lights) -> tuple[Lights, str, Path]:
    """The given lights.json, else CAPTURE/lights.json, else the ground truth's."""
    if lights is not None:
        path, source = Path(lights), "given"
        if not path.is_file():
            raise FaceLightError("lights file not found; pass an existing lights.json with --lights, "
                                 "or run `calibrate` to make one", str(path))
    elif (capture.root / "lights.json").is_file():
        path, source = capture.root / "lights.json", "capture"
    elif capture.ground_truth and capture.ground_truth.get("lights"):
        path, source = capture.path(capture.ground_truth["lights"]), "ground_truth"
        if not path.is_file():
            raise FaceLightError("ground-truth lights file not found (named in capture.json "
                                 "ground_truth.lights); pass --lights", str(path))
    else:
        raise FaceLightError(f"no lights: neither {capture.root / 'lights.json'} nor ground-truth lights exist; "
                             f"run `python -m facelight_addon calibrate {capture.root}` or pass --lights",
                             str(capture.root / CAPTURE_FILE))
    return load_lights(path), source, path


def choose_maps(capture: Capture, maps) -> tuple[dict[str, Path], str, Path]:
    """Paths of diffuse, specular, normal_tangent (and mask, when present) from the given
    folder, else CAPTURE/maps, else the ground truth's."""
    required = MAP_FILES[:3]
    if maps is not None or (capture.root / "maps").is_dir():
        folder = Path(maps) if maps is not None else capture.root / "maps"
        source = "given" if maps is not None else "capture"
        if not folder.is_dir():
            raise FaceLightError("maps folder not found; pass the folder `fit` wrote (with diffuse.exr, "
                                 "specular.exr, normal_tangent.exr) with --maps", str(folder))
        paths = {k: folder / f"{k}.exr" for k in MAP_FILES}
        where = folder
    elif capture.ground_truth and capture.ground_truth.get("maps"):
        gt = capture.ground_truth["maps"]
        paths = {k: capture.path(gt[k]) for k in MAP_FILES if gt.get(k)}
        source, where = "ground_truth", capture.root / CAPTURE_FILE
        for k in required:
            if k not in paths:
                raise FaceLightError(f"ground_truth.maps has no {k!r} map; pass a maps folder with --maps",
                                     str(where))
    else:
        raise FaceLightError(f"no maps: neither {capture.root / 'maps'} nor ground-truth maps exist; "
                             f"run `python -m facelight_addon fit {capture.root} ...` or pass --maps",
                             str(capture.root / CAPTURE_FILE))
    for k in required:
        if not paths[k].is_file():
            raise FaceLightError(f"{k} map not found; compare needs diffuse.exr, specular.exr and "
                                 f"normal_tangent.exr (run `fit`, or pass --maps FOLDER)", str(paths[k]))
    if "mask" in paths and not paths["mask"].is_file():
        del paths["mask"]
    return paths, source, where


def load_maps(paths: dict[str, Path]) -> Maps:
    def first(a):
        return a if a.ndim == 2 else a[..., 0]

    def rgb(a):
        return np.repeat(a[..., None], 3, axis=-1) if a.ndim == 2 else a[..., :3]

    d = rgb(read_exr(paths["diffuse"]))
    s = first(read_exr(paths["specular"]))
    n = rgb(read_exr(paths["normal_tangent"]))
    m = first(read_exr(paths["mask"])) if "mask" in paths else None
    if m is not None and np.all(m > 0.5):
        m = None
    return Maps(d.astype(np.float32), s.astype(np.float32), n.astype(np.float32), m)


def material_params(capture: Capture, maps_dir: Path, maps_source: str) -> dict:
    """Roughness, IOR, polarization points and bounces: the ground truth's params for
    ground-truth maps, else a fit.json beside the maps, else the defaults."""
    out = {"roughness": DEFAULT_ROUGHNESS, "ior": DEFAULT_IOR, "points_per_bar": DEFAULT_POINTS_PER_BAR,
           "bounces": list(DEFAULT_BOUNCES), "source": "defaults"}
    params = None
    if maps_source == "ground_truth":
        params, src = (capture.ground_truth or {}).get("params") or {}, "ground_truth.params"
    elif (Path(maps_dir) / "fit.json").is_file():
        try:
            doc = json.loads((Path(maps_dir) / "fit.json").read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise FaceLightError(f"cannot read fit.json: {err}", str(Path(maps_dir) / "fit.json")) from None
        params, src = (doc.get("params") or doc) if isinstance(doc, dict) else {}, "fit.json"
    if params:
        used = False
        for key in ("roughness", "ior"):
            if isinstance(params.get(key), (int, float)):
                out[key], used = float(params[key]), True
        if isinstance(params.get("bar_points_for_ratio"), int):
            out["points_per_bar"] = int(params["bar_points_for_ratio"])
        r = params.get("render") or {}
        b = [r.get("max_bounces"), r.get("diffuse_bounces"), r.get("glossy_bounces")]
        if all(isinstance(x, int) for x in b):
            out["bounces"] = b
        if used:
            out["source"] = src
    return out


# --- lights in Blender -----------------------------------------------------------------------
@dataclass
class _ComposeBar:
    """What synth.compose.pair_factors reads of a bar: `width_axis` (there: the polarizer axis),
    `normal`, and `grid(n)` (points along the bar's long axis)."""

    width_axis: np.ndarray
    normal: np.ndarray
    center: np.ndarray
    long_axis: np.ndarray
    length: float

    def grid(self, n_h: int, n_w: int = 1) -> np.ndarray:
        t = (np.arange(n_h) + 0.5) / n_h - 0.5
        return self.center + t[:, None] * self.length * self.long_axis


def light_groups(capture: Capture, bars_on: list[str]) -> list[list[str]]:
    """The bars of `bars_on` grouped into sets that every frame lights together (a synthetic
    rig's pairs), in capture order."""
    sig = {b: tuple(b in f.bars_on(capture.bars) for f in capture.frames) for b in bars_on}
    groups: dict[tuple, list[str]] = {}
    for b in bars_on:
        groups.setdefault(sig[b], []).append(b)
    return list(groups.values())


def bar_emitters(bar: BarLight) -> tuple[list[tuple[float, float, np.ndarray, np.ndarray]], str]:
    """(width, height, RGB radiance, 4x4 matrix_world) of the area lights of one bar, and 'uniform'
    or 'cells'. Radiance from the points' radiant intensities: L = sum I / area (Lambertian)."""
    r = bar.rect
    I = np.maximum(np.asarray(bar.intensities, dtype=np.float64).reshape(-1, 3), 0.0)
    wa, ha, n = r.width_axis, r.height_axis, r.normal
    if np.linalg.det(np.stack([wa, ha, -n], axis=1)) < 0:  # Blender needs a right-handed frame
        ha = -ha  # the same rectangle; emission along local -Z = the normal

    def matrix(center):
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = wa, ha, -n, center
        return m

    count = len(I)
    if count > 1 and np.ptp(I, axis=0).max() > 1e-3 * max(I.max(), 1e-30):
        grid = r.sample_points(count)
        d = np.linalg.norm(bar.positions[:, None, :] - grid[None, :, :], axis=-1)
        match = d.argmin(axis=1)
        n_w = grid_columns(count, r.width, r.height)
        cw, ch = r.width / n_w, r.height / (count // n_w)
        if len(set(match.tolist())) == count and d.min(axis=1).max() < 1e-3 * min(cw, ch):
            return [(cw, ch, I[i] / (cw * ch), matrix(grid[match[i]])) for i in range(count)], "cells"
    L = I.sum(axis=0) / (r.width * r.height)
    return [(r.width, r.height, L, matrix(r.center))], "uniform"


def add_lights(scene, capture: Capture, lights: Lights, lights_path: Path, groups: list[list[str]]):
    """Area lights for the bars of `groups` (one light group each); returns ({group name: compose
    bars}, {bar: 'uniform'|'cells'}, notes)."""
    view_layer = scene.view_layers[sr.VIEW_LAYER]
    col = bpy.data.collections.new("Compare Lights")
    scene.collection.children.link(col)
    compose_bars: dict[str, list[_ComposeBar]] = {}
    kinds, notes = {}, []
    for gi, names in enumerate(groups):
        gname = f"lg{gi:02d}"
        view_layer.lightgroups.add(name=gname)
        compose_bars[gname] = []
        for name in names:
            try:
                bar = lights.bar(name)
            except FaceLightError:
                raise FaceLightError(f"no bar {name!r} (the frame lights it); use lights of this capture's "
                                     f"rig", str(lights_path)) from None
            axis = capture.bar(name).polarizer_axis
            if axis not in ("width", "height"):
                raise FaceLightError(f"bars: {name} has no polarizer; compare composes linearly polarized "
                                     f"bar light only (the synthetic-capture model)", str(capture.root / CAPTURE_FILE))
            r = bar.rect
            emit, kind = bar_emitters(bar)
            kinds[name] = kind
            if not any(float(L.max()) > 0 for _, _, L, _ in emit):
                notes.append(f"bar {name} has no light (zero intensities): left out")
                continue
            for k, (w, h, L, m) in enumerate(emit):
                if float(L.max()) > 0:
                    sr.area_light(name if len(emit) == 1 else f"{name}.{k:02d}", w, h, L, m, col, gname)
            long_axis, length = (r.height_axis, r.height) if r.height >= r.width else (r.width_axis, r.width)
            compose_bars[gname].append(_ComposeBar(r.width_axis if axis == "width" else r.height_axis,
                                                   r.normal, r.center, long_axis, length))
    return compose_bars, kinds, notes


# --- images ----------------------------------------------------------------------------------
def srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


#: A blue - white - red diverging map (display sRGB values at t = -1, -0.5, 0, 0.5, 1).
_DIVERGING = np.array([[0.16, 0.28, 0.62], [0.50, 0.66, 0.88], [0.96, 0.96, 0.96], [0.93, 0.56, 0.42],
                       [0.66, 0.09, 0.13]])


def diverging(t: np.ndarray) -> np.ndarray:
    """(…) in [-1, 1] -> (…, 3) display colours (clipped outside)."""
    x = (np.clip(t, -1.0, 1.0) + 1.0) * 2.0  # 0 .. 4
    i = np.minimum(np.floor(x).astype(int), 3)
    f = (x - i)[..., None]
    return _DIVERGING[i] * (1 - f) + _DIVERGING[i + 1] * f


def write_png(path: Path, rgb: np.ndarray) -> Path:
    """8-bit RGB PNG from (H, W, 3) display values in [0, 1] (row 0 = top); zlib + struct only."""
    a = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    h, w, _ = a.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), a.reshape(h, 3 * w)], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(png)
    return Path(path)


def compare_panels(photo: np.ndarray, render: np.ndarray, face: np.ndarray, gap: int = 2):
    """photo | render | signed error as display RGB, with the exposure factor and the error
    scale (photo units of luminance at full colour)."""
    if face.any():
        ref = float(np.percentile(photo[face].max(axis=-1), 99))
        mean_luma = float((photo[face] @ LUMA).mean())
    else:
        ref, mean_luma = float(photo.max()), float((photo @ LUMA).mean())
    exposure = EXPOSURE_KEY / ref if ref > 0 else 1.0
    scale = ERROR_SCALE_REL * mean_luma if mean_luma > 0 else 1.0
    err = diverging(((render - photo) @ LUMA) / scale)
    err[~face] = 0.35
    h, w = face.shape
    sep = np.full((h, gap, 3), 0.18)
    img = np.concatenate([srgb(photo * exposure), sep, srgb(render * exposure), sep, err], axis=1)
    return img, exposure, scale


def error_metrics(photo: np.ndarray, render: np.ndarray, face: np.ndarray) -> dict:
    p, r = photo[face].astype(np.float64), render[face].astype(np.float64)
    if p.size == 0:
        return {"face_pixels": 0, "photo_mean": 0.0, "rmse": 0.0, "rmse_rel": 0.0, "bias_rel": 0.0,
                "mean_abs_rel_error": 0.0}
    mean = float(p.mean())
    rmse = float(np.sqrt(np.mean((r - p) ** 2)))
    den = mean if mean > 0 else 1.0
    return {"face_pixels": int(face.sum()), "photo_mean": mean, "rmse": rmse, "rmse_rel": rmse / den,
            "bias_rel": float((r.mean() - mean) / den), "mean_abs_rel_error": float(np.abs(r - p).mean() / den)}


def _read_photo(capture: Capture, frame, cam) -> np.ndarray:
    rel = frame.images.get(cam.name)
    if rel is None:
        raise FaceLightError(f"frame {frame.name!r} has no photo for camera {cam.name!r}; pick a camera it "
                             f"has ({', '.join(sorted(frame.images)) or 'none'})", str(capture.root / CAPTURE_FILE))
    a = read_exr(capture.path(rel))
    return np.repeat(a[..., None], 3, axis=-1) if a.ndim == 2 else a[..., :3].astype(np.float32)


def _mask_at(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest texel of `mask` (row 0 = v near 1) at per-pixel UVs (H, W, 2)."""
    H, W = mask.shape
    col = np.clip((uv[..., 0] * W).astype(int), 0, W - 1)
    row = np.clip(((1.0 - uv[..., 1]) * H).astype(int), 0, H - 1)
    return mask[row, col]


# --- the step --------------------------------------------------------------------------------
def run_compare(capture: Path | str, out: Path | str | None = None, cameras: list[str] | None = None,
                frame: str | None = None, lights: Path | str | None = None, maps: Path | str | None = None,
                samples: int = 32, progress: Callable[[str], None] | None = None,
                seed: int = DEFAULT_SEED) -> CompareRecord:
    """Render `cameras` (default: the first) for `frame` (default: the first) and compare with the
    photos; write `out` (default CAPTURE/renders) atomically. See the module docstring."""
    progress = progress or (lambda s: None)
    t_all = time.perf_counter()
    if not bpy.app.background:
        raise FaceLightError("compare resets Blender to factory settings: run it headless "
                             "(python -m facelight_addon compare, or blender --background)")
    samples = int(samples)
    if samples < 1:
        raise FaceLightError(f"samples must be at least 1 (got {samples})")
    cap = load_capture(capture)
    out = Path(out) if out is not None else cap.root / "renders"
    if not cap.cameras or not cap.frames:
        raise FaceLightError("the capture has no cameras or no frames: nothing to compare",
                             str(cap.root / CAPTURE_FILE))
    cams = [cap.camera(n) for n in cameras] if cameras else [cap.cameras[0]]
    fr = cap.frame(frame) if frame else cap.frames[0]
    for c in cams:  # bad input first, before Blender is touched
        if c.name not in fr.images:
            _read_photo(cap, fr, c)
    lights_obj, lights_source, lights_path = choose_lights(cap, lights)
    map_paths, maps_source, maps_where = choose_maps(cap, maps)
    maps_arr = load_maps(map_paths)
    params = material_params(cap, maps_where if maps_source != "ground_truth" else cap.root, maps_source)
    spec_max = float(maps_arr.specular.max()) if maps_arr.specular.size else 0.0
    specular_scale = max(synth_core.SPECULAR_SCALE, float(np.ceil(spec_max)))
    params["specular_scale"] = specular_scale
    notes = []
    if any(c.has_distortion for c in cams):
        notes.append("cameras with lens distortion: Cycles renders the ideal pinhole image, so the photo "
                     "and the render differ away from the image centre")
    record = CompareRecord(str(cap.root), str(out), fr.name, samples, int(seed), lights_source,
                           _rel(lights_path, cap.root), maps_source,
                           _rel(maps_where, cap.root) if maps_source != "ground_truth" else "ground_truth.maps",
                           params, notes=notes)

    t0 = time.perf_counter()
    progress(f"compare: building the scene ({cap.name}, frame {fr.name}, lights {lights_source}, "
             f"maps {maps_source})")
    scene = sr.reset_scene()
    sr.deterministic_cycles(scene, samples, int(seed), *params["bounces"])
    mesh = load_obj(cap.path(cap.mesh))
    built = build_scene(scene, cap, mesh, load_photos=False)
    mat_d, mat_s = sr.maps_materials(maps_arr.diffuse, maps_arr.specular, maps_arr.normal_tangent,
                                     params["roughness"], params["ior"], specular_scale, prefix="maps",
                                     name="compare")
    head = built.mesh
    head.data.materials.clear()
    head.data.materials.append(mat_d)
    groups = light_groups(cap, fr.bars_on(cap.bars))
    compose_bars, kinds, light_notes = add_lights(scene, cap, lights_obj, lights_path, groups)
    record.notes += light_notes
    if "cells" in kinds.values():
        record.notes.append(f"{sum(k == 'cells' for k in kinds.values())} bars with varying point intensities "
                            f"rendered as one area light per cell")
    view_layer = scene.view_layers[sr.VIEW_LAYER]
    record.seconds["scene"] = round(time.perf_counter() - t0, 3)

    written: dict[tuple[str, str], dict] = {}
    with atomic_dir(out) as tmp:
        raw = tmp / ".raw"
        for cam in cams:
            times = {}
            obj = built.cameras[cam.name]
            scene.camera = obj
            apply_render_settings(scene, to_blender(cam))
            paths = {}
            for kind, mat in (("diffuse", mat_d), ("specular", mat_s)):
                head.data.materials[0] = mat
                sr.set_passes(view_layer, geometry=(kind == "specular"))
                view_layer.use_pass_uv = kind == "specular" and maps_arr.mask is not None
                progress(f"compare: render {cam.name} {kind} ({cam.width}x{cam.height}, {samples} spp)")
                t1 = time.perf_counter()
                paths[kind] = sr.render_to(scene, raw / f"{cam.name}_{kind}.exr", quiet=True)
                times[f"render_{kind}"] = round(time.perf_counter() - t1, 3)
            t1 = time.perf_counter()
            render, alpha, uv = _compose(cam, paths, compose_bars, params, maps_arr.mask is not None)
            for p in paths.values():
                Path(p).unlink(missing_ok=True)
            times["compose"] = round(time.perf_counter() - t1, 3)
            t1 = time.perf_counter()
            photo = _read_photo(cap, fr, cam)
            if photo.shape[:2] != render.shape[:2]:
                raise FaceLightError(f"photo is {photo.shape[1]}x{photo.shape[0]}, camera {cam.name} renders "
                                     f"{render.shape[1]}x{render.shape[0]}", str(cap.path(fr.images[cam.name])))
            face = alpha >= COVERAGE_MIN
            if maps_arr.mask is not None:
                face &= _mask_at(maps_arr.mask, uv / np.maximum(alpha, 1e-6)[..., None]) > 0.5
            rel_exr = f"{fr.name}/{cam.name}.exr"
            rel_png = f"{fr.name}/{cam.name}_compare.png"
            write_exr(tmp / rel_exr, np.concatenate([render, alpha[..., None]], axis=-1).astype(np.float32))
            panels, exposure, scale = compare_panels(photo, render, face)
            write_png(tmp / rel_png, panels)
            times["write"] = round(time.perf_counter() - t1, 3)
            times["total"] = round(sum(times.values()), 3)
            m = error_metrics(photo, render, face)
            res = CameraResult(fr.name, cam.name, cam.cross_polarized, cam.width, cam.height, exposure=exposure,
                               error_scale=scale, render=rel_exr, compare_png=rel_png, seconds=times,
                               settings=_settings(record), **m)
            record.cameras.append(res)
            written[(fr.name, cam.name)] = res.to_dict()
            progress(f"compare: {cam.name}: RMSE {100 * res.rmse_rel:.1f} % of the photo mean, "
                     f"bias {100 * res.bias_rel:+.1f} % ({times['total']:.1f} s)")
        shutil.rmtree(raw, ignore_errors=True)
        results = _carry_over(out, tmp, written) + list(written.values())
        write_json_atomic(tmp / "compare.json", {"version": COMPARE_VERSION, "capture": str(cap.root),
                                                 "results": results})
    record.seconds["total"] = round(time.perf_counter() - t_all, 3)
    return record


def _settings(record: CompareRecord) -> dict:
    return {"samples": record.samples, "seed": record.seed, "lights": f"{record.lights_source}: {record.lights_path}",
            "maps": f"{record.maps_source}: {record.maps_path}", "params": dict(record.params),
            "exposure_key": EXPOSURE_KEY, "error_scale_rel": ERROR_SCALE_REL}


def _compose(cam, paths, compose_bars, params, want_uv):
    """The camera's image for the frame (sum over light groups, polarization composed), its
    coverage alpha and (optionally) the UV pass, from the two raw renders."""
    combined = f"{sr.VIEW_LAYER}.Combined"
    names = list(compose_bars)
    layers = [f"{combined}_{n}" for n in names]
    d = synth_core.read_layers(paths["diffuse"], layers)
    s = synth_core.read_layers(paths["specular"], layers)
    geo = synth_core.read_layers(paths["specular"], [f"{sr.VIEW_LAYER}.Position", f"{sr.VIEW_LAYER}.Normal"],
                                  ("X", "Y", "Z"))
    alpha = synth_core.read_layers(paths["specular"], [combined], ("A",))[combined][..., 0]
    uv = None
    if want_uv:
        uv = synth_core.read_layers(paths["specular"], [f"{sr.VIEW_LAYER}.UV"], ("U", "V"))[f"{sr.VIEW_LAYER}.UV"]
    if not names:  # no bar lit: black
        return np.zeros(alpha.shape + (3,), np.float32), alpha, uv
    frames = compose.compose_camera(cam, {n: d[f"{combined}_{n}"] for n in names},
                                    {n: s[f"{combined}_{n}"] for n in names},
                                    geo[f"{sr.VIEW_LAYER}.Position"], geo[f"{sr.VIEW_LAYER}.Normal"], alpha,
                                    compose_bars, params["roughness"], params["ior"], params["specular_scale"],
                                    params["points_per_bar"])
    return np.maximum(frames["all_on"], 0.0).astype(np.float32), alpha, uv


def _carry_over(out: Path, tmp: Path, written: dict) -> list[dict]:
    """Results of other frames/cameras in an earlier output folder: their files are copied into
    the new folder and their entries kept (a run replaces only what it renders)."""
    old = out / "compare.json"
    if not old.is_file():
        return []
    try:
        doc = json.loads(old.read_text(encoding="utf-8"))
        entries = list(doc.get("results") or [])
    except (OSError, json.JSONDecodeError, AttributeError, TypeError):
        return []
    kept = []
    for e in entries:
        if not isinstance(e, dict) or (e.get("frame"), e.get("camera")) in written:
            continue
        files = [e.get("render"), e.get("compare_png")]
        if not all(isinstance(f, str) and (out / f).is_file() for f in files):
            continue
        for f in files:
            (tmp / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(out / f, tmp / f)
        kept.append(e)
    return kept


__all__ = ["run_compare", "CompareRecord", "CameraResult", "choose_lights", "choose_maps", "load_maps",
           "bar_emitters", "light_groups", "write_png", "compare_panels", "error_metrics", "diverging", "srgb"]
