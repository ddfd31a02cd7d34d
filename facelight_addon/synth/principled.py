"""The principled-sss route of the synthetic captures: Cycles's own Principled BSDF, not FaceLight's model.

`synth --skin principled-sss` renders the head with one Principled material (docs/synthetic-captures.md
"The principled-sss route"): the diffuse base under the dielectric specular layer, with Cycles's own
Fresnel and energy conservation (the diffuse scaled by the specular layer's directional albedo), and
random-walk subsurface scattering. Nothing of FaceLight's (1 - s0) composition is left in the
unpolarized photos: each is Cycles's Combined pass. Cycles cannot polarize, so a cross-polarized view's
photo is made from the diffuse and glossy passes of the same render:

    photo = 0.5 * DiffCol (DiffDir + DiffInd) + GlossCol (x * GlossDir + 0.5 * GlossInd)

0.5: an ideal linear analyzer on depolarized light (the diffuse passes hold the subsurface light in
bpy 5.0.1: tests/test_cycles_units.py); x: the analyzer's leak of the bars' polarized specular light
relative to Cycles's unpolarized Fresnel, per pixel, from compose.pair_factors (the one FaceLight
factor left in these photos). Glossy Indirect is the specular reflection of light that bounced off
the face first, depolarized by that diffuse bounce: the analyzer passes half of it, as of the
diffuse (the paper treats indirect light as depolarized; glossy-glossy paths of the bars' own
polarized light are the small rest). Before this split every glossy part got x (a few per cent):
the cross-polarized views kept a few per cent instead of half of the specular reflection of the
face's own light, which the unfiltered views (Combined) hold whole.

Every pair frame is a render of its own (only that pair's bars on): light groups give only
Combined passes, and a cross-polarized view needs each pair's diffuse and glossy parts. The all-on
photo is one more render, its own exposure; the noise twin repeats the pair renders with other seeds.
This module is the numpy side (seeds, the specular mapping, the photos from the passes, the
params); blender_render/synth_render.py renders.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.camera import Camera
from ..optics.polarization import analyzer_axis_world, ideal_analyzer_diffuse
from .compose import pair_factors, pixel_geometry
from .scene import Subsurface

SKINS = ("facelight", "principled-sss")

#: Jensen et al. 2001 ("A Practical Model for Subsurface Light Transport", table of measured
#: coefficients, skin1): sigma_s' = (0.74, 0.88, 1.01) / mm, sigma_a = (0.032, 0.17, 0.48) / mm.
JENSEN_SKIN1_SIGMA_S_PER_MM = (0.74, 0.88, 1.01)
JENSEN_SKIN1_SIGMA_A_PER_MM = (0.032, 0.17, 0.48)
MM = 1e-3  # metres per millimetre
#: skin's index of refraction (physics.md: 1.38-1.44), also the subsurface boundary's
SKIN_IOR = 1.4
#: Principled's Specular IOR Level socket range: the level is clipped into it
SPECULAR_LEVEL_RANGE = (0.0, 1.0)
#: the Cycles pass parts of a cross-polarized view's render (multilayer EXR part names)
DIFFUSE_PASSES = ("Diffuse Color", "Diffuse Direct", "Diffuse Indirect")
GLOSSY_PASSES = ("Glossy Color", "Glossy Direct", "Glossy Indirect")


def skin_subsurface(scale: float = 1.0) -> Subsurface:
    """Random-walk SSS with skin's mean free paths: radius = 1 / (sigma_a + sigma_s') of Jensen's
    skin1 per channel, (1.295, 0.952, 0.671) mm, in metres, times Subsurface Scale `scale`. RANDOM_WALK_SKIN
    ("designed for skin shading") takes its boundary IOR from Subsurface IOR (skin's 1.4), not from
    the IOR the Specular IOR Level adjusts per texel; isotropic phase (the coefficients are the
    reduced ones)."""
    radius = tuple(float(MM / (a + s)) for a, s in zip(JENSEN_SKIN1_SIGMA_A_PER_MM, JENSEN_SKIN1_SIGMA_S_PER_MM))
    return Subsurface(method="RANDOM_WALK_SKIN", weight=1.0, radius_m=radius, scale=float(scale), ior=SKIN_IOR,
                      anisotropy=0.0)


def specular_level(specular: np.ndarray, specular_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(Specular IOR Level, the specular intensity it renders) for a rho_s map.

    Cycles multiplies F0 by 2 * level and refits the IOR to that F0, so level = rho_s / 2 gives
    F0 = rho_s * F0(1.4) (the Fresnel curve's shape follows the refitted IOR: rho_s scales F at
    normal incidence exactly, less towards grazing). Levels outside the socket's range are clipped;
    the returned rho_s = 2 * level is what was rendered (gt/specular.exr)."""
    level = np.clip(np.asarray(specular, np.float32) / np.float32(specular_scale), *SPECULAR_LEVEL_RANGE)
    return level.astype(np.float32), (level * np.float32(specular_scale)).astype(np.float32)


def render_seeds(seed: int, twin_seed: int | None, n_pairs: int) -> dict:
    """Cycles seeds of the per-pair renders: pair k seed + k, its twin twin_seed + k, the all-on
    photo the next one after the twins' (each render's noise independent of every other's)."""
    base = seed if twin_seed is None else twin_seed
    return {"pairs": [seed + k for k in range(n_pairs)],
            "twin": [] if twin_seed is None else [twin_seed + k for k in range(n_pairs)],
            "all_on": base + n_pairs}


def cross_polarized_photo(cam: Camera, passes: dict[str, np.ndarray], bars, roughness: float, ior: float,
                          points_per_bar: int) -> np.ndarray:
    """(H, W, 3) photo of a cross-polarized view from one render's passes (module docstring):
    0.5 * diffuse + GlossCol (x GlossDir + 0.5 GlossInd), x the analyzer leak of `bars` at each
    covered pixel."""

    diffuse = _pass_product(passes, DIFFUSE_PASSES)
    glossy = _pass_product(passes, GLOSSY_PASSES)
    glossy_indirect = _pass_product(passes, GLOSSY_PASSES, direct=False)
    alpha = passes["alpha"]
    H, W = alpha.shape
    geom = pixel_geometry(cam, passes["Position"], passes["Normal"], alpha)
    analyzer = analyzer_axis_world(cam.world_to_camera, cam.polarizer_angle_deg)
    leak = pair_factors(geom, bars, roughness, ior, analyzer, points_per_bar).specular_analyzed
    img = ideal_analyzer_diffuse * (diffuse + glossy)  # uncovered pixels: nothing rendered there
    gi = geom.index
    img[gi] = (ideal_analyzer_diffuse * (diffuse[gi] + glossy_indirect[gi])
               + (glossy[gi] - glossy_indirect[gi]) * leak[:, None])
    return img.reshape(H, W, 3)


def _pass_product(passes, names, direct: bool = True) -> np.ndarray:
    """Color x (Direct + Indirect) (`direct` False: Color x Indirect), flattened to (N, 3) float64:
    Cycles stores light passes divided by their colour pass."""
    col, dir_, indirect = (passes[n].reshape(-1, 3).astype(np.float64) for n in names)
    return col * (dir_ + indirect) if direct else col * indirect


def read_render(path: Path, cross: bool, read_layers) -> dict[str, np.ndarray]:
    """The parts of one principled-sss render a photo needs (`read_layers`: synth's multi-part reader)."""
    combined = "ViewLayer.Combined"
    if not cross:
        return {"Combined": read_layers(path, [combined])[combined]}
    names = [f"ViewLayer.{n}" for n in DIFFUSE_PASSES + GLOSSY_PASSES]
    out = {k.split(".", 1)[1]: v for k, v in read_layers(path, names).items()}
    geo = read_layers(path, ["ViewLayer.Position", "ViewLayer.Normal"], ("X", "Y", "Z"))
    out["Position"], out["Normal"] = geo["ViewLayer.Position"], geo["ViewLayer.Normal"]
    out["alpha"] = read_layers(path, [combined], ("A",))[combined][..., 0]
    return out


def photo_of_render(cam: Camera, path: Path, bars, roughness: float, ior: float, points_per_bar: int,
                    read_layers) -> np.ndarray:
    """A view's photo from its render: Cycles's Combined, or the cross-polarized composition."""
    cross = cam.polarizer_angle_deg is not None
    passes = read_render(path, cross, read_layers)
    if not cross:
        return passes["Combined"].astype(np.float64)
    return cross_polarized_photo(cam, passes, bars, roughness, ior, points_per_bar)


def params_update(params: dict, subsurface: Subsurface, seeds: dict, pair_samples: int, specular_scale: float,
                  clipped_texels: int, noise_twin: bool) -> dict:
    """ground_truth.params of the principled-sss route: the default route's, with the reflectance
    model, the Principled mapping, the subsurface scattering and the render plan replaced."""
    out = dict(params)
    lo, hi = SPECULAR_LEVEL_RANGE
    out.update({
        "skin": "principled-sss",
        "specular_model": ("Cycles Principled BSDF dielectric layer: GGX (alpha = roughness^2), exact dielectric "
                           "Fresnel of the IOR refitted to F0 = 2 * Specular IOR Level * F0(ior), unpolarized"),
        "diffuse_model": ("Cycles Principled BSDF base under the specular layer (scaled by 1 - the layer's "
                          "directional albedo), random-walk subsurface scattering (Subsurface Weight "
                          f"{subsurface.weight})"),
        "principled": {"Base Color": "diffuse", "Roughness": params["roughness"], "IOR": params["ior"],
                       "Specular IOR Level": (f"specular / {specular_scale:g}, clipped to [{lo:g}, {hi:g}] "
                                              f"({clipped_texels} texels clipped; gt/specular.exr = "
                                              f"{specular_scale:g} x the level rendered)"),
                       "Specular Tint": [1.0, 1.0, 1.0], "Diffuse Roughness": 0.0,
                       "Subsurface Weight": subsurface.weight, "subsurface_method": subsurface.method,
                       "Subsurface Radius": list(subsurface.radius_m), "Subsurface Scale": subsurface.scale,
                       "Subsurface IOR": subsurface.ior, "Subsurface Anisotropy": subsurface.anisotropy,
                       "distribution": "GGX"},
        "subsurface": {"method": subsurface.method, "weight": subsurface.weight,
                       "radius_m": list(subsurface.radius_m), "scale": subsurface.scale, "ior": subsurface.ior,
                       "anisotropy": subsurface.anisotropy,
                       "radius_source": ("mean free path 1 / (sigma_a + sigma_s') of Jensen et al. 2001, skin1: "
                                         f"sigma_a {list(JENSEN_SKIN1_SIGMA_A_PER_MM)} / mm, sigma_s' "
                                         f"{list(JENSEN_SKIN1_SIGMA_S_PER_MM)} / mm")},
        "specular_level_mapping": {"level": f"specular / {specular_scale:g}", "clip": [lo, hi],
                                   "rendered_specular": f"{specular_scale:g} * level (gt/specular.exr)"},
        "unpolarized_photos": "Cycles Combined pass of the view's render",
        "cross_polarized_photos": (f"{ideal_analyzer_diffuse} * Diffuse Color * (Diffuse Direct + Diffuse Indirect) "
                                   "+ x * Glossy Color * (Glossy Direct + Glossy Indirect), x = the analyzer leak "
                                   "relative to unpolarized Fresnel (compose.pair_factors, ior and roughness above)"),
        "all_on_photos": f"their own render, all bars on (Cycles seed {seeds['all_on']})",
        "all_on_seed": seeds["all_on"],
    })
    out.pop("specular_scale", None)
    out["preset_config"] = dict(params["preset_config"], pair_samples=pair_samples)
    out["render"] = dict(params["render"], route="one render per view and frame (only that frame's bars on)",
                         samples=pair_samples, pair_seeds=seeds["pairs"], twin_seeds=seeds["twin"],
                         all_on_seed=seeds["all_on"], persistent_data=True)
    if not noise_twin:
        out["render"]["twin_seeds"] = []
    return out
