"""The `compare` step's pure half: its inputs, records, composition and scores (no bpy).

blender_render.compare_render renders (it builds the scene and runs Cycles); this module decides
what it renders with and judges the result:

- inputs: the lights (`choose_lights`: the given lights.json, else CAPTURE/lights.json, else the
  ground truth's), the maps (`choose_maps`, `load_maps`) and the material parameters
  (`material_params`: the ground truth's, a fit.json beside the maps, else the defaults);
- the light groups (`light_groups`: the bars every frame lights together) and what synth.compose
  reads of a bar (`ComposeBar`); the bars' area lights are lights.emitters';
- the camera's image from the two raw renders (`compose_renders`: synth.compose's polarization);
- the scores (`error_metrics`) and the photo | render | signed error image (`compare_panels`:
  exposure, `srgb`, `diverging`; io.png writes it);
- compare.json's records (`CameraResult`, `CompareRecord`, `record_settings`, `carry_over`).

docs/compare.md describes the outputs, the tone mapping and the error images.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..base.errors import FaceLightError
from ..io.capture import CAPTURE_FILE, Capture
from ..io.exr import read_exr
from ..lights.model import Lights, load_lights
from . import IOR, ROUGHNESS, compose, read_layers

COMPARE_VERSION = 1
#: Cycles seed of the comparison renders: fixed (deterministic output) and unlike the small seeds
#: synthetic captures are made with, so render noise and photo noise are independent.
DEFAULT_SEED = 4_000_037
#: Defaults when neither the capture's ground truth nor the maps' fit.json gives them.
DEFAULT_ROUGHNESS = ROUGHNESS  # 0.45, Principled Roughness (GGX alpha = r^2)
DEFAULT_IOR = IOR  # 1.4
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


def rel_path(path: Path, root: Path) -> str:
    """`path` relative to `root` when inside it (`/`-separated, as compare.json records it on every
    OS), else as given."""
    try:
        return Path(path).resolve().relative_to(root.resolve()).as_posix()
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


# --- lights ----------------------------------------------------------------------------------
@dataclass
class ComposeBar:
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


# --- images ----------------------------------------------------------------------------------
def srgb(x: np.ndarray) -> np.ndarray:
    """Linear values -> display sRGB (the standard transfer curve), clipped to [0, 1] first."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


#: A blue - white - red diverging map (display sRGB values at t = -1, -0.5, 0, 0.5, 1).
DIVERGING_STOPS = np.array([[0.16, 0.28, 0.62], [0.50, 0.66, 0.88], [0.96, 0.96, 0.96], [0.93, 0.56, 0.42],
                       [0.66, 0.09, 0.13]])


def diverging(t: np.ndarray) -> np.ndarray:
    """(…) in [-1, 1] -> (…, 3) display colours (clipped outside)."""
    x = (np.clip(t, -1.0, 1.0) + 1.0) * 2.0  # 0 .. 4
    i = np.minimum(np.floor(x).astype(int), 3)
    f = (x - i)[..., None]
    return DIVERGING_STOPS[i] * (1 - f) + DIVERGING_STOPS[i + 1] * f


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
    """A render's scores against its photo over the face pixels, RGB pooled (CameraResult's fields):
    RMSE, and RMSE, bias and mean absolute error relative to the photo's mean."""
    p, r = photo[face].astype(np.float64), render[face].astype(np.float64)
    if p.size == 0:
        return {"face_pixels": 0, "photo_mean": 0.0, "rmse": 0.0, "rmse_rel": 0.0, "bias_rel": 0.0,
                "mean_abs_rel_error": 0.0}
    mean = float(p.mean())
    rmse = float(np.sqrt(np.mean((r - p) ** 2)))
    den = mean if mean > 0 else 1.0
    return {"face_pixels": int(face.sum()), "photo_mean": mean, "rmse": rmse, "rmse_rel": rmse / den,
            "bias_rel": float((r.mean() - mean) / den), "mean_abs_rel_error": float(np.abs(r - p).mean() / den)}


def read_photo(capture: Capture, frame, cam) -> np.ndarray:
    rel = frame.images.get(cam.name)
    if rel is None:
        raise FaceLightError(f"frame {frame.name!r} has no photo for camera {cam.name!r}; pick a camera it "
                             f"has ({', '.join(sorted(frame.images)) or 'none'})", str(capture.root / CAPTURE_FILE))
    a = read_exr(capture.path(rel))
    return np.repeat(a[..., None], 3, axis=-1) if a.ndim == 2 else a[..., :3].astype(np.float32)


def mask_at(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest texel of `mask` (row 0 = v near 1) at per-pixel UVs (H, W, 2)."""
    H, W = mask.shape
    col = np.clip((uv[..., 0] * W).astype(int), 0, W - 1)
    row = np.clip(((1.0 - uv[..., 1]) * H).astype(int), 0, H - 1)
    return mask[row, col]


# --- the camera's image and the record ------------------------------------------------------
def compose_renders(cam, paths, compose_bars, params, want_uv, view_layer: str):
    """The camera's image for the frame (sum over light groups, polarization composed), its
    coverage alpha and (optionally) the UV pass, from the two raw renders (multilayer EXRs whose
    parts are named after `view_layer`)."""
    combined = f"{view_layer}.Combined"
    names = list(compose_bars)
    layers = [f"{combined}_{n}" for n in names]
    d = read_layers(paths["diffuse"], layers)
    s = read_layers(paths["specular"], layers)
    geo = read_layers(paths["specular"], [f"{view_layer}.Position", f"{view_layer}.Normal"], ("X", "Y", "Z"))
    alpha = read_layers(paths["specular"], [combined], ("A",))[combined][..., 0]
    uv = None
    if want_uv:
        uv = read_layers(paths["specular"], [f"{view_layer}.UV"], ("U", "V"))[f"{view_layer}.UV"]
    if not names:  # no bar lit: black
        return np.zeros(alpha.shape + (3,), np.float32), alpha, uv
    frames = compose.compose_camera(cam, {n: d[f"{combined}_{n}"] for n in names},
                                    {n: s[f"{combined}_{n}"] for n in names},
                                    geo[f"{view_layer}.Position"], geo[f"{view_layer}.Normal"], alpha,
                                    compose_bars, params["roughness"], params["ior"], params["specular_scale"],
                                    params["points_per_bar"])
    return np.maximum(frames["all_on"], 0.0).astype(np.float32), alpha, uv


def record_settings(record: CompareRecord) -> dict:
    """The settings a camera's compare.json entry records."""
    return {"samples": record.samples, "seed": record.seed, "lights": f"{record.lights_source}: {record.lights_path}",
            "maps": f"{record.maps_source}: {record.maps_path}", "params": dict(record.params),
            "exposure_key": EXPOSURE_KEY, "error_scale_rel": ERROR_SCALE_REL}


def carry_over(out: Path, tmp: Path, written: dict) -> list[dict]:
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
