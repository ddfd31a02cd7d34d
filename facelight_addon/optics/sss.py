"""Texture-space subsurface scattering (d'Eon & Luebke, GPU Gems 3 ch. 14; the RGB diffusion
profile of physics.md): irradiance maps blurred in UV space by a sum of Gaussians, corrected by a
stretch map, masked, as a linear operator with its exact adjoint (for the fit).

Conventions (stated once):
- Maps are (H, W) or (H, W, C) arrays, row 0 = top (v near 1); axis 1 (columns) runs along u,
  axis 0 (rows) along v. `stretch` (H, W, 2) is the surface length in mm of one texel step along
  u (`[..., 0]`) and v (`[..., 1]`) at each texel (appearance.texels.stretch's bake).
- Profile R(r) = sum_k w_k G(v_k, r), G(v, r) = exp(-r^2 / 2v) / (2 pi v), v_k in mm^2, weights per
  colour channel (K, C); the skin profile's weights sum to 1 per channel (energy conserving).
- Each Gaussian is applied separably, first along u then along v (A_k = V_k U_k). A 1D pass at a
  texel needs variance tau = v_k / stretch^2 in texels^2; it gathers from a fixed ladder of
  discrete kernels of known variance lambda_0 = 0 (identity) < lambda_1 < ... (ratio
  `level_ratio`) and mixes the two bracketing ones with weights linear in the variance, so the
  variance of every 1D pass is exactly tau (mixing two kernels adds their variances in
  proportion). Kernels are symmetric with zero padding outside the map, so each level is
  self-adjoint and the adjoint of a pass is the scatter sum_m G_m diag(c_m).
- Mask m (H, W) in [0, 1]: y = m * sum_k w_k A_k(m x) / A_k(m) per channel: texels outside the
  chart neither give nor receive light, and the division by the blurred mask keeps a uniform map
  uniform up to the chart's border (no darkening there). A_k(m) is computed once.
- `enabled=False` gives m * (sum_k w_k) x: the same operator without scattering.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import convolve1d
from scipy.signal import fftconvolve
from scipy.sparse.linalg import LinearOperator

from ..base.errors import FaceLightError

__all__ = ["SKIN_VARIANCES_MM2", "SKIN_WEIGHTS_RGB", "DiffusionProfile", "SKIN", "TextureSSS", "gaussian_level"]

#: d'Eon & Luebke's skin profile (physics.md): variances in mm^2 and RGB weights
SKIN_VARIANCES_MM2 = np.array([0.0064, 0.0484, 0.187, 0.567, 1.99, 7.41])
SKIN_WEIGHTS_RGB = np.array([
    [0.233, 0.455, 0.649], [0.100, 0.336, 0.344], [0.118, 0.198, 0.0],
    [0.113, 0.007, 0.007], [0.358, 0.004, 0.0], [0.078, 0.0, 0.0],
])
#: kernels longer than this many taps are applied by FFT (measured at 1024^2 x 3: the direct
#: convolution along the contiguous axis costs about as much as an FFT at ~25 taps)
FFT_TAPS = 25


@dataclass(frozen=True)
class DiffusionProfile:
    variances_mm2: np.ndarray  # (K,)
    weights: np.ndarray  # (K, C)

    @property
    def total_weight(self) -> np.ndarray:
        """(C,) sum of the weights: the fraction of irradiance the profile gives back."""
        return self.weights.sum(axis=0)

    def variance_mm2(self) -> np.ndarray:
        """(C,) variance of the normalized profile along one surface axis: sum w v / sum w."""
        w = self.weights
        return (w * self.variances_mm2[:, None]).sum(0) / np.maximum(w.sum(0), 1e-300)

    def scaled(self, scale: float) -> "DiffusionProfile":
        """The profile with every distance times `scale` (variances times scale^2): one global
        scattering length for a subject whose skin scatters further or less far than d'Eon and
        Luebke's measured profile."""
        if not (np.isfinite(scale) and scale > 0):
            raise FaceLightError(f"sss: the profile's scale must be a positive number (got {scale!r})")
        return DiffusionProfile(self.variances_mm2 * float(scale) ** 2, self.weights)


SKIN = DiffusionProfile(SKIN_VARIANCES_MM2, SKIN_WEIGHTS_RGB)


def gaussian_level(variance: float) -> np.ndarray:
    """A symmetric discrete kernel (odd length, sum 1) of variance close to `variance` texels^2:
    [v/2, 1 - v, v/2] up to 1/2 (exact), else the normalized sampled Gaussian (radius 4 sigma)."""
    if variance <= 0.5:
        return np.array([0.5 * variance, 1.0 - variance, 0.5 * variance])
    sigma = np.sqrt(variance)
    r = int(np.ceil(4.0 * sigma))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * x * x / variance)
    return k / k.sum()


def _kernel_variance(k: np.ndarray) -> float:
    x = np.arange(len(k)) - len(k) // 2
    return float(np.sum(k * x * x))


def _blur_last(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Linear convolution along the last axis with zero padding (symmetric kernel: self-adjoint)."""
    if len(k) == 1:
        return x * k[0]
    if len(k) > FFT_TAPS and len(k) < 2 * x.shape[-1]:
        return fftconvolve(x, k.reshape((1,) * (x.ndim - 1) + (-1,)), mode="same", axes=-1)
    return convolve1d(x, k, axis=-1, mode="constant", cval=0.0)


class _Pass:
    """One stretch-corrected 1D pass along the last axis of (C, A, B) arrays: per texel, variance
    tau (A, B) texels^2 from the ladder of kernels (module docstring). `terms` maps a ladder level
    to its weight map (A, B) for the levels some texel uses."""

    def __init__(self, tau: np.ndarray, ladder_var: np.ndarray):
        tau = np.clip(tau, 0.0, ladder_var[-1])
        m = np.clip(np.searchsorted(ladder_var, tau, side="right") - 1, 0, len(ladder_var) - 2)
        c_hi = (tau - ladder_var[m]) / (ladder_var[m + 1] - ladder_var[m])
        self.terms = {}
        for j in range(int(m.min()), int(m.max()) + 2):
            c = np.where(m == j, 1.0 - c_hi, 0.0) + np.where(m + 1 == j, c_hi, 0.0)
            if np.any(c > 0):
                self.terms[j] = c


class TextureSSS:
    """The texture-space scattering operator S for maps of shape (H, W[, C]).

    `apply(x)` = S x, `adjoint(y)` = S^T y (so <S x, y> = <x, S^T y>), `as_linear_operator(C)` a
    scipy LinearOperator on flattened (H, W, C) maps. C must match the profile's channels (3 for
    skin) or be 1 with a one-channel profile.
    """

    def __init__(self, stretch, mask=None, profile: DiffusionProfile = SKIN, enabled: bool = True,
                 level_ratio: float = 2.0):
        st = np.asarray(stretch, dtype=np.float64)
        if st.ndim != 3 or st.shape[-1] != 2:
            raise FaceLightError(f"sss: stretch must be (H, W, 2) mm per texel along u, v (got {st.shape})")
        H, W = st.shape[:2]
        self.shape = (H, W)
        self.mask = np.ones((H, W)) if mask is None else np.clip(np.asarray(mask, dtype=np.float64), 0.0, 1.0)
        if self.mask.shape != (H, W):
            raise FaceLightError(f"sss: mask is {self.mask.shape}, stretch {st.shape[:2]}")
        inside = self.mask > 0
        if np.any(inside & ~(np.all(np.isfinite(st), -1) & np.all(st > 0, -1))):
            raise FaceLightError("sss: stretch must be finite and > 0 inside the mask")
        if not level_ratio > 1.0:
            raise FaceLightError(f"sss: level_ratio must be > 1 (got {level_ratio})")
        st = np.where(np.isfinite(st) & (st > 0), st, 1.0)
        self.profile = profile
        self.enabled = bool(enabled)
        self.weights = np.asarray(profile.weights, dtype=np.float64)
        self.stretch = st
        if not self.enabled:
            return
        # the ladder of levels: identity, then variances growing by level_ratio past the largest need
        need = profile.variances_mm2.max() / np.min(st[inside] if inside.any() else st) ** 2
        ladder, var = [np.array([1.0])], [0.0]  # level 0: the identity
        v = 0.25
        while True:
            k = gaussian_level(v)
            ladder.append(k)
            var.append(_kernel_variance(k))
            if var[-1] >= need:
                break
            v *= level_ratio
        self.ladder, self.ladder_var = ladder, np.array(var)
        self.channels = [np.flatnonzero(wk != 0) for wk in self.weights]  # channels each Gaussian feeds
        self.passes = []  # per Gaussian: (u pass on (C, H, W), v pass on (C, W, H))
        for vk in profile.variances_mm2:
            self.passes.append((_Pass(vk / st[..., 0] ** 2, self.ladder_var),
                                _Pass((vk / st[..., 1] ** 2).T, self.ladder_var)))
        # 1 / A_k(m) (transposed, (W, H), as the v passes leave it), 0 where no chart texel reaches
        self.norm_t = []
        for pu, pv in self.passes:
            a = self._v_pass(np.ascontiguousarray(self._u_pass(self.mask[None], pu).transpose(0, 2, 1)), pv)[0]
            self.norm_t.append(np.where(a > 1e-12, 1.0 / np.maximum(a, 1e-12), 0.0))
        self.mask_t = np.ascontiguousarray(self.mask.T)

    # --- the 1D passes -----------------------------------------------------------------------------
    def _u_pass(self, x, pu):
        out = np.zeros_like(x)
        for j, c in pu.terms.items():
            t = _blur_last(x, self.ladder[j])
            t *= c
            out += t
        return out

    def _v_pass(self, x_t, pv):  # on transposed (C, W, H) arrays
        return self._u_pass(x_t, pv)

    def _pass_adjoint(self, y, p):
        out = np.zeros_like(y)
        for j, c in p.terms.items():
            out += _blur_last(c * y, self.ladder[j])
        return out

    def _as_chw(self, x):
        x = np.asarray(x, dtype=np.float64)
        one = x.ndim == 2
        xc = x[None] if one else np.moveaxis(x, -1, 0)
        if xc.shape[1:] != self.shape:
            raise FaceLightError(f"sss: map is {x.shape}, the operator is for {self.shape}")
        C = xc.shape[0]
        if self.weights.shape[1] not in (C, 1):
            raise FaceLightError(f"sss: map has {C} channels, the profile {self.weights.shape[1]}")
        w = self.weights if self.weights.shape[1] == C else np.repeat(self.weights, C, axis=1)
        return np.ascontiguousarray(xc), one, w

    @staticmethod
    def _back(y, one):
        return y[0] if one else np.moveaxis(y, 0, -1)

    def apply(self, x) -> np.ndarray:
        """S x for a map (H, W) or (H, W, C)."""
        xc, one, w = self._as_chw(x)
        m = self.mask[None]
        if not self.enabled:
            return self._back(m * w.sum(0)[:, None, None] * xc, one)
        xm = m * xc
        # u passes: every Gaussian reads the same input, so each ladder level is blurred once
        # (for the channels of the Gaussians that use it)
        need = {}
        for (pu, _), ch in zip(self.passes, self.channels):
            for j in pu.terms:
                need[j] = np.union1d(need.get(j, []), ch).astype(int)
        level = {j: _blur_last(xm[ch], self.ladder[j]) for j, ch in need.items()}
        out_t = np.zeros((xc.shape[0],) + self.shape[::-1])  # accumulated transposed: (C, W, H)
        for (pu, pv), ch, nk, wk in zip(self.passes, self.channels, self.norm_t, w):
            if not len(ch):
                continue
            u = np.zeros((len(ch),) + self.shape)
            for j, c in pu.terms.items():
                rows = np.searchsorted(need[j], ch)
                u += c * level[j][rows]
            v = self._v_pass(np.ascontiguousarray(u.transpose(0, 2, 1)), pv)
            out_t[ch] += wk[ch, None, None] * nk[None] * v
        out = np.ascontiguousarray(out_t.transpose(0, 2, 1))
        out *= m
        return self._back(out, one)

    def adjoint(self, y) -> np.ndarray:
        """S^T y: the exact transpose of `apply` (the fit's gradient with respect to x)."""
        yc, one, w = self._as_chw(y)
        m = self.mask[None]
        if not self.enabled:
            return self._back(m * w.sum(0)[:, None, None] * yc, one)
        ym_t = np.ascontiguousarray((m * yc).transpose(0, 2, 1))
        acc = {}  # ladder level -> sum over Gaussians of c_kj * (v-adjoint output), (C, H, W)
        for (pu, pv), ch, nk, wk in zip(self.passes, self.channels, self.norm_t, w):
            if not len(ch):
                continue
            z = self._pass_adjoint(wk[ch, None, None] * nk[None] * ym_t[ch], pv)
            z = np.ascontiguousarray(z.transpose(0, 2, 1))
            for j, c in pu.terms.items():
                a = acc.setdefault(j, np.zeros(yc.shape))
                a[ch] += c * z
        out = np.zeros(yc.shape)
        for j, a in acc.items():
            out += _blur_last(a, self.ladder[j])
        out *= m
        return self._back(out, one)

    def as_linear_operator(self, channels: int = 3):
        """scipy.sparse.linalg.LinearOperator on maps flattened from (H, W, channels)."""
        H, W = self.shape
        shape = (H, W, channels) if channels > 1 else (H, W)
        n = H * W * channels
        return LinearOperator((n, n), matvec=lambda v: self.apply(v.reshape(shape)).ravel(),
                              rmatvec=lambda v: self.adjoint(v.reshape(shape)).ravel(), dtype=np.float64)
