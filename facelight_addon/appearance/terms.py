"""The lighting terms of the appearance fit, computed once per tile and resolution level.

The fit evaluates, for every observation o = (texel, view) and frame f, the radiance

    L_{o,f} = rho_d * max(M_{o,f} n, 0)  +  rho_s * (S0_{o,f} + SG_{o,f} . (a, b))

many times while it moves n = normalize(n_e + a t1 + b t2), rho_d and rho_s:

- Diffuse: M_{o,f} (3 colours x 3) = c_view / pi sum_{j in f, lit} t_j E_j l_j^T, exact for the set
  of lights above the texel's horizon at the level's starting normal (refreshed each level; a
  light crossing the horizon contributes ~cos_i ~ 0 there).
- Specular: the exact sum over every lit light of E_j g_j P(h_j.n, l_j.n, v.n) and its gradient at
  the expansion normal n_e (`expand_specular`), linear about it; the fit re-expands between
  outer iterations and at every level, so the fixed point is the exact model.
- t_j and g_j (Fresnel: the Mueller chain for `mueller`) per light group (bar) and view on a
  coarse 3D lattice (`FresnelGrid`), interpolated: they vary smoothly over the face.

Lights below the horizon, behind their bar or in shadow (the bake's shadow rays) carry E = 0.
One interface for both light models: point lights (near-field) and directions (the distant
env-map baseline), `LightSet`.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse

from ..base.errors import FaceLightError
from ..base.threads import default_threads
from ..base.vectors import tangent_basis, unit
from ..lights.envmap import assign_cells_to_bars
from ..optics import reflectance as rf
from . import specular_kernel as sk

__all__ = ["LightSet", "FresnelGrid", "Terms", "build_terms", "expand_specular", "specular_kernel_for",
           "light_set_from_bars", "light_set_from_envmap", "select_texels"]

_INV_PI = 1.0 / np.pi




@dataclass
class LightSet:
    """The fit's lights, one interface for near and distant models.

    `lights`: rf.PointLights or rf.DirectionalLights (J lights); `member` (F, J) bool: which lights
    each frame has on; `group` (J,) int: the Fresnel group of each light (its bar), groups
    contiguous; `group_position` (G, 3): the bar centres (point lights; None for directions, where
    each direction is its own group); `group_axis` (G, 3) or None: polarizer axis per group;
    `shadow_targets` (J, 3): where shadow rays aim (the point itself, or far along a direction).
    """

    kind: str
    lights: object
    member: np.ndarray
    group: np.ndarray
    group_position: np.ndarray | None
    group_axis: np.ndarray | None
    shadow_targets: np.ndarray
    frame_names: list[str]

    @property
    def n_lights(self) -> int:
        return int(self.member.shape[1])


def light_set_from_bars(lights, frames, bars_of_frame, polarizer_axes: dict | None) -> LightSet:
    """Point lights of every bar of `lights` (lights.Lights). `frames`: frame names;
    `bars_of_frame(name)` -> bar names on; `polarizer_axes`: bar -> "width" | "height" | None."""
    names = [b.name for b in lights.bars]
    pl = rf.PointLights.from_lights(lights, names, polarizer_axes)
    counts = [len(b.positions) for b in lights.bars]
    group = np.repeat(np.arange(len(names)), counts)
    member = np.zeros((len(frames), len(group)), bool)
    for f, fr in enumerate(frames):
        on = set(bars_of_frame(fr))
        unknown = on - set(names)
        if unknown:
            raise FaceLightError(f"frame {fr} turns on bars missing from lights.json: {', '.join(sorted(unknown))}")
        member[f] = np.isin(group, [names.index(b) for b in on])
    gpos = np.array([b.rect.center for b in lights.bars], dtype=np.float64).reshape(-1, 3)
    gax = None
    if pl.axis is not None:
        gax = np.array([pl.axis[np.flatnonzero(group == g)[0]] for g in range(len(names))])
    return LightSet("points", pl, member, group, gpos, gax, pl.position.copy(), list(frames))


def light_set_from_envmap(envmap, lights, frames, bars_of_frame, far: float = 50.0) -> LightSet:
    """The distant baseline: the env map's directions (unpolarized irradiance, as measured on the
    mirror sphere), each frame lit by the cells of its bars (envmap.assign_cells_to_bars); a frame
    with every bar on has every cell."""

    d = unit(np.asarray(envmap.directions, dtype=np.float64))
    irr = np.asarray(envmap.intensities, dtype=np.float64)
    names = [b.name for b in lights.bars]
    cell_bar = assign_cells_to_bars(envmap, lights)
    member = np.zeros((len(frames), len(d)), bool)
    for f, fr in enumerate(frames):
        on = set(bars_of_frame(fr))
        if on >= set(names):
            member[f] = True
        else:
            member[f] = np.isin(cell_bar, [names.index(b) for b in on if b in names])
    targets = np.asarray(lights.sphere_center, dtype=np.float64) + far * d
    return LightSet("directions", rf.DirectionalLights(d, irr), member, np.arange(len(d)), None, None,
                    targets, list(frames))


class FresnelGrid:
    """Diffuse transmission t per (view, light group) and specular gain g per (view, light) on a
    coarse lattice of 3D positions over the texels, interpolated trilinearly (the plan's
    "fresnel_grid").

    t and g depend on a texel only through the directions to the light (or the distant direction)
    and to the camera, which turn by a few degrees over a face a metre away: a `cells`^3 lattice
    reproduces them to second order in the cell size, for a thousandth of the Mueller evaluations
    a per-texel computation needs. t (1 - s0, within a few % of 1) is taken at the bar's centre;
    g is per point (`per_light_gain`, default): along a 60 cm bar the plane of incidence turns by
    tens of degrees against the polarizer, and the specular gain, the analyzed leak above all,
    with it.
    """

    def __init__(self, positions, views, lightset: LightSet, model: rf.Model, cells: int = 5,
                 per_light_gain: bool = True):
        P = np.asarray(positions, dtype=np.float64)
        lo, hi = P.min(axis=0), P.max(axis=0)
        pad = 1e-3 * max(float(np.max(hi - lo)), 1e-6)
        self.lo, self.hi = lo - pad, hi + pad
        self.cells = int(cells)
        ax = [np.linspace(self.lo[k], self.hi[k], self.cells + 1) for k in range(3)]
        nodes = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)  # (Q, 3)
        near = lightset.group_position is not None
        G = len(lightset.group_position) if near else lightset.n_lights
        self.per_light_gain = bool(per_light_gain and near)
        Gg = lightset.n_lights if self.per_light_gain else G
        self.t = np.zeros((len(views), G, len(nodes)))
        self.g = np.zeros((len(views), Gg, len(nodes)))
        self.c_view = np.zeros(len(views))
        group_axis = lightset.group_axis
        for v, view in enumerate(views):
            vv = unit(view.center[None, :] - nodes)[None]
            for which, src, axis in (("t", lightset.group_position, group_axis),
                                     ("g", lightset.lights.position if self.per_light_gain else lightset.group_position,
                                      None if group_axis is None else
                                      (group_axis[lightset.group] if self.per_light_gain else group_axis))):
                if near:
                    l = unit(src[:, None, :] - nodes[None, :, :])  # (G or J, Q, 3)
                else:
                    l = np.broadcast_to(unit(np.asarray(lightset.lights.direction, dtype=np.float64))[:, None, :],
                                        (G, len(nodes), 3))
                ax_g = None if axis is None else np.broadcast_to(axis[:, None, :], l.shape)
                t, g, c = rf.fresnel_terms(model, l, np.broadcast_to(vv, l.shape), ax_g, view.analyzer)
                if which == "t":
                    self.t[v] = np.broadcast_to(t, l.shape[:2])
                else:
                    self.g[v] = np.broadcast_to(g, l.shape[:2])
            self.c_view[v] = c
        # node-major float32 copies for the lookups (a row gather per lattice corner)
        self._t_nodes = np.ascontiguousarray(self.t.transpose(0, 2, 1), dtype=np.float32)
        self._g_nodes = np.ascontiguousarray(self.g.transpose(0, 2, 1), dtype=np.float32)

    def _weights(self, positions, views=None):
        """The trilinear weights at positions (n, 3) as a sparse (n, Q) float32 matrix, 8 lattice
        corners per row; with `views` (n,) int, (n, V Q): row i on view views[i]'s nodes."""

        n1 = self.cells + 1
        x = (np.asarray(positions, dtype=np.float64) - self.lo) / (self.hi - self.lo) * self.cells
        x = np.clip(x, 0.0, self.cells - 1e-9)
        i = np.floor(x).astype(np.int64)
        f = (x - i).astype(np.float32)
        g = 1 - f
        w = np.empty((len(x), 8), np.float32)
        q = np.empty((len(x), 8), np.int64)
        base = 0 if views is None else np.asarray(views, dtype=np.int64) * n1 ** 3
        k = 0
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w[:, k] = (f[:, 0] if dx else g[:, 0]) * (f[:, 1] if dy else g[:, 1]) * (f[:, 2] if dz else g[:, 2])
                    q[:, k] = ((i[:, 0] + dx) * n1 + (i[:, 1] + dy)) * n1 + (i[:, 2] + dz) + base
                    k += 1
        Q = n1 ** 3 * (1 if views is None else len(self.c_view))
        return sparse.csr_matrix((w.ravel(), q.ravel(), np.arange(0, 8 * len(x) + 1, 8)), shape=(len(x), Q))

    def _interp(self, table, positions, weights=None):
        """Trilinear interpolation of `table` (Q, K) (lattice nodes x values) at positions (n, 3)
        (or with `weights` from `_weights`): one sparse x dense product."""
        W = self._weights(positions) if weights is None else weights
        return np.asarray(W @ table, dtype=np.float32)

    def lookup(self, view: int, positions):
        """(t (n, G), g (n, J) per light, or (n, G) per group) at positions (n, 3) for one view."""
        W = self._weights(positions)
        return self._interp(self._t_nodes[view], None, W), self._interp(self._g_nodes[view], None, W)

    def lookup_obs(self, views, positions):
        """`lookup` for observations on their own views: views (n,) int, positions (n, 3)."""
        W = self._weights(positions, views)
        return (self._interp(self._t_nodes.reshape(-1, self._t_nodes.shape[2]), None, W),
                self._interp(self._g_nodes.reshape(-1, self._g_nodes.shape[2]), None, W))


@dataclass
class Terms:
    """The precomputed terms of O observations of T texels (see the module docstring).

    Observations are sorted by texel: `obs_texel` (O,) index into the tile's texels (0..T-1),
    `obs_view` (O,), `texel_start` (T + 1,). `to_view` (O, 3); `M` (O, F, 3, 3) float32 diffuse
    matrices; specular, linear about the expansion normals `n_e` (T, 3) with the frame
    `t1`, `t2` (T, 3): `S0` (O, F, 3), `SG` (O, F, 3, 2) (value and derivative along t1, t2);
    `y` (O, F, 3) float32 photo values; `w` (O, F) float32 weights (0: unobserved or held out).
    `light_l` (T, J, 3) float32: direction to each light; its irradiance at normal incidence is
    `light_e` (T, J) float32 (shadows and the starting horizon applied) times its colour
    `light_col` (J, 3); `spec_gain` (O, J) specular gains per light (or (O, G) per group).
    """

    obs_texel: np.ndarray
    obs_view: np.ndarray
    texel_start: np.ndarray
    to_view: np.ndarray
    M: np.ndarray
    y: np.ndarray
    w: np.ndarray
    light_l: np.ndarray
    light_e: np.ndarray
    light_col: np.ndarray
    spec_gain: np.ndarray
    n_e: np.ndarray | None = None
    t1: np.ndarray | None = None
    t2: np.ndarray | None = None
    S0: np.ndarray | None = None
    SG: np.ndarray | None = None
    stats: dict = field(default_factory=dict)

    @property
    def n_obs(self) -> int:
        return int(self.obs_texel.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.M.shape[1])

    def nbytes(self) -> int:
        arrays = [self.obs_texel, self.obs_view, self.texel_start, self.to_view, self.M, self.y, self.w,
                  self.light_l, self.light_e, self.spec_gain, self.S0, self.SG]
        return int(sum(a.nbytes for a in arrays if a is not None))


def select_texels(terms: Terms, texels) -> Terms:
    """The terms of a subset of the texels (`texels`: sorted local indices), copied: texel i of
    the result is texel texels[i] (the roughness search works on the texels that see a highlight)."""
    texels = np.asarray(texels, dtype=np.int64)
    ts_ = terms.texel_start
    counts = ts_[texels + 1] - ts_[texels]
    rows = np.repeat(ts_[texels] - np.r_[0, np.cumsum(counts)[:-1]], counts) + np.arange(int(counts.sum()))
    pick = lambda a: None if a is None else a[rows]  # noqa: E731
    per_texel = lambda a: None if a is None else a[texels]  # noqa: E731
    return Terms(np.repeat(np.arange(len(texels)), counts), terms.obs_view[rows], np.r_[0, np.cumsum(counts)],
                 terms.to_view[rows], terms.M[rows], terms.y[rows], terms.w[rows], terms.light_l[texels],
                 terms.light_e[texels], terms.light_col, terms.spec_gain[rows], per_texel(terms.n_e),
                 per_texel(terms.t1), per_texel(terms.t2), pick(terms.S0), pick(terms.SG), dict(terms.stats))


def build_terms(positions, normals0, obs_texel, obs_view, views, lightset: LightSet, model: rf.Model,
                fresnel: FresnelGrid, shadow=None, *, chunk_pairs: int = 1 << 21, cancel=None,
                threads: int | None = None) -> Terms:
    """Terms for observations (obs_texel, obs_view) (sorted by texel) of texels at `positions`
    (T, 3) with starting normals `normals0` (T, 3); `views`: rf.View per view index; `shadow`:
    (J, T) fraction of each light reaching each texel (None: unoccluded). y and w are left zero
    (fit.py fills them from the photos); the specular expansion is made by `expand_specular`.
    Chunks of at most `chunk_pairs` pairs on `threads` threads (default: the CPU count, at most 4)."""

    t0 = time.perf_counter()
    P = np.asarray(positions, dtype=np.float64)
    N0 = unit(np.asarray(normals0, dtype=np.float64))
    obs_texel = np.asarray(obs_texel, dtype=np.int64)
    obs_view = np.asarray(obs_view, dtype=np.int64)
    O, F, J, T = len(obs_texel), lightset.member.shape[0], lightset.n_lights, len(P)
    if O and np.any(np.diff(obs_texel) < 0):
        raise FaceLightError("build_terms: observations must be sorted by texel")
    col = _light_colours(lightset)
    bright = (col.sum(axis=1) > 0)[None, :]  # E_j = e_j colour_j: e is 0 for a dark light
    grp = lightset.group
    gstarts = np.flatnonzero(np.r_[True, grp[1:] != grp[:-1]])
    if len(gstarts) != len(np.unique(grp)):
        raise FaceLightError("build_terms: the lights of a group must be contiguous")
    n_g = len(gstarts)
    gends = np.r_[gstarts[1:], J]
    # per group g: A[t, c * 3 + k, g] = sum over the group's lights of colour_c e l_k, one
    # (t, 3 n) x (3 n, 9) product of the group's (e l) columns (view-independent)
    col32 = col.astype(np.float32)
    Kg = []
    for a, b in zip(gstarts, gends):
        k = np.zeros((b - a, 3, 3, 3), np.float32)  # (light, k, c, k')
        for kk in range(3):
            k[:, kk, :, kk] = col32[a:b]
        Kg.append(k.reshape(3 * (b - a), 9))
    light_l = np.zeros((T, J, 3), np.float32)
    light_e = np.zeros((T, J), np.float32)
    A = np.zeros((T, 9, n_g), np.float32)

    def lights_work(sl):
        l, e = lightset.lights.falloff(P[sl])
        e *= bright  # a dark light: unlit
        if shadow is not None:
            e *= shadow[:, sl].T
        cos = l[0] * N0[sl, 0, None]
        cos += l[1] * N0[sl, 1, None]
        cos += l[2] * N0[sl, 2, None]
        e *= cos > 0
        for k in range(3):
            light_l[sl, :, k] = l[k]
        light_e[sl] = e
        return int(np.count_nonzero(e > 0))

    def groups_work(sl):
        El = light_e[sl][..., None] * light_l[sl]  # (t, J, 3) float32
        for g, (a, b) in enumerate(zip(gstarts, gends)):
            A[sl, :, g] = _gemm(El[:, a:b].reshape(len(El), -1), Kg[g])

    gmember_t = lightset.member[:, gstarts].T.astype(np.float32)  # (G, F)
    M = np.zeros((O, F, 3, 3), np.float32)
    spec_gain = np.zeros((O, fresnel.g.shape[1]), np.float32)
    to_view = np.zeros((O, 3))
    centers = np.array([vw.center for vw in views], dtype=np.float64).reshape(-1, 3)
    scale = (fresnel.c_view * _INV_PI).astype(np.float32)

    def obs_work(oi):
        if cancel is not None:
            cancel()
        ti, vi = obs_texel[oi], obs_view[oi]
        to_view[oi] = unit(centers[vi] - P[ti])
        t_g, spec_gain[oi] = fresnel.lookup_obs(vi, P[ti])
        t_g *= scale[vi][:, None]
        Y = A[ti]  # (o, 9, G)
        Y *= t_g[:, None, :]
        # into frames (the sum of each frame's groups): one (o 9, G) x (G, F) product
        Mo = _gemm(Y.reshape(-1, n_g), gmember_t).reshape(len(ti), 9, F)
        M[oi] = Mo.transpose(0, 2, 1).reshape(len(ti), F, 3, 3)

    def slices(n, step):
        return [slice(s, min(s + step, n)) for s in range(0, n, step)]

    # cache-sized chunks, on `threads` threads (numpy releases the GIL)
    n_threads = threads if threads is not None else default_threads()
    with ThreadPoolExecutor(max(1, n_threads)) as pool:
        lit_pairs = sum(pool.map(lights_work, slices(T, max(1, min(chunk_pairs, 1 << 15) // max(J, 1)))))
        t_light = time.perf_counter() - t0
        list(pool.map(groups_work, slices(T, max(1, min(chunk_pairs, 1 << 18) // max(J, 1)))))
        list(pool.map(obs_work, slices(O, max(1, min(chunk_pairs, 1 << 18) // max(n_g * 9, 1)))))
    stats = {"pairs": O * J, "texel_light_pairs": T * J, "lit_pairs": lit_pairs,
             "seconds_lights": t_light, "seconds_diffuse": time.perf_counter() - t0 - t_light}
    tstart = np.searchsorted(obs_texel, np.arange(T + 1))
    return Terms(obs_texel, obs_view, tstart, to_view, M, np.zeros((O, F, 3), np.float32),
                 np.zeros((O, F), np.float32), light_l, light_e, col, spec_gain, stats=stats)


def _light_colours(lightset: LightSet) -> np.ndarray:
    """(J, 3) each light's colour: its intensity (points) or irradiance (directions), float64."""
    lights = lightset.lights
    col = lights.intensity if hasattr(lights, "intensity") else lights.irradiance
    return np.asarray(col, dtype=np.float64).reshape(-1, 3)


def _lobe_parts(lobe):
    """(weight, component lobe) pairs of a lobe or a LobeMix."""
    if isinstance(lobe, rf.LobeMix):
        return list(zip(lobe.weights, lobe.lobes))
    return [(1.0, lobe)]


def _specular_chunk(lobe_parts, c, obs_c, W, X, scaled=False):
    """Every light's specular at the chunk's observations times its weight W (o, J) (irradiance x
    Fresnel gain; `scaled`: W already has the single lobe's factor weight / 4), float32, into X
    (4, o, J): the value W P(h.n, l.n, v.n) of the module docstring,
    and (l.t1) W Bi, (l.t2) W Bi, W Bo where its derivative along t_k is dP/dt_k = (l.t_k) Bi +
    (v.t_k) Bo. `c`: (o, J) arrays ci, lt1, lt2 and per lobe (li, 1 + dli); `obs_c`: (o, 1) arrays
    co, vt1, vt2 and per lobe (lo, 1 + dlo). Unlit pairs (ci = 0, W = 0) give 0."""
    f32 = np.float32
    ci, lt1, lt2 = c["ci"], c["lt1"], c["lt2"]
    co, vt1, vt2 = obs_c["co"], obs_c["vt1"], obs_c["vt2"]
    # l.v from l's components in the orthonormal frame (n, t1, t2): exact where l.n = ci (lit)
    ih = ci * co
    tmp = lt1 * vt1
    ih += tmp
    np.multiply(lt2, vt2, out=tmp)
    ih += tmp
    ih *= f32(2.0)
    ih += f32(2.0)
    np.maximum(ih, f32(1e-12), out=ih)
    np.sqrt(ih, out=ih)
    np.reciprocal(ih, out=ih)  # 1 / |l + v|
    ch = ci + co
    ch *= ih  # h.n
    Bi = None
    for k, (wgt, lb) in enumerate(lobe_parts):
        D, dD = lb.distribution(ch)
        li, dli1 = c[f"li{k}"], c[f"dli1{k}"]
        lo, dlo1 = obs_c[f"lo{k}"], obs_c[f"dlo1{k}"]
        W4 = W if scaled else W * f32(0.25 * wgt)
        iQ = ci * (co + lo)
        np.multiply(li, co, out=tmp)
        iQ += tmp
        np.maximum(iQ, f32(1e-30), out=iQ)
        np.reciprocal(iQ, out=iQ)
        Dw = np.multiply(D, iQ, out=D)
        Dw *= W4  # W D / (4 Q)
        ph = np.multiply(dD, iQ, out=dD)
        ph *= ci
        ph *= W4  # W dP/d(h.n)
        p = np.multiply(Dw, ci, out=X[0] if k == 0 else W4)  # W P
        np.multiply(dli1, co, out=tmp)
        tmp += lo
        tmp *= p
        tmp *= iQ
        pi_ = np.subtract(Dw, tmp, out=Dw)  # W dP/d(l.n)
        npo = np.multiply(ci, dlo1, out=tmp)
        npo += li
        npo *= p
        npo *= iQ  # -W dP/d(v.n)
        # d(h.n)/dt_k = (l.t_k + v.t_k) / |l + v|: A = dP/d(h.n) / |l + v| joins both
        A = np.multiply(ph, ih, out=ph)
        pi_ += A
        if k == 0:
            np.subtract(A, npo, out=X[3])
            Bi = pi_
        else:
            X[0] += p
            X[3] += A
            X[3] -= npo
            Bi += pi_
    np.multiply(lt1, Bi, out=X[1])
    np.multiply(lt2, Bi, out=X[2])


def _membership_blocks(member):
    """First light of each block when the lights form contiguous equal-size blocks with identical
    frame membership (member (F, J) bool), else None."""
    F, J = member.shape
    change = np.flatnonzero(np.any(member[:, 1:] != member[:, :-1], axis=0)) + 1
    starts = np.r_[0, change]
    sizes = np.diff(np.r_[starts, J])
    if J == 0 or np.any(sizes != sizes[0]):
        return None
    cols = member[:, starts].T
    if len(np.unique(cols, axis=0)) != len(starts):
        return None  # two blocks with the same membership: fine for K, but keep the general path
    return starts


def _gemm(a, b, max_mnk: int = 1 << 17):
    """a @ b (float32) in row pieces of at most ~`max_mnk` multiply-adds each: small enough that
    OpenBLAS keeps each on the calling thread (its own threads would contend with the callers'
    thread pool and, on a loaded machine, wait for busy cores)."""
    m, k = a.shape
    rows = max(1, max_mnk // max(k * b.shape[1], 1))
    if m <= rows:
        return a @ b
    out = np.empty((m, b.shape[1]), np.result_type(a, b))
    for s in range(0, m, rows):
        np.matmul(a[s:s + rows], b, out=out[s:s + rows])
    return out


def _smith_lambda_f32(lb, c):
    """(lambda~, 1 + its derivative) of lobe `lb` at c (float32), float32; GGX in float32, other
    lobes in float64."""
    x = c if isinstance(lb, rf.GGX) else c.astype(np.float64)
    li, dli = lb.smith_lambda(x)
    dli = dli + 1.0
    return li.astype(np.float32, copy=False), dli.astype(np.float32, copy=False)


def expand_specular(terms: Terms, lightset: LightSet, normal, tangent_hint, lobe, *, chunk_pairs: int = 1 << 16,
                    cancel=None, threads: int | None = None, kernel: str = "auto") -> None:
    """(Re)compute the specular terms about `normal` (T, 3): S0 and its derivatives SG along the
    frame (t1, t2) built from `tangent_hint`. The specular is exact at the expansion normal and
    linear about it; the fit re-expands at each level (and between outer iterations).

    `kernel`: "compiled" (specular_kernel, numba) packs each texel's lit lights and makes every
    (observation, lit light) pair's parts in one compiled pass, over texel ranges on `threads`
    threads (default: the CPU count, at most 4); "numpy" runs the same sums as array passes;
    "auto" (the default) the compiled one where numba is installed and the lobe is GGX or
    Beckmann (or a mix of them).

    The numpy path: dense over (observation, light) in float32 chunks of ~`chunk_pairs` pairs
    (contiguous observations, so a contiguous range of texels), on threads (numpy releases the
    GIL). Per chunk, the view-independent parts of its texels (l.n, l.t1, l.t2, Smith's lambda of
    l.n, the irradiance) are made once, the per-observation part is a few dozen array passes, and
    the sums over lights into frames and colours are, for the four sums (value, the two l.t_k
    terms and the v.t_k term of the derivatives), one small product per block of lights with the
    same frame membership then one (F, C) product (one J x 3F product when the lights do not form
    such blocks). Unlit pairs carry zero irradiance (the compiled kernel skips them)."""

    t0 = time.perf_counter()
    n = unit(np.asarray(normal, dtype=np.float64))
    t1, t2 = tangent_basis(n, np.asarray(tangent_hint, dtype=np.float64))
    parts = _lobe_parts(lobe)
    n_threads = threads if threads is not None else default_threads()
    compiled = _use_compiled(kernel, parts)
    expand = _expand_compiled if compiled else _expand_numpy
    S0, SG = expand(terms, lightset, n, t1, t2, parts, cancel, n_threads, chunk_pairs)
    terms.stats["specular_kernel"] = "compiled" if compiled else "numpy"
    # the numpy path runs over every (observation, light); the kernel skips the unlit ones
    terms.stats["spec_pairs"] = terms.stats.get("spec_pairs", 0) + int(terms.n_obs * terms.light_e.shape[1])
    terms.n_e, terms.t1, terms.t2, terms.S0, terms.SG = n, t1, t2, S0, SG
    terms.stats["seconds_specular"] = terms.stats.get("seconds_specular", 0.0) + time.perf_counter() - t0


def _map_threads(work, items, n_threads: int) -> None:
    """work(item) for each item, on `n_threads` threads when there is more than one of each
    (numpy and the compiled kernel release the GIL)."""

    if n_threads > 1 and len(items) > 1:
        with ThreadPoolExecutor(n_threads) as pool:
            list(pool.map(work, items))
    else:
        for item in items:
            work(item)


def _expand_numpy(terms: Terms, lightset: LightSet, n, t1, t2, parts, cancel, n_threads, chunk_pairs):
    """(S0, SG) by float32 array passes over every (observation, light) pair, in chunks of
    ~`chunk_pairs` pairs (expand_specular's docstring)."""
    O, F = terms.n_obs, terms.n_frames
    T, J = terms.light_e.shape
    f32 = np.float32
    L = terms.light_l
    per_light = terms.spec_gain.shape[1] == J  # gains per light, else per group
    grp = lightset.group
    # lights in contiguous, equal blocks of identical frame membership (each pair's bars): the sum
    # into frames is a (n x 3) product per block, then (F x C), not a (J x 3F) one (94 % of K is 0)
    blocks = _membership_blocks(lightset.member)
    if blocks is None:  # frames x colours of each light: K[j, f * 3 + c] = member[f, j] colour[j, c]
        K = (lightset.member.T[:, :, None] * terms.light_col[:, None, :]).reshape(J, F * 3).astype(f32)
    else:
        n_cls = len(blocks)
        col_blocks = terms.light_col.astype(f32).reshape(n_cls, -1, 3)
        cls_member_t = lightset.member[:, blocks].T.astype(f32)  # (C, F): frame f has class k on
    v_all = terms.to_view
    S0 = np.zeros((O, F, 3), f32)
    SG = np.zeros((O, F, 3, 2), f32)
    step = max(16, chunk_pairs // max(J, 1))
    chunks = [slice(s, min(s + step, O)) for s in range(0, O, step)]

    def work(oi):
        if cancel is not None:
            cancel()
        ti = terms.obs_texel[oi]
        o = len(ti)
        # per texel (view-independent) over the chunk's texel range: (t, J) float32 each
        ta, tb = int(ti[0]), int(ti[-1]) + 1
        Lc = [L[ta:tb, :, k] for k in range(3)]

        def dot(a):  # l.a, float32 (t, J)
            a = a[ta:tb].astype(f32)
            out = Lc[0] * a[:, None, 0]
            out += Lc[1] * a[:, None, 1]
            out += Lc[2] * a[:, None, 2]
            return out

        ci_raw = dot(n)
        lit = ci_raw > 0
        per_t = {"ci": np.maximum(ci_raw, f32(0.0)), "lt1": dot(t1), "lt2": dot(t2)}
        for k, (_, lb) in enumerate(parts):
            per_t[f"li{k}"], per_t[f"dli1{k}"] = _smith_lambda_f32(lb, per_t["ci"])
        # irradiance x (light above the current horizon): every lit light of the start normal's set
        e_eff = np.where(lit, terms.light_e[ta:tb], f32(0.0))
        if len(parts) == 1:
            e_eff *= f32(0.25 * parts[0][0])
        tr = ti - ta
        v = v_all[oi]
        co = np.einsum("ok,ok->o", v, n[ti])
        front = co > 1e-6
        obs_c = {"co": np.maximum(co, 1e-6)[:, None].astype(f32),
                 "vt1": np.einsum("ok,ok->o", v, t1[ti])[:, None].astype(f32),
                 "vt2": np.einsum("ok,ok->o", v, t2[ti])[:, None].astype(f32)}
        for k, (_, lb) in enumerate(parts):
            lo, dlo = lb.smith_lambda(obs_c["co"].astype(np.float64))
            obs_c[f"lo{k}"], obs_c[f"dlo1{k}"] = lo.astype(f32), (1.0 + dlo).astype(f32)
        c = {key: a[tr] for key, a in per_t.items()}  # row gathers
        W = e_eff[tr]
        W *= terms.spec_gain[oi] if per_light else terms.spec_gain[oi][:, grp]
        X = np.empty((4, o, J), f32)  # value, l.t1 and l.t2 parts, v.t_k part
        _specular_chunk(parts, c, obs_c, W, X, scaled=len(parts) == 1)
        if blocks is not None:  # per frame class: (4o, n) x (n, 3) per class, then classes into frames
            Xc = np.matmul(X.reshape(4 * o, n_cls, -1).transpose(1, 0, 2), col_blocks)  # (C, 4o, 3)
            R = _gemm(Xc.reshape(n_cls, -1).T, cls_member_t).reshape(4, o, 3, F)
        else:
            R = _gemm(X.reshape(4 * o, J), K).reshape(4, o, F, 3).transpose(0, 1, 3, 2)
        R *= front.astype(f32)[None, :, None, None]
        R[1] += obs_c["vt1"][:, :, None] * R[3]
        R[2] += obs_c["vt2"][:, :, None] * R[3]
        S0[oi] = R[0].transpose(0, 2, 1)
        SG[oi] = R[1:3].transpose(1, 3, 2, 0)

    _map_threads(work, chunks, n_threads)
    return S0, SG


def specular_kernel_for(lobe) -> str:
    """"compiled" or "numpy": what expand_specular's default (kernel="auto") runs for `lobe`."""
    return "compiled" if _use_compiled("auto", _lobe_parts(lobe)) else "numpy"


def _use_compiled(kernel: str, parts) -> bool:
    if kernel not in ("auto", "compiled", "numpy"):
        raise FaceLightError(f"unknown specular kernel {kernel!r} (expected auto, compiled or numpy)")
    known = all(sk.lobe_kind(lb) is not None for _, lb in parts)
    if kernel == "compiled" and not (sk.available() and known):
        raise FaceLightError("the compiled specular kernel needs numba and a GGX or Beckmann lobe")
    return kernel != "numpy" and sk.available() and known


def _expand_compiled(terms: Terms, lightset: LightSet, n, t1, t2, parts, cancel, n_threads, chunk_pairs=None):
    """(S0, SG) by specular_kernel over texel ranges of about equal observation counts, on
    `n_threads` threads; each range writes its own rows of S0 and SG (`chunk_pairs`, the numpy
    path's chunk size, does not apply)."""

    O, F = terms.n_obs, terms.n_frames
    T, J = terms.light_e.shape
    per_light = terms.spec_gain.shape[1] == J
    cls, cls_start, cls_frames = sk.light_classes(lightset.member)
    S0 = np.empty((O, F, 3), np.float32)
    SG = np.empty((O, F, 3, 2), np.float32)
    c64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    c32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    arrays = (np.ascontiguousarray(terms.texel_start, dtype=np.int64), c32(terms.light_l), c32(terms.light_e),
              c32(terms.spec_gain),
              np.arange(J, dtype=np.int64) if per_light else np.ascontiguousarray(lightset.group, dtype=np.int64),
              c64(terms.light_col), cls, cls_start, cls_frames, c64(n), c64(t1), c64(t2), c64(terms.to_view),
              np.array([sk.lobe_kind(lb) for _, lb in parts], np.int64),
              np.array([lb.alpha for _, lb in parts], np.float64),
              np.array([w for w, _ in parts], np.float64), S0, SG)
    # texel ranges of ~equal observation counts, enough of them to balance threads and to cancel
    n_ranges = int(min(T, max(1, 16 * n_threads, O // 4096)))
    cuts = np.searchsorted(terms.texel_start, np.linspace(0, O, n_ranges + 1)[1:-1])
    bounds = np.unique(np.r_[0, cuts, T])

    def work(k):
        if cancel is not None:
            cancel()
        sk.expand_range(int(bounds[k]), int(bounds[k + 1]), arrays)

    _map_threads(work, range(len(bounds) - 1), n_threads)
    return S0, SG
