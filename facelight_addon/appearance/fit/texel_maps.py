"""Maps between levels and texels: neighbourhoods, coarse-to-fine transfer, hole filling, the SSS ratio
and the coarser level's surely-lit (texel, light) pairs."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ...optics.sss import SKIN, TextureSSS
from .. import texels as ts


def tile_neighbours(geom, texels):
    """(n, 4) local indices of each texel's 4-neighbours inside `texels` (-1: none)."""
    nb = geom.neighbours4(texels)
    local = np.full(geom.n_texels, -1, np.int64)
    local[texels] = np.arange(len(texels))
    return np.where(nb >= 0, local[np.maximum(nb, 0)], -1)


def tile_boundary(geom, texels, have):
    """(i local (m,), j global (m,)): 4-neighbour pairs from the tile's texels to texels outside
    it that already have a solution (`have` (N,) bool)."""
    nb = geom.neighbours4(texels)
    inside = np.zeros(geom.n_texels, bool)
    inside[texels] = True
    ii, jj = [], []
    for k in range(4):
        ok = np.flatnonzero(nb[:, k] >= 0)
        j = nb[ok, k]
        keep = ~inside[j] & have[j]
        ii.append(ok[keep])
        jj.append(j[keep])
    return np.concatenate(ii), np.concatenate(jj)


def neighbour_values_mean(x, neighbours):
    """Mean of the neighbours' values (T, C) (the texel's own where it has none)."""
    ok = neighbours >= 0
    acc = np.where(ok[..., None], x[np.maximum(neighbours, 0)], 0.0).sum(axis=1)
    k = ok.sum(axis=1)[:, None]
    return np.where(k > 0, acc / np.maximum(k, 1), x)


def sample_coarser_map(geom_prev, values, geom, dilate=True):
    """Values (n_prev, C) of a coarser level, bilinearly at the texels of `geom`."""
    img = geom_prev.to_image(values, dilate=dilate)
    img = img[..., None] if img.ndim == 2 else img
    Rp = geom_prev.resolution
    uv = geom.uv()
    pix = np.stack([uv[:, 0] * Rp - 0.5, (1.0 - uv[:, 1]) * Rp - 0.5], axis=1)
    out, _ = ts.bilinear(img.astype(np.float64), pix)
    return out


def fill_nearest(geom, values, have):
    """Values at texels without a solution (`have` False) from the nearest texel with one."""

    if have.all() or not have.any():
        return values
    R = geom.resolution
    holes = np.ones((R, R), bool)
    holes[geom.rows[have], geom.cols[have]] = False
    _, (ir, ic) = ndimage.distance_transform_edt(holes, return_indices=True)
    src = geom.texel_at[ir[geom.rows, geom.cols].astype(np.int64) * R + ic[geom.rows, geom.cols]]
    out = values.copy()
    miss = ~have
    out[miss] = values[src[miss]]
    return out


def unshadowed_irradiance(geom, ls, normal0, observed, n_frames, chunk=1 << 20):
    """(N, F, 3) each frame's diffuse irradiance at the observed texels from their starting
    normals, shadows left out (0 elsewhere): what `sss_ratio` scatters."""
    E = np.zeros((geom.n_texels, n_frames, 3))
    memberf = ls.member.astype(np.float64)
    step = max(1, chunk // max(ls.n_lights, 1))
    for s in range(0, observed.size, step):
        ti = observed[s:s + step]
        l, Ej = ls.lights.incident(geom.position[ti])
        c = np.maximum(np.einsum("tjk,tk->tj", l, normal0[ti]), 0.0)
        E[ti] = np.matmul(memberf, np.asarray(Ej) * c[..., None])
    return E


def sss_ratio(geom, E, profile=SKIN):
    """kappa (N, F, 3): the ratio of each frame's scattered to unscattered diffuse irradiance E
    (`unshadowed_irradiance`) at the texels (sss.TextureSSS with `profile`). The fit multiplies
    its diffuse terms by it: rho_d * S(E) / E * E = rho_d * S(E), the post-scatter albedo model
    of docs/model.md, as a fixed point refreshed at each level."""
    op = TextureSSS(geom.to_image(geom.stretch.astype(np.float64), fill=1.0), geom.mask_image(), profile=profile)
    kappa = np.ones_like(E)
    for f in range(E.shape[1]):
        blurred = geom.from_image(op.apply(geom.to_image(E[:, f])))
        ref = np.maximum(E[:, f], 1e-6 * max(float(E[:, f].max()), 1e-300))
        kappa[:, f] = np.clip(np.where(E[:, f] > 0, blurred / ref, 1.0), 0.25, 4.0)
    return kappa


class SurelyLit:
    """Per texel of a level (packed bits, J per texel): the lights whose every shadow ray reached
    them (lit == samples). The next level casts a ray only for the (texel, light) pairs whose
    neighbourhood of 4 x 4 coarser texels about it (the bilinear footprint and one ring) is not
    surely lit everywhere, or has a texel without shadows (not observed, off the map): a shadow's
    or a horizon's edge moves by less than a coarser texel between levels, and a pair taken as
    lit gets lit = samples, as its ray would find. (A shadow narrower than a coarser texel between
    its samples is the one thing it could miss; the plan check measures the maps' change.)"""

    def __init__(self, geom, n_lights: int):
        self.R = geom.resolution
        self.J = int(n_lights)
        self.lut = geom.texel_at
        self.bits = np.zeros((geom.n_texels, (self.J + 7) // 8), np.uint8)
        self.known = np.zeros(geom.n_texels, bool)

    def record(self, texels, surely_lit):
        """`surely_lit` (J, n) bool of the level's `texels`."""
        self.bits[texels] = np.packbits(np.asarray(surely_lit, bool).T, axis=1)
        self.known[texels] = True

    def trace(self, geom, texels):
        """(J, n) bool: the pairs of the finer level's `texels` that need a shadow ray."""
        scale = self.R / geom.resolution  # texel centre (col + 0.5) / R_fine in coarser pixels
        x0 = np.floor((geom.cols[texels] + 0.5) * scale - 0.5).astype(np.int64)
        y0 = np.floor((geom.rows[texels] + 0.5) * scale - 0.5).astype(np.int64)
        sure = np.full((len(texels), self.bits.shape[1]), 255, np.uint8)
        unknown = np.zeros(len(texels), bool)
        for dy in (-1, 0, 1, 2):
            for dx in (-1, 0, 1, 2):
                r, c = y0 + dy, x0 + dx
                inside = (r >= 0) & (r < self.R) & (c >= 0) & (c < self.R)
                k = np.where(inside, self.lut[np.clip(r, 0, self.R - 1) * self.R + np.clip(c, 0, self.R - 1)], -1)
                ok = k >= 0
                ok[ok] = self.known[k[ok]]
                unknown |= ~ok
                sure &= np.where(ok[:, None], self.bits[np.maximum(k, 0)], np.uint8(0))
        lit = np.unpackbits(sure, axis=1, count=self.J).astype(bool)
        lit[unknown] = False
        return ~lit.T
