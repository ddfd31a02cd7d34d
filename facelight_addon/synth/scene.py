"""What the Cycles side needs to render a synthetic capture (plain data; no bpy here)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..geometry.mesh import Mesh
from .maps import GroundTruthMaps
from .rig import Rig


@dataclass
class RenderSettings:
    samples: int
    mirror_samples: int
    seed: int
    max_bounces: int = 4
    diffuse_bounces: int = 3
    glossy_bounces: int = 2
    threads: int = 0  # 0: Cycles picks (all cores)
    quiet: bool = True  # keep Cycles's per-render log lines off stdout
    twin_seed: int | None = None  # render the face again with this seed (all-on photo, noise twin)
    pair_samples: int = 0  # principled-sss route: samples per pixel of each per-pair render


@dataclass(frozen=True)
class Subsurface:
    """Principled's random-walk subsurface scattering for the principled-sss route.

    `radius_m` is Cycles's Subsurface Radius (per RGB channel, metres) with Subsurface Scale
    `scale`: the mean free path of the medium; Cycles derives the scattering and absorption
    coefficients from it and from the Base Color (the surface's multiple-scattering albedo).
    """

    method: str  # Principled's subsurface_method (a random-walk variant)
    weight: float  # Subsurface Weight
    radius_m: tuple[float, float, float]
    scale: float
    ior: float  # Subsurface IOR (used by RANDOM_WALK_SKIN at the entry and exit boundary)
    anisotropy: float


@dataclass
class SceneSpec:
    """The head (mesh + maps + one global roughness and IOR), the rig, and render settings.

    Reflectance -> Principled BSDF (docs/synthetic-captures.md): Base Color = diffuse albedo,
    Roughness = `roughness` (GGX alpha = roughness^2, distribution 'GGX'), IOR = `ior`,
    Diffuse Roughness 0 (Lambert), Subsurface Weight 0, Specular Tint white. Two renders per view:
    diffuse (Specular IOR Level 0) and specular (black Base Color, Specular IOR Level 0.5, the
    closure weighted by specular / `specular_scale` through a Mix Shader).
    skin "principled-sss" instead renders one Principled material per view and pair (Cycles's own
    layering and Fresnel, `subsurface` on; Specular IOR Level = specular / `specular_scale`).
    """

    mesh: Mesh
    maps: GroundTruthMaps
    rig: Rig
    roughness: float
    ior: float
    specular_scale: float  # the specular render holds rho_s / specular_scale
    settings: RenderSettings
    out_dir: Path
    pair_names: list[str] = field(default_factory=list)
    skin: str = "facelight"  # "facelight" (component renders, composed) or "principled-sss"
    subsurface: Subsurface | None = None  # principled-sss only


@dataclass
class RawRenders:
    """Multilayer EXRs written by Cycles, per camera name: passes 'ViewLayer.Combined',
    'ViewLayer.Combined_<pair>' (one light group per pair), and in the specular render also
    'ViewLayer.Normal' and 'ViewLayer.Position'. The principled-sss route leaves these empty and
    hands each camera's renders to on_camera (synth_render.render_capture)."""

    diffuse: dict[str, Path]
    specular: dict[str, Path]
    mirror: dict[str, Path]
    seconds: dict[str, float]
