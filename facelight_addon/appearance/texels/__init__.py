"""Texture space: the mesh rasterized into its UV square, and what each texel sees.

The appearance fit works per texel. This module turns the mesh into texels (`bake`), decides for
every texel and camera whether the texel is seen (`visibility`), for every texel and light point
whether the light reaches it (`light_visibility`), and samples the photos into texels
(`sample_photos`). docs/texture-space.md has the measured costs.

Conventions (stated once):
- A map of resolution R is R x R texels; texel (row i, col j) has its centre at
  u = (j + 0.5) / R, v = 1 - (i + 0.5) / R: row 0 = top = v near 1 (design.md "Maps folder").
  In continuous texel coordinates x = u R - 0.5 (column), y = (1 - v) R - 0.5 (row), texel
  centres sit at integers.
- A texel belongs to the triangle whose UV triangle holds its centre (edges included); on a
  shared edge, and where UVs overlap, the triangle that holds it deepest (largest smallest
  barycentric) wins. `mask` = texels that belong to some triangle. Only those are stored: flat
  arrays, one row per texel, in row-major order of (row, col).
- Gutter: texels outside the mask within `gutter` texels (Euclidean) of it take the values of the
  nearest masked texel when a per-texel quantity is scattered into an image (`to_image`), so
  bilinear lookups and blurs across chart borders read plausible values, not zeros.
- Geometry is float64 (positions, the interpolated normal). Unit directions that only feed dot
  products (face normal, tangent) are float32 (rounding 6e-8, far below any effect); barycentrics
  float32 (1e-7 of a triangle: nanometres).
- Normal: the barycentric interpolation of the mesh's smooth vertex normals (`Mesh.vertex_normals`,
  area-weighted), normalized. Face normal: the triangle's geometric normal (winding order).
- Tangent frame (Blender's Normal Map node, tangent space, the mesh's UV map): tangent T along +u,
  bitangent B = sign * (N x T) along +v, with sign = +1 when (dP/du, dP/dv, N) is right-handed
  (UVs not mirrored), -1 when mirrored. Per triangle, dP/du comes from the UV derivatives; as in
  MikkTSpace, each corner gets the corner-angle-weighted average of the triangles' dP/du, projected
  on the vertex normal's plane, over the corners that share the vertex, its UV and the sign (so
  tangents are continuous across triangles and split at UV seams and mirror lines); a texel's
  tangent is the barycentric interpolation of its triangle's corner tangents, Gram-Schmidt
  orthonormalized against the texel normal. Differences to Blender: Blender's vertex normals are
  corner-angle weighted (ours area-weighted, from mesh.py); MikkTSpace also merges corners by
  equal position rather than vertex index, and Cycles does not re-orthonormalize the interpolated
  tangent per shading point (we do). Both differences are second order on smooth meshes (measured on
  the synthetic head: docs/texture-space.md).
- Stretch: millimetres of surface per texel step along u and along v (|dP/du| / R, |dP/dv| / R),
  constant per triangle.
- Visibility and light arrays are (views or lights) x texels, compact types documented on each
  class. Nothing returned holds NaN: invalid entries are 0 with a flag/mask saying so.
"""

from .bake import (
    DEFAULT_GUTTER,
    MAX_RESOLUTION,
    MIN_RESOLUTION,
    TEXEL_CHUNK,
    TexelGeometry,
    bake,
    check_resolution,
)
from .sampling import Observations, bilinear, bilinear_taps, sample_photos
from .shadows import LightPoints, LightVisibility, light_visibility
from .visibility import FRONT, IN_IMAGE, MAX_VIEW_ANGLE_DEG, UNOCCLUDED, VISIBLE, Visibility, project_texels, visibility

__all__ = ["DEFAULT_GUTTER", "MAX_RESOLUTION", "MIN_RESOLUTION", "TEXEL_CHUNK", "TexelGeometry", "bake",
           "check_resolution", "Observations", "bilinear", "bilinear_taps", "sample_photos", "LightPoints",
           "LightVisibility", "light_visibility", "FRONT", "IN_IMAGE", "MAX_VIEW_ANGLE_DEG", "UNOCCLUDED", "VISIBLE",
           "Visibility", "project_texels", "visibility"]
