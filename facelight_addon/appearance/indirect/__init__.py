"""Texture-space indirect illumination (the `full` model; Xu et al. 2022, section 6): fixed
cosine-weighted samples from the texels of the face's concavities (`samples`) and the radiance
they carry from the current maps (`radiance`)."""

from .radiance import SourceRadiance, incoming, indirect_terms, specular_albedo
from .samples import IndirectSamples, cast_samples, hemisphere_samples, hit_corners, openness, world_directions

__all__ = ["SourceRadiance", "incoming", "indirect_terms", "specular_albedo", "IndirectSamples", "cast_samples",
           "hemisphere_samples", "hit_corners", "openness", "world_directions"]
