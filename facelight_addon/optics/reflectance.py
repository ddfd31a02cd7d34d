"""Skin reflectance for inverse rendering: Lambert diffuse with Fresnel transmission, microfacet
specular lobes, and the polarization variants the paper compares (docs/model.md).

Conventions (stated once):
- Directions are unit world vectors pointing away from the surface: `to_light` l, `to_view` v;
  the half vector h = (l + v)/|l + v| is the microfacet normal of specular reflection.
  cos_i = n.l, cos_o = n.v, cos_h = n.h for the shading normal n (normal map included).
- Arrays broadcast over leading dimensions; the evaluation shapes are (T, L) for T texels and
  L lights of one view (loop over views, chunk over texels: `render`). float64 throughout.
- Radiance of a texel seen by a view, summed over lights j (RGB):

      L = rho_d * c_view / pi * sum_j E_j t_j cos_i+   +   rho_s * sum_j E_j g_j P(cos_h, cos_i, cos_o)

  E_j = I_j max(cos_bar, 0) / d^2 (x visibility): irradiance at normal incidence from point light
  j (lights.json units); t_j the diffuse transmission (1 - s0 of the paper); g_j the specular
  Fresnel gain; c_view = 1/2 for a cross-polarized view whose analyzer passes half of the
  depolarized diffuse light, else 1; P = D G2 / (4 cos_i cos_o) * cos_i the lobe's projected
  value without Fresnel (zero unless cos_i > 0 and cos_o > 0). The diffuse term needs cos_i > 0
  only (a Lambertian texel does not care where the camera is).
- `Polarization` modes (t, g, c_view per view):
    "mueller"     the paper (section 5): s' = M1 s for light polarized along its bar's polarizer
                  axis (s = (1, 1, 0, 0)), g = s0 and t = 1 - s0; cross-polarized views:
                  g = s0 of M2 M1 s through the camera's analyzer, t = 1 - s0(M1 s), c = 1/2.
    "separation"  the baseline [Riviere et al. 2020]: cross-polarized views purely diffuse
                  (g = 0, c = 1/2); other views the p-polarized Fresnel curve g = R_p(h.l), as the
                  paper describes the baseline (`separation_fresnel="p"`, the default: with bars
                  polarized along their width and cameras near their plane it is the closer
                  curve, tests/test_reflectance.py), or the ordinary unpolarized F(h.l)
                  (`"unpolarized"`, physics.md's wording); t = 1 - g_unfiltered everywhere.
    "none"        polarizers ignored: every view unfiltered, g = F(h.l), t = 1 - F, c = 1.
  Unpolarized lights (axis None) are s = (1, 0, 0, 0) in "mueller".
- Lobes (`GGX`, `Beckmann`, `LobeMix`) share one interface, `lobe.projected(cos_h, cos_i, cos_o)`
  -> (P, dP/dcos_h, dP/dcos_i, dP/dcos_o), so the solver never asks which kind it holds. Shadowing
  is the height-correlated Smith G2 = 1 / (1 + Lambda(cos_i) + Lambda(cos_o)), written with
  lambda~(c) = c Lambda(c) (finite at grazing) as D G2 / (4 cos_i cos_o) = D / (4 Q),
  Q = cos_i cos_o + cos_o lambda~_i + cos_i lambda~_o; no division by a small cosine.
  Roughness r maps to alpha = r^2 as in Blender (Principled, Glossy).
- Derivatives (`Shading`): radiance is linear in rho_d (d_albedo = its per-channel coefficient)
  and in rho_s (d_rho_s); the normal has 2 dof: n(a, b) = normalize(n + a t1 + b t2) with t1 the
  tangent hint made perpendicular to n and t2 = n x t1, and d_normal[..., k] = dL/d(a, b) at 0.
  The Fresnel terms depend on l, v and the polarizers only (h, not n, is the microfacet normal),
  so `prepare` computes them once per geometry and `shade` re-evaluates only the n-dependent part.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import erfc

from ..base.errors import FaceLightError
from ..base.vectors import unit
from . import polarization as pol

__all__ = [
    "POLARIZATION_MODES", "SEPARATION_FRESNELS", "Lobe", "GGX", "Beckmann", "LobeMix", "make_lobe", "PointLights",
    "DirectionalLights", "View", "Model", "Prepared", "Shading", "fresnel_terms", "prepare", "shade",
    "render", "tangent_frame",
]

POLARIZATION_MODES = ("mueller", "separation", "none")
SEPARATION_FRESNELS = ("p", "unpolarized")  # the separation model's curve in the unfiltered views
_TINY = 1e-300
_INV_PI = 1.0 / np.pi
_INV_SQRT_PI = 1.0 / np.sqrt(np.pi)


def _dot(a, b):
    return np.sum(a * b, axis=-1)




# --- microfacet lobes ------------------------------------------------------------------------
class Lobe:
    """A specular lobe without Fresnel. Subclasses give the normal distribution D and the Smith
    lambda~ = c Lambda(c); `projected` is shared (height-correlated Smith, module docstring)."""

    def distribution(self, cos_h):
        """(D, dD/dcos_h), D normalized: integral of D cos_h over the hemisphere = 1."""
        raise NotImplementedError

    def smith_lambda(self, c):
        """(c Lambda(c), its derivative in c)."""
        raise NotImplementedError

    def projected(self, cos_h, cos_i, cos_o):
        """P = D G2 / (4 cos_i cos_o) * cos_i and its partial derivatives (dP/dcos_h, dP/dcos_i,
        dP/dcos_o); all zero where cos_i <= 0 or cos_o <= 0."""
        ok = (cos_i > 0) & (cos_o > 0) & (cos_h > 0)
        ci = np.clip(cos_i, 0.0, 1.0)
        co = np.clip(cos_o, 0.0, 1.0)
        ch = np.clip(cos_h, 1e-12, 1.0)
        D, dD = self.distribution(ch)
        li, dli = self.smith_lambda(ci)
        lo, dlo = self.smith_lambda(co)
        Q = ci * co + co * li + ci * lo
        invQ = np.where(ok, 1.0 / np.maximum(Q, np.finfo(np.result_type(Q, np.float32)).tiny), 0.0)
        P = 0.25 * D * ci * invQ
        dP_dh = 0.25 * dD * ci * invQ
        dP_di = 0.25 * D * invQ - P * (co + co * dli + lo) * invQ
        dP_do = -P * (ci + li + ci * dlo) * invQ
        return P, dP_dh, dP_di, dP_do


@dataclass(frozen=True)
class GGX(Lobe):
    """Trowbridge-Reitz / GGX: D = alpha^2 / (pi (cos_h^2 (alpha^2 - 1) + 1)^2),
    Lambda = (sqrt(1 + alpha^2 tan^2) - 1) / 2, i.e. lambda~ = (sqrt(c^2 + alpha^2 (1 - c^2)) - c)/2."""

    alpha: float

    def distribution(self, cos_h):
        a2 = self.alpha * self.alpha
        k = 1.0 + cos_h * cos_h * (a2 - 1.0)
        D = a2 * _INV_PI / (k * k)
        return D, -4.0 * a2 * (a2 - 1.0) * cos_h * _INV_PI / (k * k * k)

    def smith_lambda(self, c):
        a2 = self.alpha * self.alpha
        S = np.sqrt(c * c + a2 * (1.0 - c * c))
        return 0.5 * (S - c), 0.5 * (c * (1.0 - a2) / np.maximum(S, _TINY) - 1.0)


@dataclass(frozen=True)
class Beckmann(Lobe):
    """Beckmann: D = exp(-tan^2 / alpha^2) / (pi alpha^2 cos_h^4); Smith Lambda with
    a = 1/(alpha tan): Lambda = (erf(a) - 1)/2 + exp(-a^2)/(2 a sqrt(pi)), so
    lambda~ = -c erfc(a)/2 + alpha sin exp(-a^2)/(2 sqrt(pi)), d lambda~/dc = -erfc(a)/2 -
    alpha c exp(-a^2)/(2 sqrt(pi) sin)."""

    alpha: float

    def distribution(self, cos_h):
        a2 = self.alpha * self.alpha
        c2 = cos_h * cos_h
        D = np.exp(-(1.0 - c2) / (c2 * a2)) * _INV_PI / (a2 * c2 * c2)
        return D, D * (2.0 / (a2 * c2 * cos_h) - 4.0 / cos_h)

    def smith_lambda(self, c):
        s = np.sqrt(np.maximum(1.0 - c * c, 0.0))
        s_safe = np.maximum(s, 1e-150)
        a = c / (self.alpha * s_safe)
        e = np.exp(-a * a)
        val = -0.5 * c * erfc(a) + 0.5 * self.alpha * s * e * _INV_SQRT_PI
        der = -0.5 * erfc(a) - 0.5 * self.alpha * c * e * _INV_SQRT_PI / s_safe
        return val, der


@dataclass(frozen=True)
class LobeMix(Lobe):
    """Weighted sum of lobes (e.g. two lobes with their own roughness, weights summing to 1)."""

    lobes: tuple
    weights: tuple

    def projected(self, cos_h, cos_i, cos_o):
        out = None
        for lobe, w in zip(self.lobes, self.weights):
            terms = lobe.projected(cos_h, cos_i, cos_o)
            out = [w * t for t in terms] if out is None else [o + w * t for o, t in zip(out, terms)]
        return tuple(out)


def make_lobe(kind: str = "ggx", roughness: float = 0.45, second_roughness: float | None = None,
              second_weight: float = 0.0) -> Lobe:
    """A lobe from Blender-style roughness (alpha = r^2); with `second_roughness`, a mix
    (1 - w) lobe(r) + w lobe(r2) of the same kind."""
    kinds = {"ggx": GGX, "beckmann": Beckmann}
    if kind not in kinds:
        raise FaceLightError(f"unknown specular lobe {kind!r} (expected one of {sorted(kinds)})")
    if not roughness > 0:
        raise FaceLightError(f"roughness must be > 0 (got {roughness})")
    first = kinds[kind](float(roughness) ** 2)
    if second_roughness is None or second_weight == 0.0:
        return first
    if not (second_roughness > 0 and 0.0 <= second_weight <= 1.0):
        raise FaceLightError("second lobe: roughness must be > 0 and weight in [0, 1]")
    second = kinds[kind](float(second_roughness) ** 2)
    return LobeMix((first, second), (1.0 - second_weight, float(second_weight)))


# --- lights and views -------------------------------------------------------------------------
@dataclass
class PointLights:
    """Point lights with radiant intensity `intensity` (L, 3) along `normal` (L, 3) and a cosine
    fall-off about it (None: isotropic); `axis` (L, 3): polarizer transmission axis in world
    (None: unpolarized light)."""

    position: np.ndarray
    intensity: np.ndarray
    normal: np.ndarray | None = None
    axis: np.ndarray | None = None

    def incident(self, points):
        """(to_light (T, L, 3) unit, irradiance at normal incidence (T, L, 3)) at points (T, 3)."""
        l, fall = self.falloff(points)
        return np.stack(l, axis=-1), fall[..., None] * self.intensity[None]

    def falloff(self, points):
        """((lx, ly, lz) each (T, L), f (T, L)), float64, at points (T, 3): the unit directions to
        the lights and the irradiance at normal incidence per unit intensity (inverse square x
        the cosine about the light's normal), E = f intensity. Components apart: the fit's
        passes read them one at a time."""
        P = np.asarray(points, dtype=np.float64)
        pos = np.asarray(self.position, dtype=np.float64)
        l = [pos[None, :, k] - P[:, k, None] for k in range(3)]
        r2 = l[0] * l[0]
        r2 += l[1] * l[1]
        r2 += l[2] * l[2]
        np.maximum(r2, _TINY, out=r2)
        inv = np.sqrt(r2)
        np.reciprocal(inv, out=inv)
        for c in l:
            c *= inv
        fall = np.reciprocal(r2, out=r2)
        if self.normal is not None:
            nrm = np.asarray(self.normal, dtype=np.float64)
            c = np.multiply(l[0], -nrm[None, :, 0], out=inv)
            for k in (1, 2):
                c -= l[k] * nrm[None, :, k]
            np.maximum(c, 0.0, out=c)
            fall *= c
        return l, fall

    @classmethod
    def from_lights(cls, lights, bar_names=None, polarizer_axes: dict | None = None) -> "PointLights":
        """The point lights of `lights` (a lights.Lights) for the given bars; `polarizer_axes`
        maps a bar name to "width", "height" or None (capture.json's `polarizer_axis`)."""
        bars = lights.bars if bar_names is None else [lights.bar(n) for n in bar_names]
        pos, inten, nrm, ax = [], [], [], []
        for b in bars:
            k = len(b.positions)
            pos.append(b.positions)
            inten.append(b.intensities)
            nrm.append(np.broadcast_to(b.rect.normal, (k, 3)))
            which = (polarizer_axes or {}).get(b.name)
            a = {"width": b.rect.width_axis, "height": b.rect.height_axis}.get(which, np.full(3, np.nan))
            ax.append(np.broadcast_to(a, (k, 3)))
        cat = (lambda xs: np.concatenate(xs).astype(np.float64)) if bars else (lambda xs: np.zeros((0, 3)))
        axis = cat(ax)
        if np.all(np.isnan(axis)):
            axis = None
        elif np.any(np.isnan(axis)):
            raise FaceLightError("mixing polarized and unpolarized bars in one PointLights; split them")
        return cls(cat(pos), cat(inten), cat(nrm), axis)


@dataclass
class DirectionalLights:
    """Distant lights (the env-map baseline): unit `direction` (L, 3) towards the lights,
    irradiance at normal incidence `irradiance` (L, 3); `axis` as in PointLights."""

    direction: np.ndarray
    irradiance: np.ndarray
    axis: np.ndarray | None = None

    def incident(self, points):
        T = len(points)
        l = np.broadcast_to(unit(np.asarray(self.direction, dtype=np.float64)), (T,) + self.direction.shape)
        return l, np.broadcast_to(self.irradiance, (T,) + self.irradiance.shape)

    def falloff(self, points):
        """PointLights.falloff for distant lights: the directions, and f = 1 (E = irradiance)."""
        T = len(points)
        d = unit(np.asarray(self.direction, dtype=np.float64))
        return [np.repeat(d[None, :, k], T, axis=0) for k in range(3)], np.ones((T, len(d)))


@dataclass
class View:
    """A camera centre (3,) and its analyzer's world transmission axis (3,) or None."""

    center: np.ndarray
    analyzer: np.ndarray | None = None

    @classmethod
    def from_camera(cls, cam) -> "View":
        a = None
        if cam.polarizer_angle_deg is not None:
            a = pol.analyzer_axis_world(cam.world_to_camera, cam.polarizer_angle_deg)
        return cls(np.asarray(cam.center, dtype=np.float64), a)


@dataclass(frozen=True)
class Model:
    """Global model settings: the lobe, the IOR, the polarization variant."""

    lobe: Lobe = field(default_factory=lambda: make_lobe("ggx", 0.45))
    ior: float = 1.4
    polarization: str = "mueller"
    separation_fresnel: str = "p"  # the p-polarized Fresnel curve, or "unpolarized"

    def __post_init__(self):
        if self.polarization not in POLARIZATION_MODES:
            raise FaceLightError(f"unknown polarization mode {self.polarization!r} "
                                 f"(expected one of {', '.join(POLARIZATION_MODES)})")
        if self.separation_fresnel not in SEPARATION_FRESNELS:
            raise FaceLightError(f"separation_fresnel is {self.separation_fresnel!r}, expected 'unpolarized' or 'p'")
        if not self.ior >= 1.0:
            raise FaceLightError(f"ior must be >= 1 (got {self.ior})")


# --- Fresnel terms per polarization mode ------------------------------------------------------
def fresnel_terms(model: Model, to_light, to_view, light_axis=None, analyzer=None):
    """(t, g, c_view): diffuse transmission, specular Fresnel gain (both shaped like the
    geometry) and the view's diffuse pass factor, per the model's polarization mode."""
    mode = model.polarization
    if mode == "mueller":
        g = pol.specular_gains_closed(to_light, to_view, light_axis, analyzer, eta=model.ior)
        if analyzer is None:
            return 1.0 - g.free, g.free, 1.0
        return 1.0 - g.free, g.analyzed, pol.ideal_analyzer_diffuse
    l, v = np.broadcast_arrays(np.asarray(to_light, dtype=np.float64), np.asarray(to_view, dtype=np.float64))
    cos_i = np.clip(_dot(unit(l + v), l), 0.0, 1.0)
    if mode == "separation" and model.separation_fresnel == "p":
        F = pol.fresnel_amplitudes(cos_i, model.ior)[1] ** 2
    else:
        F = pol.fresnel_unpolarized(cos_i, model.ior)
    if mode == "none" or analyzer is None:
        return 1.0 - F, F, 1.0
    return 1.0 - F, np.zeros_like(F), pol.ideal_analyzer_diffuse


# --- evaluation -------------------------------------------------------------------------------
@dataclass
class Prepared:
    """Geometry-only terms of one view for T texels x L lights (independent of n, rho_d, rho_s)."""

    to_light: np.ndarray  # (T, L, 3)
    to_view: np.ndarray  # (T, 3)
    half: np.ndarray  # (T, L, 3)
    irradiance: np.ndarray  # (T, L, 3) E_j (visibility included)
    diffuse: np.ndarray  # (T, L) c_view * t_j / pi
    specular: np.ndarray  # (T, L) g_j


@dataclass
class Shading:
    """Radiance (T, 3) and its derivatives: d_albedo (T, 3) (L = rho_d * d_albedo + ...),
    d_rho_s (T, 3), d_normal (T, 3, 2) along (t1, t2); None when not asked for."""

    radiance: np.ndarray
    d_albedo: np.ndarray
    d_rho_s: np.ndarray
    d_normal: np.ndarray | None = None
    frame: tuple | None = None  # (t1, t2) (T, 3) each


def prepare(points, lights, view: View, model: Model, visibility=None) -> Prepared:
    """Per-(texel, light) geometry and Fresnel terms of one view. `visibility` (T, L) in [0, 1]."""
    P = np.asarray(points, dtype=np.float64)
    l, E = lights.incident(P)
    if visibility is not None:
        E = E * np.asarray(visibility, dtype=np.float64)[..., None]
    v = unit(view.center[None, :] - P)
    vb = np.broadcast_to(v[:, None, :], l.shape)
    axis = None if lights.axis is None else np.broadcast_to(lights.axis[None], l.shape)
    t, g, c = fresnel_terms(model, l, vb, axis, view.analyzer)
    return Prepared(l, v, unit(l + vb), E, c * _INV_PI * t, g)


def tangent_frame(normal, tangent=None):
    """(t1, t2): unit vectors perpendicular to n, t1 from the tangent hint (any when None)."""
    n = unit(np.asarray(normal, dtype=np.float64))
    if tangent is None:
        tangent = pol.stokes_basis(n)
    t1 = np.asarray(tangent, dtype=np.float64)
    t1 = t1 - n * _dot(t1, n)[..., None]
    bad = np.linalg.norm(t1, axis=-1) < 1e-9
    if np.any(bad):
        t1 = np.where(bad[..., None], pol.stokes_basis(n), t1)
    t1 = unit(t1)
    return t1, np.cross(n, t1)


def shade(prep: Prepared, normal, albedo, rho_s, lobe: Lobe, tangent=None, derivatives: bool = True) -> Shading:
    """Radiance of the prepared texels for shading normals (T, 3), albedo (T, 3), rho_s (T,)."""
    n = unit(np.asarray(normal, dtype=np.float64))
    albedo = np.asarray(albedo, dtype=np.float64)
    rho_s = np.asarray(rho_s, dtype=np.float64)
    l, h, v = prep.to_light, prep.half, prep.to_view
    ci = _dot(l, n[:, None, :])
    co = _dot(v, n)[:, None]
    ch = _dot(h, n[:, None, :])
    lit = ci > 0
    kd = np.where(lit, prep.diffuse, 0.0)  # (T, L)
    Pv, dPh, dPi, dPo = lobe.projected(ch, ci, np.broadcast_to(co, ci.shape))
    ks = prep.specular * Pv
    E = prep.irradiance
    d_alb = np.einsum("tl,tlc->tc", kd * np.maximum(ci, 0.0), E)
    d_rs = np.einsum("tl,tlc->tc", ks, E)
    rad = albedo * d_alb + rho_s[:, None] * d_rs
    if not derivatives:
        return Shading(rad, d_alb, d_rs)
    t1, t2 = tangent_frame(n, tangent)
    # dL/dn = sum_j [ (rho_d kd + rho_s g dP/dci) l + rho_s g dP/dch h + rho_s g dP/dco v ] E_j
    gs = prep.specular
    wi_d = kd[..., None] * E  # (T, L, 3) diffuse coefficient of dci (times rho_d)
    wi_s = (gs * dPi)[..., None] * E
    wh = (gs * dPh)[..., None] * E
    wo = np.einsum("tl,tlc->tc", gs * dPo, E)  # (T, 3)
    out = np.empty(rad.shape + (2,))
    for k, tk in enumerate((t1, t2)):
        li = _dot(l, tk[:, None, :])  # (T, L)
        hi = _dot(h, tk[:, None, :])
        vi = _dot(v, tk)[:, None]
        diff = np.einsum("tl,tlc->tc", li, wi_d)
        spec = np.einsum("tl,tlc->tc", li, wi_s) + np.einsum("tl,tlc->tc", hi, wh) + vi * wo
        out[..., k] = albedo * diff + rho_s[:, None] * spec
    return Shading(rad, d_alb, d_rs, out, (t1, t2))


def render(points, normal, albedo, rho_s, lights, views, model: Model, visibility=None, tangent=None,
           derivatives: bool = False, chunk: int = 1 << 20) -> list[Shading]:
    """Radiance of T texels in each view (a list of Shading, one per view), in texel chunks of
    about `chunk` texel x light pairs. `visibility`: (T, L) shared, or a list of one per view."""
    P = np.asarray(points, dtype=np.float64)
    T = len(P)
    L = max(len(getattr(lights, "position", getattr(lights, "direction", []))), 1)
    step = max(1, chunk // L)
    out = []
    for k, view in enumerate(views):
        vis = visibility[k] if isinstance(visibility, (list, tuple)) else visibility
        parts = []
        for s in range(0, max(T, 1), step):  # one (empty) chunk when T = 0
            sl = slice(s, s + step)
            prep = prepare(P[sl], lights, view, model, None if vis is None else vis[sl])
            parts.append(shade(prep, np.asarray(normal)[sl], np.asarray(albedo)[sl], np.asarray(rho_s)[sl],
                               model.lobe, None if tangent is None else np.asarray(tangent)[sl], derivatives))
        cat = lambda name: (None if getattr(parts[0], name) is None
                            else np.concatenate([getattr(p, name) for p in parts]))
        frame = None if parts[0].frame is None else tuple(np.concatenate([p.frame[i] for p in parts]) for i in (0, 1))
        out.append(Shading(cat("radiance"), cat("d_albedo"), cat("d_rho_s"), cat("d_normal"), frame))
    return out
