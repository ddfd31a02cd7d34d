"""Synthetic capture presets: how big, how many views and lights, how many Cycles samples."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ..base.errors import FaceLightError


@dataclass(frozen=True)
class Preset:
    name: str
    width: int  # camera image size in pixels (portrait: the face is taller than wide)
    height: int
    triplets: tuple[int, ...]  # which of the rig's 4 camera triplets
    pairs: tuple[int, ...]  # which of the rig's 16 LED-bar pairs
    map_resolution: int  # ground-truth maps, texels per side
    head_grid: tuple[int, int]  # (n_phi, n_theta) of the head mesh
    sphere_image_radius_px: float  # focal lengths are chosen to image the mirror sphere this big
    samples: int  # Cycles samples per pixel, face renders (diffuse and specular)
    mirror_samples: int  # Cycles samples per pixel, mirror-sphere renders
    envmap_rays: int  # directions traced from the sphere centre for the ground-truth env map
    bar_points_for_ratio: int  # points along each bar for the per-pixel polarization ratios
    max_bounces: int = 4
    diffuse_bounces: int = 3
    glossy_bounces: int = 2
    # principled-sss route: samples per pixel of each per-frame render (all samples on that frame's
    # bars, where a light-group pass of the facelight route gets ~1/16 of a render's). Not in
    # to_dict, which ground_truth.params records for the facelight route as it always was; the
    # principled-sss params add it.
    pair_samples: int = 8
    # the ground-truth maps as half floats (the embedded sample, to keep the repository small:
    # 11 bits of mantissa, a normal to ~0.05 degrees); not in to_dict, as pair_samples
    truth_half: bool = False

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("pair_samples")
        d.pop("truth_half")
        return d


ALL_TRIPLETS = (0, 1, 2, 3)
ALL_PAIRS = tuple(range(16))

PRESETS = {
    # seconds: for tests; one triplet, two pairs (one upper-left, one lower-right), tiny images
    "tiny": Preset("tiny", 120, 160, (0,), (3, 12), 256, (96, 56), 36.0, 8, 8, 40_000, 4),
    # the embedded default: the full rig at modest resolution; sphere imaged at >= 150 px radius.
    # 64 spp for the face too: the light-group route gives each pair ~1/16 of the samples, and
    # at 16 spp the pair photos were 21-35 % noise per pixel, far above a real camera's;
    # the mirror photos at 64 spp: the outline stage of the light fit reads every edge pixel's coverage
    "sample": Preset("sample", 384, 512, ALL_TRIPLETS, ALL_PAIRS, 1024, (220, 130), 155.0, 64, 64, 200_000, 4),
    # the principled-sss benchmark capture: the full rig at half the sample's image size (sphere at
    # 78 px), rendered in ~15 min on 2 cores with one render per view and frame
    "bench": Preset("bench", 192, 256, ALL_TRIPLETS, ALL_PAIRS, 1024, (220, 130), 78.0, 64, 64, 200_000, 4,
                    pair_samples=8),
    # the embedded sample (sample_scenes/studio_small, committed): the bench's image size, all 12
    # cameras (4 cross-polarized), 8 of the 16 pairs (every azimuth, the elevations alternating:
    # 16 bars), ground truth at 512^2 in half floats; rendered with --skin principled-sss
    "small": Preset("small", 192, 256, ALL_TRIPLETS, (0, 9, 2, 11, 4, 13, 6, 15), 512, (160, 96), 78.0, 64, 64,
                    200_000, 4, pair_samples=8, truth_half=True),
    # full resolution (not rendered in tests)
    "studio": Preset("studio", 1536, 2048, ALL_TRIPLETS, ALL_PAIRS, 2048, (360, 220), 620.0, 128, 32, 400_000, 8,
                     pair_samples=16),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise FaceLightError(f"unknown synth preset {name!r}; choose one of {', '.join(PRESETS)}") from None
