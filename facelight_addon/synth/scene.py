"""What the Cycles side needs to render a synthetic capture (plain data; no bpy here)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..mesh import Mesh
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


@dataclass
class SceneSpec:
    """The head (mesh + maps + one global roughness and IOR), the rig, and render settings.

    Reflectance -> Principled BSDF (docs/synthetic-captures.md): Base Color = diffuse albedo,
    Roughness = `roughness` (GGX alpha = roughness^2, distribution 'GGX'), IOR = `ior`,
    Diffuse Roughness 0 (Lambert), Subsurface Weight 0, Specular Tint white. Two renders per view:
    diffuse (Specular IOR Level 0) and specular (black Base Color, Specular IOR Level 0.5, the
    closure weighted by specular / `specular_scale` through a Mix Shader).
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


@dataclass
class RawRenders:
    """Multilayer EXRs written by Cycles, per camera name: passes 'ViewLayer.Combined',
    'ViewLayer.Combined_<pair>' (one light group per pair), and in the specular render also
    'ViewLayer.Normal' and 'ViewLayer.Position'."""

    diffuse: dict[str, Path]
    specular: dict[str, Path]
    mirror: dict[str, Path]
    seconds: dict[str, float]
