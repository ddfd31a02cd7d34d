"""Indirect radiance from the current maps (Xu et al. 2022, section 6, steps 2 and 3).

A hit texel u_i sends towards u_0 its outgoing radiance under the current maps:

    L_i(f) = (rho_d(u_i) + a_s rho_s(u_i)) E_i(f)  [+ rho_d(u_i) e_i(f), the second bounce]

- E_i(f) (per frame and colour) is the diffuse radiance per unit albedo the fit's own terms give
  u_i (its direct irradiance through the lights, shadows, the transmission 1 - s0 and the
  subsurface ratio, over pi), averaged over the views that see it and divided by each view's
  share c_view: what an unfiltered camera would see. `SourceRadiance.record` takes it from a
  solved tile's terms.
- Its specular towards u_0 is taken as the lobe's mean over directions: a_s = the cosine-weighted
  hemispherical average of the specular lobe's directional albedo with unpolarized Fresnel
  (`specular_albedo`, 0.03-0.06 for skin): the light u_i reflects specularly, spread over its
  hemisphere. A neighbour sees the bars' highlights on u_i only from a few directions, and
  evaluating the lobe per hit and light would cost |hits| x |lights| per refresh for a share of
  the indirect light below a tenth of it.
- e_i(f): u_i's own indirect irradiance (when it shoots rays too), from the previous refresh.

At u_0, with N cosine-weighted directions about the sampling normal n_g and the shading normal n
(the estimator of the irradiance integral, pdf cos_g / pi):

    diffuse:  k_d(o, f) = c_view kappa (1/N) sum_i t_i (n.l_i / n_g.l_i) L_i(f),   t_i = 1 - F(h.l_i), h = unit(l_i + n)
    specular: k_s(o, f) = rho(v_o) L~(r_o, f),  L~(r) = (sum_i w_i L_i + w_0 Lbar) / (sum_i w_i + w_0),  w_i = max(l_i.r, 0)^4
                                                                                      (x 1/2 cross-polarized)

the radiance the observation o gets per unit rho_d (added to the diffuse terms M along n) and
per unit rho_s (added to the specular S0). The specular is the lobe's directional albedo rho(v)
(`directional_albedo`, unpolarized Fresnel) times the incident radiance about the mirror
direction r_o of the view, a kernel mean of the samples near r_o (about 35 degrees wide) shrunk
towards their plain mean Lbar (weight w_0 = 1/2 sample): a GGX lobe of alpha 0.2 sampled
by 16 cosine-weighted rays puts all its weight on one or two of them, and that noise (rho_s
at concave texels 0.72 against a true 1.13 on the principled-sss capture, 0.66 against 1.13 on
the sample) is gone, while the light from the side of the concavity the lobe faces is kept. Indirect light is depolarized (the paper leaves its
polarization out): unpolarized Fresnel, and a cross-polarized view passes half of it.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from ...base.vectors import unit
from ...optics.polarization import fresnel_unpolarized
from ..solver import diffuse_shading
from .samples import MIN_COS, IndirectSamples

#: the largest shading-to-sampling cosine ratio a sample gets (grazing samples of a tilted normal)
MAX_COS_RATIO = 4.0
#: the kernel about the mirror direction that estimates the incident radiance the specular lobe
#: reflects: weights max(l.r, 0)^4 (half weight at 35 degrees), shrunk towards the samples' mean
#: with the weight of half a sample
KERNEL_POWER = 4
KERNEL_PRIOR = 0.5


def directional_albedo(lobe, ior: float, nodes: int = 24, azimuths: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """(cos_o (n,), rho(cos_o) (n,)): the lobe's directional albedo with unpolarized Fresnel,
    rho(v) = int F(h.l) P(h, l, v) dw_l (P holds cos_i), by Gauss-Legendre quadrature in cos_i and
    the midpoint rule in the azimuth, at Gauss-Legendre nodes of cos_o in (0, 1)."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    mu, wmu = 0.5 * (x + 1.0), 0.5 * w
    phi = (np.arange(azimuths) + 0.5) * 2.0 * np.pi / azimuths
    ci, co, ph = np.meshgrid(mu, mu, phi, indexing="ij")
    si, so = np.sqrt(1 - ci ** 2), np.sqrt(1 - co ** 2)
    l = np.stack([si, np.zeros_like(si), ci], -1)
    v = np.stack([so * np.cos(ph), so * np.sin(ph), co], -1)
    h = unit((l + v).reshape(-1, 3)).reshape(l.shape)
    P = lobe.projected(h[..., 2], ci, co)[0]
    F = fresnel_unpolarized(np.clip(np.einsum("...k,...k->...", h, l), 0.0, 1.0), ior)
    rho = np.einsum("i,io->o", wmu, (F * P).sum(axis=2) * (2.0 * np.pi / azimuths))  # d(cos_i) d(azimuth)
    return mu, rho


def specular_albedo(lobe, ior: float) -> float:
    """a_s = 2 int rho(cos) cos d(cos): the cosine-weighted mean over directions of the lobe's
    directional albedo (reciprocity: the same over incidence or view)."""
    mu, rho = directional_albedo(lobe, ior)
    _, w = np.polynomial.legendre.leggauss(len(mu))
    return float(2.0 * np.sum(0.5 * w * rho * mu))


class SourceRadiance:
    """E_i (S, F, 3) float32 of the samples' source texels (module docstring), filled tile by tile;
    `known` (S,) where some tile recorded it (a source no camera sees stays 0: it carries nothing)."""

    def __init__(self, samples: IndirectSamples, n_texels: int, n_frames: int):
        self.samples = samples
        self.lookup = np.full(n_texels, -1, np.int64)
        self.lookup[samples.sources] = np.arange(len(samples.sources))
        self.irr = np.zeros((len(samples.sources), n_frames, 3), np.float32)
        self.known = np.zeros(len(samples.sources), bool)

    def record(self, texels, terms, normal, c_view):
        """From a solved tile (global `texels`, its terms and fitted normals (T, 3)): E_i of its
        texels that are sources."""
        loc = self.lookup[np.asarray(texels, np.int64)]
        if not np.any(loc >= 0):
            return
        keep = np.flatnonzero(loc[terms.obs_texel] >= 0)
        if keep.size == 0:
            return
        ot = terms.obs_texel[keep]
        D = diffuse_shading(terms.M[keep], np.asarray(normal)[ot])
        D /= np.asarray(c_view, np.float32)[terms.obs_view[keep]][:, None, None]
        T, F = len(loc), D.shape[1]
        by_texel = sparse.csr_matrix((np.ones(len(keep)), (ot, np.arange(len(keep)))), shape=(T, len(keep)))
        acc = np.asarray(by_texel @ D.reshape(len(keep), F * 3).astype(np.float64)).reshape(T, F, 3)
        cnt = np.asarray(by_texel.sum(axis=1)).ravel()
        have = (loc >= 0) & (cnt > 0)
        self.irr[loc[have]] = (acc[have] / cnt[have, None, None]).astype(np.float32)
        self.known[loc[have]] = True

    def outgoing(self, albedo, rho_s, a_s: float, second=None) -> np.ndarray:
        """L_i (S, F, 3) float32 under the maps albedo (N, 3), rho_s (N,) (global texels);
        `second` (S, F, 3) or None: each source's own indirect irradiance (second bounce)."""
        src = self.samples.sources
        refl = (np.asarray(albedo, np.float64)[src] + a_s * np.asarray(rho_s, np.float64)[src, None])
        L = self.irr * refl[:, None, :].astype(np.float32)
        if second is not None:
            L += second * np.asarray(albedo, np.float64)[src][:, None, :].astype(np.float32)
        return L


def incoming(samples: IndirectSamples, rows, L) -> np.ndarray:
    """(len(rows), N, F, 3) float32: the radiance each sample of the samples' texels `rows`
    receives, the bilinear sum of its hit's sources' L (S, F, 3)."""
    c = samples.corner[rows]
    w = samples.weight[rows]
    out = np.zeros(c.shape[:2] + L.shape[1:], np.float32)
    if len(L) == 0:  # no ray hit the mesh
        return out
    for k in range(4):
        out += w[..., k, None, None] * L[np.maximum(c[..., k], 0)]
    return out


def indirect_terms(samples: IndirectSamples, rows, normal, sampling_normal, terms, views_cross, c_view, lobe,
                   ior: float, L, kappa=None, chunk: int = 2048):
    """For a tile whose texels are samples' texels `rows` (T,), in the tile's order: the indirect
    diffuse k_d (O, F, 3) and specular k_s (O, F, 3) of its observations (module docstring) and
    each texel's indirect irradiance over pi e (T, F, 3) (view-independent, for a second bounce).
    `normal` (T, 3) the shading normals, `sampling_normal` (T, 3) the normals the rays were drawn
    about, `views_cross` (V,) bool cross-polarized, `c_view` (V,), `kappa` (T, F, 3) or None (SSS)."""
    rows = np.asarray(rows, np.int64)
    T, N = len(rows), samples.n_rays
    O, F = terms.n_obs, L.shape[1]
    k_d = np.zeros((O, F, 3), np.float32)
    k_s = np.zeros((O, F, 3), np.float32)
    e = np.zeros((T, F, 3), np.float32)
    n_all = unit(np.asarray(normal, np.float64))
    ng_all = unit(np.asarray(sampling_normal, np.float64))
    c_view = np.asarray(c_view, np.float32)
    half = np.where(np.asarray(views_cross, bool), 0.5, 1.0)
    rho_mu, rho_val = directional_albedo(lobe, ior)
    rho_mu, rho_val = np.r_[0.0, rho_mu, 1.0], np.r_[rho_val[0], rho_val, rho_val[-1]]
    for s in range(0, T, chunk):
        sl = slice(s, min(s + chunk, T))
        Lin = incoming(samples, rows[sl], L)  # (t, N, F, 3)
        l = samples.dirs[rows[sl]].astype(np.float64)  # (t, N, 3)
        n, ng = n_all[sl], ng_all[sl]
        cos_g = np.maximum(np.einsum("tnk,tk->tn", l, ng), MIN_COS)
        cos_n = np.einsum("tnk,tk->tn", l, n)
        ratio = np.minimum(np.maximum(cos_n, 0.0) / cos_g, MAX_COS_RATIO)
        t_i = 1.0 - fresnel_unpolarized(np.sqrt(np.clip(0.5 * (1.0 + cos_n), 0.0, 1.0)), ior)
        wd = (t_i * ratio / N).astype(np.float32)
        e[sl] = np.einsum("tn,tnx->tx", wd, Lin.reshape(len(wd), N, -1)).reshape(-1, F, 3)
        o0, o1 = terms.texel_start[sl.start], terms.texel_start[sl.stop]
        if o1 <= o0:
            continue
        ot = terms.obs_texel[o0:o1] - sl.start  # local to the chunk
        ov = terms.obs_view[o0:o1]
        kd = e[sl][ot] * c_view[ov][:, None, None]
        if kappa is not None:
            kd *= kappa[sl][ot]
        k_d[o0:o1] = kd
        v = np.asarray(terms.to_view[o0:o1], np.float64)  # (o, 3)
        no = n[ot]
        co = np.einsum("ok,ok->o", v, no)
        r = 2.0 * np.maximum(co, 0.0)[:, None] * no - v  # the view's mirror direction
        wk = np.maximum(np.einsum("onk,ok->on", l[ot], r), 0.0) ** KERNEL_POWER
        wk = wk / (wk.sum(axis=1, keepdims=True) + KERNEL_PRIOR) + KERNEL_PRIOR / N / (wk.sum(axis=1, keepdims=True)
                                                                                  + KERNEL_PRIOR)
        gain = np.interp(np.clip(co, 0.0, 1.0), rho_mu, rho_val) * half[ov]
        ws = (wk * gain[:, None]).astype(np.float32)
        k_s[o0:o1] = np.einsum("on,onx->ox", ws, Lin[ot].reshape(len(ot), N, -1)).reshape(-1, F, 3)
    return k_d, k_s, e
