"""Synthetic captures: procedural head, ground-truth maps, a paper-like rig, Cycles renders.

`run_synth(out, preset, seed, progress)` writes a complete capture folder (capture format v1 with
"ground_truth") atomically: the folder appears whole or not at all. Same preset and seed give
byte-identical files. docs/synthetic-captures.md describes the rig, the render route, the
Principled mapping and the polarization composition.

Layout written:
  capture.json, geometry/face.obj,
  mirror/camNN.exr (all bars on), mirror/annotations.json (ground-truth outline and corners),
  frames/all_on/camNN.exr, frames/pairPP/camNN.exr,
  gt/lights.json, gt/diffuse.exr, gt/specular.exr, gt/normal.exr, gt/normal_tangent.exr, gt/mask.exr,
  gt/twin/pairPP/camNN.exr (the noise twin, below)

Two face renders per camera (`noise_twin`, default on), seeds `seed` and `seed + TWIN_SEED_OFFSET`.
The pair photos come from the first, the all-on photo from the second: an exposure of its own,
as in a studio, not the sum of the pair photos (that sum would share each held-out pair's
noise with the frame that carries most of a fit's information). The second render's pair frames
are the noise twin (ground_truth.noise_twin): the same images with independent Monte Carlo
noise. With photo P = T + n and twin Q = T + n' of a frame the fit did not use (T noise-free),

    E |R - P|^2 = |R - T|^2 + E|n|^2      and      E |P - Q|^2 / 2 = E|n|^2,

so |R - P|^2 - |P - Q|^2 / 2 estimates a re-render's own error |R - T|^2 without bias, for any
sampling of the images and for sums over UV cells alike (fit.py, FitOptions.noise_twin). A pair
frame gets ~1/16 of a render's samples through its light group (~13 % noise per pixel on the
sample capture), so without this every light model's held-out error sits near the photos' noise.

That is the default route, skin "facelight": FaceLight's own reflectance model. `skin=
"principled-sss"` (synth --skin principled-sss, synth.principled) renders Cycles's own Principled
BSDF with random-walk subsurface scattering instead, one render per view and frame: photos that
are not FaceLight's model, to check what the fit's defaults do on a capture rendered differently.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..base.atomic import atomic_dir, write_json_atomic
from ..base.blender_side import import_blender_side
from ..base.errors import FaceLightError
from ..io.capture import save_capture, validate_capture
from ..io.exr import read_layers, write_exr
from ..io.obj import write_obj
from . import compose, head, principled
from . import maps as maps_mod
from . import rig as rig_mod
from .presets import PRESETS, Preset, get_preset
from .principled import SKINS, photo_of_render
from .scene import RenderSettings, SceneSpec

__all__ = ["run_synth", "SynthRecord", "PRESETS", "get_preset", "ROUGHNESS", "IOR", "SPECULAR_SCALE"]

#: one global roughness (Principled 'Roughness'; GGX alpha = ROUGHNESS**2)
ROUGHNESS = 0.45
#: skin index of refraction
IOR = 1.4
#: the specular render's closure holds rho_s / SPECULAR_SCALE (rho_s <= 2 in the maps)
SPECULAR_SCALE = 2.0
#: the second face render's Cycles seed is seed + this (any other seed gives independent noise)
TWIN_SEED_OFFSET = 7919
TWIN_DIR = "gt/twin"


@dataclass
class SynthRecord:
    """What run_synth did: sizes and timings (seconds)."""

    out: str
    preset: str
    seed: int
    cameras: int
    bars: int
    frames: int
    triangles: int
    map_resolution: int
    image_size: tuple[int, int]
    sphere_image_radius_px: float
    samples: int
    files: int
    bytes: int
    seconds: dict[str, float] = field(default_factory=dict)
    validation_problems: list[str] = field(default_factory=list)
    skin: str = "facelight"

    def summary(self) -> str:
        t = self.seconds
        return (f"wrote {self.out}: preset {self.preset}{'' if self.skin == 'facelight' else ', skin ' + self.skin}, "
                f"seed {self.seed}, {self.cameras} cameras "
                f"{self.image_size[0]}x{self.image_size[1]}, {self.bars} bars, {self.frames} frames, "
                f"{self.triangles} triangles, maps {self.map_resolution}^2, {self.files} files, "
                f"{self.bytes / 1e6:.1f} MB, {t.get('total', 0):.1f} s "
                f"(renders {t.get('render_face', 0) + t.get('render_mirror', 0):.1f} s)")

    def to_dict(self) -> dict:
        return asdict(self)


def _write_maps(folder: Path, maps, half: bool = False) -> dict[str, str]:
    rel = {}
    for key, arr in (("diffuse", maps.diffuse), ("specular", maps.specular), ("normal", maps.normal),
                     ("normal_tangent", maps.normal_tangent), ("mask", maps.mask)):
        write_exr(folder / "gt" / f"{key}.exr", arr, half=half)
        rel[key] = f"gt/{key}.exr"
    return rel


def _capture_document(rig, writer: "_PhotoWriter", map_rel: dict, params: dict, pair_names: list[str],
                      noise_twin: bool, twin_seed: int | None) -> dict:
    """capture.json of the synthetic capture: its rig, photos, frames and ground truth."""
    return {
        "format": "facelight-capture",
        "version": 1,
        "cameras": [c.to_dict() for c in rig.cameras],
        "bars": [{"name": b.name, "width": b.width, "height": b.height, "polarizer_axis": "width"}
                 for b in rig.bars],
        "mirror_sphere": {"radius": rig.sphere_radius, "images": writer.mirror_images,
                          "annotations": "mirror/annotations.json"},
        "mesh": "geometry/face.obj",
        "frames": [{"name": "all_on", "lights_on": "all", "images": writer.frame_images["all_on"]}]
        + [{"name": n, "lights_on": list(dict(rig.pairs)[n]), "images": writer.frame_images[n]}
           for n in pair_names],
        "ground_truth": {
            "lights": "gt/lights.json",
            "maps": map_rel,
            "params": params,
            **({"noise_twin": {"seed": twin_seed, "samples": params["render"]["samples"],
                               "images": writer.twin_images}} if noise_twin else {}),
        },
    }


def run_synth(out: Path | str, preset: str = "tiny", seed: int = 0,
              progress: Callable[[str], None] | None = None, keep_raw: bool = False,
              noise_twin: bool = True, skin: str = "facelight", roughness: float = ROUGHNESS,
              subsurface_scale: float = 1.0, render_cameras: list[str] | None = None) -> SynthRecord:
    """Render a synthetic capture into `out` (replaced whole). See the module docstring; without
    `noise_twin` one face render per camera, the all-on photo the sum of the pair photos (skin
    "facelight"; "principled-sss" renders all-on on its own either way, synth.principled).
    `roughness`: Principled's Roughness (GGX alpha = roughness^2), recorded in ground_truth.params.
    `subsurface_scale`: Principled's Subsurface Scale on skin's mean free paths (principled-sss
    only): a subject whose skin scatters further (> 1) or less far. `render_cameras` (the
    determinism check of a committed capture, tests/test_sample.py): render only these cameras,
    so `out` lacks the other cameras' photos and is no complete capture."""

    progress = progress or (lambda s: None)
    p: Preset = get_preset(preset)
    seed = int(seed)
    if seed < 0:
        raise FaceLightError(f"seed must be >= 0 (got {seed})")
    skin, roughness = check_skin(skin), check_roughness(roughness)
    if not (np.isfinite(subsurface_scale) and subsurface_scale > 0):
        raise FaceLightError(f"synth: the subsurface scale must be a positive number (got {subsurface_scale!r})")
    if subsurface_scale != 1.0 and skin != "principled-sss":
        raise FaceLightError("synth: --subsurface-scale needs --skin principled-sss (FaceLight's own skin renders "
                             "no subsurface scattering)")
    out = Path(out)
    render_mod = import_blender_side("blender_render.synth_render", "synth")  # fail early without bpy
    seconds: dict[str, float] = {}
    t_all = time.perf_counter()

    def step(name, t0):
        seconds[name] = round(time.perf_counter() - t0, 3)

    with atomic_dir(out) as tmp:
        t0 = time.perf_counter()
        progress(f"synth {preset}: head mesh {p.head_grid[0]}x{p.head_grid[1]}")
        mesh = head.build_head_mesh(head.HeadGrid(*p.head_grid))
        write_obj(tmp / "geometry" / "face.obj", mesh, header="FaceLight synthetic head (facelight_addon.synth.head)")
        step("mesh", t0)

        t0 = time.perf_counter()
        progress(f"synth {preset}: ground-truth maps {p.map_resolution}^2")
        gt_maps = maps_mod.make_maps(p.map_resolution, seed)
        clipped = 0
        if skin == "principled-sss":  # the ground truth is the specular intensity the level renders
            _, rendered = principled.specular_level(gt_maps.specular, SPECULAR_SCALE)
            clipped = int(np.count_nonzero(rendered != gt_maps.specular))
            gt_maps = replace(gt_maps, specular=rendered)
        map_rel = _write_maps(tmp, gt_maps, half=p.truth_half)
        step("maps", t0)

        t0 = time.perf_counter()
        progress(f"synth {preset}: rig, ground-truth lights and mirror annotations")
        rig = rig_mod.make_rig(p, seed)
        write_json_atomic(tmp / "gt" / "lights.json", rig_mod.lights_json(rig, p.envmap_rays))
        write_json_atomic(tmp / "mirror" / "annotations.json", rig_mod.annotations(rig))
        step("rig", t0)

        raw_dir = tmp / ".raw"
        pair_names = [name for name, _ in rig.pairs]
        twin_seed = seed + TWIN_SEED_OFFSET if noise_twin else None
        render_rig = rig if render_cameras is None else replace(
            rig, cameras=[c for c in rig.cameras if c.name in set(render_cameras)])
        spec = SceneSpec(mesh=mesh, maps=gt_maps, rig=render_rig, roughness=roughness, ior=IOR,
                         specular_scale=SPECULAR_SCALE,
                         settings=RenderSettings(samples=p.samples, mirror_samples=p.mirror_samples, seed=seed,
                                                 max_bounces=p.max_bounces, diffuse_bounces=p.diffuse_bounces,
                                                 glossy_bounces=p.glossy_bounces, twin_seed=twin_seed,
                                                 pair_samples=p.pair_samples),
                         out_dir=raw_dir, pair_names=pair_names, skin=skin,
                         subsurface=principled.skin_subsurface(subsurface_scale) if skin == "principled-sss" else None)
        writer = _PhotoWriter(tmp, pair_names, keep_raw)
        compose = _PrincipledPhotos(rig, roughness, p.bar_points_for_ratio) if skin == "principled-sss" else \
            _ComponentPhotos(rig, roughness, p.bar_points_for_ratio)

        def on_camera(cam, paths):
            """Compose one camera's photos from its raw renders as soon as they exist."""
            t1 = time.perf_counter()
            progress(f"synth {preset}: polarization composition {cam.name}"
                     f"{' (cross-polarized)' if cam.cross_polarized else ''}")
            writer.camera(cam, *compose(cam, paths), paths)
            writer.seconds += time.perf_counter() - t1

        t0 = time.perf_counter()
        raw = render_mod.render_capture(spec, progress, on_camera=on_camera)
        seconds["render_face"] = round(raw.seconds.get("face_renders", 0.0), 3)
        seconds["render_mirror"] = round(raw.seconds.get("mirror_renders", 0.0), 3)
        seconds["compose"] = round(writer.seconds, 3)
        step("render_and_compose", t0)
        if keep_raw:
            shutil.move(str(raw_dir), str(tmp / "raw_renders"))
        else:
            shutil.rmtree(raw_dir, ignore_errors=True)

        params = _params(p, seed, noise_twin, roughness)
        if skin == "principled-sss":
            params = principled.params_update(params, spec.subsurface,
                                              principled.render_seeds(seed, twin_seed, len(pair_names)),
                                              p.pair_samples, SPECULAR_SCALE, clipped, noise_twin)
        doc = _capture_document(rig, writer, map_rel, params, pair_names, noise_twin, twin_seed)
        save_capture(doc, tmp)
    seconds["total"] = round(time.perf_counter() - t_all, 3)

    problems = [f"{q.severity}: {q.json_path}: {q.message}" for q in validate_capture(out)]
    files = [f for f in out.rglob("*") if f.is_file()]
    rec = SynthRecord(
        out=str(out), preset=p.name, seed=seed, cameras=len(rig.cameras), bars=len(rig.bars),
        frames=1 + len(pair_names), triangles=mesh.n_faces, map_resolution=p.map_resolution,
        image_size=(p.width, p.height), sphere_image_radius_px=p.sphere_image_radius_px,
        samples=params["render"]["samples"], files=len(files), bytes=sum(f.stat().st_size for f in files),
        seconds=seconds, validation_problems=problems, skin=skin,
    )
    return rec


def check_skin(skin: str) -> str:
    if skin not in SKINS:
        raise FaceLightError(f"--skin must be one of {', '.join(SKINS)} (got {skin!r})")
    return skin


def check_roughness(roughness) -> float:
    """Principled clamps Roughness to [0, 1]; 0 would make the GGX lobe a delta (no alpha)."""
    r = float(roughness)
    if not (0.0 < r <= 1.0):
        raise FaceLightError(f"--roughness must be in (0, 1] (got {roughness})")
    return r


class _PhotoWriter:
    """Writes each camera's photos (half float) and records their paths for capture.json."""

    def __init__(self, folder: Path, pair_names: list[str], keep_raw: bool):
        self.folder, self.keep_raw = folder, keep_raw
        self.frame_images: dict[str, dict[str, str]] = {"all_on": {}, **{n: {} for n in pair_names}}
        self.twin_images: dict[str, dict[str, str]] = {n: {} for n in pair_names}
        self.mirror_images: dict[str, str] = {}
        self.seconds = 0.0

    def camera(self, cam, frames: dict, twin: dict, mirror, raw_paths: dict) -> None:
        for name, img in twin.items():
            rel = f"{TWIN_DIR}/{name}/{cam.name}.exr"
            write_exr(self.folder / rel, np.maximum(img, 0.0), half=True)
            self.twin_images[name][cam.name] = rel
        for name, img in frames.items():
            rel = f"frames/{name}/{cam.name}.exr"
            write_exr(self.folder / rel, np.maximum(img, 0.0), half=True)
            self.frame_images[name][cam.name] = rel
        rel = f"mirror/{cam.name}.exr"
        write_exr(self.folder / rel, np.maximum(mirror, 0.0), half=True)
        self.mirror_images[cam.name] = rel
        if not self.keep_raw:
            for path in _raw_files(raw_paths):
                Path(path).unlink(missing_ok=True)


def _raw_files(paths: dict):
    for v in paths.values():
        if isinstance(v, dict):
            yield from v.values()
        else:
            yield v


class _ComponentPhotos:
    """The facelight route: photos composed from the diffuse and specular light-group renders
    (compose.compose_camera); (frames, twin frames, mirror photo) of one camera."""

    def __init__(self, rig, roughness: float, points_per_bar: int):
        self.rig, self.roughness, self.points = rig, roughness, points_per_bar
        self.pair_names = [name for name, _ in rig.pairs]
        self.pair_bars = {name: rig.bars_of_pair(name) for name in self.pair_names}

    def __call__(self, cam, paths):
        frames, mirror = _compose_one(cam, paths, self.pair_names, self.pair_bars, self.points, self.roughness)
        twin = {}
        if "diffuse_twin" in paths:
            second, _ = _compose_one(cam, {"diffuse": paths["diffuse_twin"], "specular": paths["specular_twin"]},
                                     self.pair_names, self.pair_bars, self.points, self.roughness)
            frames["all_on"] = second.pop("all_on")
            twin = second
        return frames, twin, mirror


class _PrincipledPhotos(_ComponentPhotos):
    """The principled-sss route: each frame's photo from its own render (synth.principled)."""

    def __call__(self, cam, paths):
        def photo(path, bars):
            return photo_of_render(cam, path, bars, self.roughness, IOR, self.points, read_layers)

        frames = {n: photo(path, self.pair_bars[n]) for n, path in paths["pairs"].items()}
        frames["all_on"] = photo(paths["all_on"], self.rig.bars)
        twin = {n: photo(path, self.pair_bars[n]) for n, path in paths["twin"].items()}
        combined = "ViewLayer.Combined"
        return frames, twin, read_layers(paths["mirror"], [combined])[combined]


def _compose_one(cam, paths, pair_names, pair_bars, points_per_bar, roughness=ROUGHNESS):
    combined = "ViewLayer.Combined"
    layers = [f"{combined}_{n}" for n in pair_names]
    d = read_layers(paths["diffuse"], layers)
    s = read_layers(paths["specular"], layers)
    geo = read_layers(paths["specular"], ["ViewLayer.Position", "ViewLayer.Normal"], ("X", "Y", "Z"))
    alpha = read_layers(paths["specular"], [combined], ("A",))[combined][..., 0]
    diffuse = {n: d[f"{combined}_{n}"] for n in pair_names}
    specular = {n: s[f"{combined}_{n}"] for n in pair_names}
    frames = compose.compose_camera(cam, diffuse, specular, geo["ViewLayer.Position"], geo["ViewLayer.Normal"],
                                    alpha, pair_bars, roughness, IOR, SPECULAR_SCALE, points_per_bar)
    mirror = None if paths.get("mirror") is None else read_layers(paths["mirror"], [combined])[combined]
    return frames, mirror


def _params(p: Preset, seed: int, noise_twin: bool = True, roughness: float = ROUGHNESS) -> dict:
    return {
        "preset": p.name,
        "seed": seed,
        "roughness": roughness,
        "ggx_alpha": roughness ** 2,
        "ior": IOR,
        "specular_model": "rho_s * D_GGX * G2_smith_height_correlated * F_dielectric(ior, h.l) / (4 cos_i cos_o)",
        "diffuse_model": "albedo / pi (Lambert), times (1 - s0) of the polarized Fresnel gain",
        "principled": {"Base Color": "diffuse", "Roughness": roughness, "IOR": IOR,
                       "Specular IOR Level": "0.5 * specular (approx.; rendered exactly by a closure weight)",
                       "Specular Tint": [1.0, 1.0, 1.0], "Diffuse Roughness": 0.0, "Subsurface Weight": 0.0,
                       "distribution": "GGX"},
        "specular_scale": SPECULAR_SCALE,
        "light_polarization": "linear along each bar's width axis, Stokes (1, 1, 0, 0)",
        "cross_polarizer_deg": 90.0,
        "diffuse_through_analyzer": 0.5,
        "mirror_photos": "unpolarized (analyzers removed for the light-probe shot), all bars on",
        "all_on_photos": (f"their own face renders (Cycles seed {seed + TWIN_SEED_OFFSET}), whose pair frames are "
                          "the noise twin" if noise_twin else "the sum of the pair photos (one face render)"),
        "all_on_seed": seed + TWIN_SEED_OFFSET if noise_twin else seed,  # the Cycles seed of the all-on photos
        "distortion": "zero (ideal pinhole renders)",
        "render": {"engine": "CYCLES", "samples": p.samples, "mirror_samples": p.mirror_samples,
                   "max_bounces": p.max_bounces, "diffuse_bounces": p.diffuse_bounces,
                   "glossy_bounces": p.glossy_bounces, "pixel_filter": "box 1 px", "denoise": False,
                   "adaptive_sampling": False, "photo_encoding": "half float EXR"},
        "bar_points_for_ratio": p.bar_points_for_ratio,
        "preset_config": p.to_dict(),
    }
