"""Second stage of the light fit: refine the sphere centre and every bar against every pixel of its
reflection in the HDR mirror photos, not just four clicked corners.

The pixel model. A pixel's value is B (1 - c) + L c: c the fraction of the pixel that the bar's
reflection covers, L the bar's radiance in that view, B the background (the studio the sphere
reflects, which the bar hides where it covers the pixel; B may slope across the group). A
pixel's square (a box filter) is cut into m x m cells; each cell's four corner rays are reflected
on the sphere and met with the bar's plane, and the cell's coverage is area(cell quad ∩ rectangle)
/ area(cell quad), by polygon clipping in the bar's own (width, height) coordinates (cells wholly
inside or outside skip the clipping). That is exact for a box filter wherever the reflection maps a
cell affinely (to second order in its size), at any width of the reflection: a 1 px wide
reflection has no interior pixel at the bar's full radiance, and the model never asks for one.
In a view whose photos are blurred (a Gaussian of `blur` px, estimated per view:
`estimate_blur`) the cells of the group's whole raster are blurred by it before they are summed
into pixels (m = 2 to 4 cells per pixel, so the discrete Gaussian is a fine one).

L and B (a constant and its slope across the group) are unknowns per (view, bar) group, linear
in the model, and so is a change of the reflection's apparent width (`WIDTH_STEP`): all are
eliminated exactly for every evaluation (variable projection), so the geometry is fitted
jointly with them. Residuals are in coverage units (over the group's L at the stage-1
geometry) over the pixels' noise (`edge_sigma`, estimated from the residuals). Pixels another
bar's reflection could reach, and pixels whose cells cross the sphere's silhouette, are left
out. Corners (in their stage-1 noise), the normal prior and the sphere's outline circles stay in.

Where the outline stage contradicts a bar's corners by more than their noise allows (the corner
chi^2 grows by more than `drop_chi2` against stage 1), the stage is dropped for that bar: it keeps
its corners-only fit (solved again with the rest), and the record says so.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from ..base.batched import solve_spd_batch
from ..base.errors import FaceLightError
from ..geometry.camera import Camera
from .mirror_sphere import project_reflection, ray_sphere, reflect
from .model import Rectangle
from .solve import BarData, LightFitOptions, LightFitResult, LightModel, finish_fit, solve_fit, solve_joint

#: relative width step of the apparent-width column eliminated with the radiance: a thin
#: reflection's width says little about the bar (its yaw changes it only by cos(yaw)), and
#: whatever widens or narrows it in the photos (the blur's shape, the optics) must not be taken
#: for yaw: on 1.6 px reflections a blur model 20 % too wide yawed the bars by 20°
WIDTH_STEP = 0.02
#: the columns eliminated freely per group: background (constant and its gradient across the
#: group: the studio the sphere reflects, 0.3 % of coverage on the matrix's lit studio; the
#: gradient's columns are (1 - c) du and (1 - c) dv, as the bar hides the studio it covers: taken
#: as du and dv, the slope left 8e-4 of coverage along each reflection and moved the bars of
#: noiseless photos 2 mm at sigma 0.25 px corners, 7 mm at 0.5 px of blur), radiance, apparent width
FREE_COLUMNS = 5
#: the nuisances' columns, forward differences: the coverage with the pixels moved by SHIFT_STEP_PX,
#: the bar longer by STRETCH_STEP (relative) and turned about its normal by TURN_STEP (rad)
SHIFT_STEP_PX = 0.25
STRETCH_STEP = 0.005
TURN_STEP = 0.002
#: a view blurred by less than this (px) is taken as sharp: one cell per pixel, no blur (the
#: blur estimate of sharp renders comes out 0.04-0.06 px)
BLUR_MIN_PX = 0.1
#: a truncated Gaussian: this many sigmas
BLUR_TRUNCATE = 4.0
#: the drop rule judges corners against at least this noise (px): no photo places a corner better
#: than ~1/50 px. On exact annotations the fit's own estimate is its floor, 1e-4 px, and on the
#: Cycles sample the stage moving four bars' corners by ~5e-4 px (chi^2 21-38) dropped them
DROP_SIGMA_FLOOR_PX = 0.02


def cells_per_pixel(blur: float) -> int:
    """Cells per pixel side: 1 for a sharp view, else enough that the Gaussian spans two cells
    (2 to 4: against a 4x finer continuous blur of 1 px of a 1.6 px reflection, 2 cells left
    0.0008 of coverage, 4 cells 0.0004)."""
    return 1 if blur < BLUR_MIN_PX else int(min(4, max(2, np.ceil(2.0 / blur))))


@dataclass
class OutlineOptions:
    band_px: float = 1.5  # pixels within this of a predicted reflection (plus twice the blur) are measurements
    neighbour_margin_px: float = 1.0  # ... unless this close (plus twice the blur) to another bar's reflection
    min_pixels: int = 6  # a (view, bar) group needs this many pixels
    min_bar_pixels: float = 1.5  # ... and this much predicted coverage (pixels' worth of the bar)
    blur: float | None = None  # the photos' Gaussian blur (px) in every view; None: estimated per view
    blur_range: tuple[float, float] = (0.0, 2.0)  # the estimate's search range (px)
    blur_rounds: int = 4  # solves with the blur measured after the previous one, at most
    model_sigma: float | None = None  # the shift nuisance's prior (px); None: estimated (estimate_model_sigma)
    model_sigma_floor: float = 0.005  # px: the start of that estimate and its floor
    edge_sigma_floor: float = 1e-3  # coverage units: the pixels' noise is never taken as below this
    drop_chi2: float = 20.0  # a bar's corner chi^2 may grow by this much (its 6 dof + 4 sd) before the stage is dropped for it
    loss: str = "soft_l1"
    f_scale: float = 3.0  # noise sigmas
    max_nfev: int = 100  # per block solve
    block_sweeps: int = 0  # block sweeps before the joint solve (the corners' fit is a close start; all with joint=False)
    boundary_samples: int = 24  # per edge, for the predicted outline polygon (pixel selection only)


# --- polygon clipping -------------------------------------------------------------------------
def _polygon_area(x: np.ndarray, y: np.ndarray, count: np.ndarray | None = None) -> np.ndarray:
    """Signed shoelace area of polygons (K, M) with `count` valid vertices each (all when None)."""
    M = x.shape[1]
    idx = np.arange(M)
    if count is None:
        nxt = np.broadcast_to((idx + 1) % M, x.shape)
        valid = np.ones(x.shape, bool)
    else:
        nxt = (idx[None, :] + 1) % np.maximum(count[:, None], 1)
        valid = idx[None, :] < count[:, None]
    xn = np.take_along_axis(x, nxt, axis=1)
    yn = np.take_along_axis(y, nxt, axis=1)
    return 0.5 * np.where(valid, x * yn - xn * y, 0.0).sum(axis=1)


def _clip_half_plane(x, y, count, axis: int, sign: float, bound: float):
    """Sutherland-Hodgman: polygons (K, M) clipped to sign * coordinate <= bound; (K, M + 1)."""
    K, M = x.shape
    idx = np.arange(M)
    nxt = (idx[None, :] + 1) % np.maximum(count[:, None], 1)
    valid = idx[None, :] < count[:, None]
    xn, yn = np.take_along_axis(x, nxt, axis=1), np.take_along_axis(y, nxt, axis=1)
    v, vn = (x, xn) if axis == 0 else (y, yn)
    dc, dn = sign * v - bound, sign * vn - bound
    cin, nin = dc <= 0.0, dn <= 0.0
    keep = valid & cin
    cross = valid & (cin != nin)
    den = dc - dn
    t = np.where(cross, dc / np.where(cross, den, 1.0), 0.0)
    ix, iy = x + t * (xn - x), y + t * (yn - y)
    per_edge = keep.astype(np.int64) + cross
    start = np.cumsum(per_edge, axis=1) - per_edge
    ox, oy = np.zeros((K, M + 1)), np.zeros((K, M + 1))
    rows = np.broadcast_to(np.arange(K)[:, None], (K, M))
    ox[rows[keep], start[keep]] = x[keep]
    oy[rows[keep], start[keep]] = y[keep]
    pos = (start + keep)[cross]
    ox[rows[cross], pos] = ix[cross]
    oy[rows[cross], pos] = iy[cross]
    return ox, oy, per_edge.sum(axis=1)


def quad_rectangle_overlap(a: np.ndarray, b: np.ndarray, half_w: float, half_h: float) -> np.ndarray:
    """Area of each quadrilateral (K, 4) vertex coordinates (a, b), in either orientation,
    inside the rectangle |a| <= half_w, |b| <= half_h (exact polygon clipping)."""
    x, y = a, b
    count = np.full(a.shape[0], 4, dtype=np.int64)
    for axis, sign, bound in ((0, 1.0, half_w), (0, -1.0, half_w), (1, 1.0, half_h), (1, -1.0, half_h)):
        x, y, count = _clip_half_plane(x, y, count, axis, sign, bound)
    return np.abs(_polygon_area(x, y, count))


# --- the pixels and their model ---------------------------------------------------------------
def _boundary_3d(rect: Rectangle, n: int) -> np.ndarray:
    c = rect.corners()
    t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
    return np.concatenate([c[k] + t * (c[(k + 1) % 4] - c[k]) for k in range(4)])


def _polyline_distance(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance from points (K, 2) to a closed polyline (N, 2)."""
    ab = np.roll(poly, -1, axis=0) - poly
    t = np.einsum("knj,nj->kn", pts[:, None, :] - poly[None], ab) / np.maximum(np.einsum("nj,nj->n", ab, ab), 1e-30)
    proj = poly[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.min(np.linalg.norm(pts[:, None, :] - proj, axis=2), axis=1)


def _inside_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorized over points."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    nxt = np.roll(poly, -1, axis=0)
    x0, y0, x1, y1 = poly[None, :, 0], poly[None, :, 1], nxt[None, :, 0], nxt[None, :, 1]
    dy = np.where(y1 != y0, y1 - y0, 1e-30)
    crosses = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / dy + x0)
    return (np.count_nonzero(crosses, axis=1) % 2) == 1


def _signed_distance(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    d = _polyline_distance(pts, poly)
    return np.where(_inside_polygon(pts, poly), -d, d)


def cell_coverage(p, r, on, corners: np.ndarray, rect, width: float, height: float) -> np.ndarray:
    """Coverage of cells (n,) whose four corners (n, 4) index grid points with sphere points
    p (N, 3), reflected directions r (N, 3) and whether they met the sphere on (N,): the quad where
    the corner rays meet the bar's plane, clipped to the rectangle, over the quad's area. Cells with
    every corner inside are 1 and cells with every corner beyond one side are 0 without clipping
    (one bit per side and point, and-ed over the corners)."""
    t, R = rect
    n = R[:, 2]
    denom = r @ n
    front = on & (denom < -1e-12)  # the reflected ray meets the emitting side
    dist = ((t - p) @ n) / np.where(front, denom, -1.0)
    front &= dist > 0
    q = p + dist[:, None] * r - t
    ga, gb = q @ R[:, 0], q @ R[:, 1]
    hw, hh = 0.5 * width, 0.5 * height
    bits = ((ga > hw) | ((ga < -hw) << 1) | ((gb > hh) << 2) | ((gb < -hh) << 3)).astype(np.uint8)
    bits |= (~front).astype(np.uint8) << 4
    cb = bits[corners]
    any_bits = cb[:, 0] | cb[:, 1] | cb[:, 2] | cb[:, 3]
    all_bits = cb[:, 0] & cb[:, 1] & cb[:, 2] & cb[:, 3]
    out = np.where(any_bits == 0, 1.0, 0.0)  # every corner inside
    cut = np.flatnonzero((any_bits != 0) & ((all_bits & 15) == 0) & ((any_bits & 16) == 0))
    if cut.size:
        idx = corners[cut]
        a, b = ga[idx], gb[idx]
        whole = np.abs(_polygon_area(a, b))
        part = quad_rectangle_overlap(a, b, hw, hh)
        out[cut] = np.where(whole > 0, part / np.where(whole > 0, whole, 1.0), 0.0)
    return out


def grouped_residuals(columns: list[np.ndarray], y: np.ndarray, group: np.ndarray, G: int,
                      ridge: np.ndarray | None = None, coefficients: bool = False):
    """y minus its least-squares fit by `columns` (each (n,)) within each group (variable
    projection: each group's coefficients are eliminated exactly). `ridge` (k,): a Gaussian prior
    on each column's coefficient, as 1/variance relative to the residuals' (0: free); a tiny
    ridge keeps groups whose columns are dependent solvable. With `coefficients`, also (G, k)."""
    X = np.stack(columns)  # (k, n)
    k = X.shape[0]
    A = np.empty((G, k, k))
    b = np.empty((G, k))
    for i in range(k):
        b[:, i] = np.bincount(group, X[i] * y, G)
        for m in range(i, k):
            A[:, i, m] = A[:, m, i] = np.bincount(group, X[i] * X[m], G)
    tiny = 1e-10 * np.maximum(np.einsum("gii->g", A), 1e-300)
    A += tiny[:, None, None] * np.eye(k)
    if ridge is not None:  # (k,) or (G, k)
        r_ = np.broadcast_to(np.asarray(ridge, dtype=np.float64), (G, k))
        A[:, np.arange(k), np.arange(k)] += r_
    beta = solve_spd_batch(A, b)  # (G, k); np.linalg.solve was 72 % of the stage under load
    r = y - np.einsum("kn,nk->n", X, beta[group])
    return (r, beta) if coefficients else r


def _fit_radiance(cov: np.ndarray, y: np.ndarray, group: np.ndarray, G: int) -> np.ndarray:
    """Each group's radiance L of y = B + L c by least squares (G,)."""
    n = np.bincount(group, minlength=G).astype(np.float64)
    sc, sy = np.bincount(group, cov, G), np.bincount(group, y, G)
    scc, scy = np.bincount(group, cov * cov, G), np.bincount(group, cov * y, G)
    det = n * scc - sc * sc
    good = det > 1e-12 * np.maximum(n * scc, 1e-300)
    return np.where(good, (n * scy - sc * sy) / np.where(good, det, 1.0), 0.0)


@dataclass
class Group:
    """One bar in one view: a raster of `shape` = (H, W) pixels from pixel `origin` = (u0, v0),
    and the measured pixels in it (flat row-major `index`, values `y`)."""

    view: int
    origin: tuple[int, int]
    shape: tuple[int, int]
    index: np.ndarray
    y: np.ndarray
    scale: float = 1.0  # the group's radiance L at the stage-1 geometry (residuals' unit)
    half_length_px: float = 1.0  # half the reflection's length in the image (the nuisances' lever arm)


@dataclass
class BarPixels:
    """One bar's measured pixels in every view that shows it, group by group."""

    groups: list[Group]
    enabled: bool = True

    def __post_init__(self):
        self.refresh()

    def refresh(self) -> None:
        g = self.groups
        self.y = np.concatenate([x.y for x in g]) if g else np.zeros(0)
        self.cam = np.concatenate([np.full(x.y.size, x.view) for x in g]).astype(int) if g else np.zeros(0, int)
        self.group = np.concatenate([np.full(x.y.size, k) for k, x in enumerate(g)]).astype(int) if g else np.zeros(0, int)
        self.scale = np.array([x.scale for x in g]) if g else np.zeros(0)
        self.half_length = np.array([x.half_length_px for x in g]) if g else np.zeros(0)
        # each pixel's place in its group, from the group's centre, in tens of pixels (the
        # background gradient's columns)
        du, dv = [], []
        for x in g:
            r, c = np.divmod(x.index, x.shape[1])
            du.append((c - c.mean()) / 10.0)
            dv.append((r - r.mean()) / 10.0)
        self.du = np.concatenate(du) if g else np.zeros(0)
        self.dv = np.concatenate(dv) if g else np.zeros(0)


class _Rasters:
    """The cell grid of one bar's groups: the corner rays of every cell (made once: camera rays do
    not depend on the geometry) and which cells each group evaluates (its measured pixels' cells
    in a sharp view, its whole raster in a blurred one)."""

    def __init__(self, cameras: list[Camera], px: BarPixels, blur: np.ndarray, whole: bool = False,
                 offset=(0.0, 0.0)):
        o, d, corners, self.parts = [], [], [], []
        base = 0
        for g in px.groups:
            m = cells_per_pixel(blur[g.view])
            H, W = g.shape
            u0, v0 = g.origin
            gu, gv = np.meshgrid(u0 - 0.5 + offset[0] + np.arange(m * W + 1) / m,
                                 v0 - 0.5 + offset[1] + np.arange(m * H + 1) / m)
            ro, rd = cameras[g.view].rays(np.stack([gu.ravel(), gv.ravel()], axis=1))
            o.append(ro)
            d.append(rd)
            full = whole or m > 1
            if full:
                r, s = np.divmod(np.arange(m * H * m * W), m * W)
            else:
                r, s = np.divmod(g.index, W)
            stride = m * W + 1
            k = base + r * stride + s
            corners.append(np.stack([k, k + 1, k + 1 + stride, k + stride], axis=1))
            self.parts.append((m, full, len(k)))
            base += (m * H + 1) * stride
        self.o = np.concatenate(o) if o else np.zeros((0, 3))
        self.d = np.concatenate(d) if d else np.zeros((0, 3))
        self.corners = np.concatenate(corners) if corners else np.zeros((0, 4), int)


class OutlineEdges:
    """The outline stage's pixel model for every bar (module docstring): coverage, the
    variable-projection residuals and their noise. `blur[v]`: view v's Gaussian blur (px);
    `sigma`: the pixels' noise (coverage units); `model_sigma`: the standard deviation (px) of
    each (view, bar) group's shift nuisance, None for none. The reflections of the cell corners
    depend on the sphere centre only and are cached for the last few centres."""

    def __init__(self, cameras: list[Camera], radius: float, pixels: list[BarPixels], blur: np.ndarray,
                 sigma: float = 1.0, whole: bool = False, model_sigma: float | None = None, shifts: bool = True):
        self.cameras = cameras
        self.radius = radius
        self.pixels = pixels
        self.blur = np.asarray(blur, dtype=np.float64)
        self.sigma = float(sigma)
        self.model_sigma = model_sigma
        self.whole = whole  # every group's whole raster, even in sharp views (estimate_blur)
        self.shifts = shifts  # the moved grids of the shift nuisance (estimate_blur needs none)
        self.frozen = False  # reuse the last unfrozen evaluation's nuisance columns (LightModel.frozen)
        self._columns: dict = {}
        self.build()

    @contextlib.contextmanager
    def freeze(self):
        self.frozen = True
        try:
            yield
        finally:
            self.frozen = False

    def build(self) -> None:
        """The cell grids: at the pixels, and moved by SHIFT_STEP_PX along u and along v (the
        shift nuisance's columns)."""
        offsets = ((0.0, 0.0), (SHIFT_STEP_PX, 0.0), (0.0, SHIFT_STEP_PX)) if self.shifts else ((0.0, 0.0),)
        self.rasters = [[_Rasters(self.cameras, px, self.blur, self.whole, off) for off in offsets]
                        for px in self.pixels]
        self._cache: dict = {}
        self._columns = {}

    def reflected(self, j: int, c: np.ndarray, which: int = 0):
        """(sphere points (N, 3), reflected directions (N, 3), met the sphere (N,)) of bar j's cell
        corners (`which`: 0 at the pixels, 1 and 2 moved along u and v)."""
        key = (j, which, np.asarray(c, dtype=np.float64).tobytes())
        hit = self._cache.get(key)
        if hit is None:
            ras = self.rasters[j][which]
            t, on = ray_sphere(ras.o, ras.d, c, self.radius)
            p = ras.o + np.where(on, t, 0.0)[:, None] * ras.d
            hit = (p, reflect(ras.d, (p - c) / self.radius), on)
            if len(self._cache) >= 24 * max(len(self.pixels), 1):
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = hit
        return hit

    def fine_rasters(self, j: int, rect, c, width: float, height: float, which: int = 0) -> list[np.ndarray]:
        """Each group's cell coverage before any blur: an (m H, m W) raster, or for a sharp group
        that evaluates only its measured pixels their cells (k,)."""
        ras = self.rasters[j][which]
        cells = cell_coverage(*self.reflected(j, c, which), ras.corners, rect, width, height)
        out, start = [], 0
        for g, (m, full, n) in zip(self.pixels[j].groups, ras.parts):
            part = cells[start:start + n]
            start += n
            out.append(part.reshape(m * g.shape[0], m * g.shape[1]) if full else part)
        return out

    def coverage(self, j: int, rect, c, width: float, height: float, which: int = 0) -> np.ndarray:
        """Fraction of each measured pixel the bar's reflection covers, blur included (k,)."""
        out = []
        for g, fine, (m, full, _) in zip(self.pixels[j].groups, self.fine_rasters(j, rect, c, width, height, which),
                                         self.rasters[j][which].parts):
            out.append(_pixels_of(g, fine, m, full, self.blur[g.view]))
        return np.concatenate(out) if out else np.zeros(0)

    def projection(self, j: int, rect, c, width: float, height: float, model_sigma: float | None = None):
        """(each measured pixel's unexplained part in coverage units (k,), the groups' nuisance
        coefficients (G, 7) and their priors' lever arms): the pixels over the group's start L,
        less what a per-group background, radiance and change of apparent width (free), and a
        shift (du, dv px), a stretch and an in-plane turn of the reflection (Gaussian priors of
        `model_sigma` px at its ends; None: free) explain (`NUISANCES`)."""
        px = self.pixels[j]
        t, R = rect
        cov = self.coverage(j, rect, c, width, height)
        if self.frozen and j in self._columns:
            nuisance = self._columns[j]
        else:
            nuisance = [(self.coverage(j, rect, c, width * (1.0 + WIDTH_STEP), height) - cov) / WIDTH_STEP,
                        (self.coverage(j, rect, c, width, height, 1) - cov) / SHIFT_STEP_PX,
                        (self.coverage(j, rect, c, width, height, 2) - cov) / SHIFT_STEP_PX,
                        (self.coverage(j, rect, c, width, height * (1.0 + STRETCH_STEP)) - cov) / STRETCH_STEP,
                        (self.coverage(j, (t, _turned(R, TURN_STEP)), c, width, height) - cov) / TURN_STEP]
            if not self.frozen:
                self._columns[j] = nuisance
        cols = [np.ones_like(cov), px.du * (1.0 - cov), px.dv * (1.0 - cov), cov] + nuisance
        arm = np.stack([np.ones(len(px.groups))] * 2 + [px.half_length] * 2, axis=1)  # px per unit coefficient
        ridge = None
        if model_sigma is not None:
            ridge = np.concatenate([np.zeros((len(px.groups), FREE_COLUMNS)), arm ** 2], axis=1) \
                * (self.sigma / model_sigma) ** 2
        r, beta = grouped_residuals(cols, px.y / px.scale[px.group], px.group, len(px.groups), ridge, coefficients=True)
        return r, beta[:, FREE_COLUMNS:], arm

    def coverage_residuals(self, j: int, rect, c, width: float, height: float) -> np.ndarray:
        """The solver's residuals of bar j in coverage units: each measured pixel's unexplained part
        (`projection`), then each group's shift over its prior (scaled by sigma / model_sigma, so
        that over `sigma` it is the shift in prior sigmas)."""
        px = self.pixels[j]
        if not px.enabled or px.y.size == 0:
            return np.zeros(0)
        r, beta, arm = self.projection(j, rect, c, width, height, self.model_sigma)
        if self.model_sigma is None:
            return r
        return np.concatenate([r, (beta * arm * (self.sigma / self.model_sigma)).ravel()])

    def pixel_residuals(self, j: int, rect, c, width: float, height: float) -> np.ndarray:
        """The measured pixels' part of `coverage_residuals` (k,)."""
        px = self.pixels[j]
        if not px.enabled or px.y.size == 0:
            return np.zeros(0)
        return self.projection(j, rect, c, width, height, self.model_sigma)[0]


def _turned(R: np.ndarray, angle: float) -> np.ndarray:
    """The bar's axes turned by `angle` about its normal."""
    c, s = np.cos(angle), np.sin(angle)
    w, h = R[:, 0], R[:, 1]
    return np.column_stack([c * w + s * h, -s * w + c * h, R[:, 2]])


def _pixels_of(g: Group, fine, m: int, full: bool, blur: float) -> np.ndarray:
    """A group's measured pixels from its cells: blurred (a Gaussian of `blur` px, in cells) and
    summed m x m into pixels."""
    if not full:
        return fine
    if blur >= BLUR_MIN_PX:
        fine = gaussian_filter(fine, blur * m, mode="constant", truncate=BLUR_TRUNCATE)
    H, W = g.shape
    return fine.reshape(H, m, W, m).mean(axis=(1, 3)).ravel()[g.index]


class _BoundEdges:
    """OutlineEdges bound to the bars' sizes: the interface LightModel calls."""

    def __init__(self, edges: OutlineEdges, bars: list[BarData]):
        self.edges, self.bars = edges, bars
        self.freeze = edges.freeze

    def residuals(self, j: int, rect, c) -> np.ndarray:
        b = self.bars[j]
        return self.edges.coverage_residuals(j, rect, c, b.width, b.height) / self.edges.sigma

    def coverage_rms(self, j: int, rect, c) -> float | None:
        b = self.bars[j]
        r = self.edges.pixel_residuals(j, rect, c, b.width, b.height)
        return float(np.sqrt(np.mean(r * r))) if r.size else None


def gather_pixels(cameras: list[Camera], images: dict, center, radius: float, rects: list[Rectangle],
                  names: list[str], opts: OutlineOptions, blur: np.ndarray) -> tuple[list[BarPixels], dict]:
    """Every bar's measured pixels (module docstring): those within `band_px` (plus twice the
    view's blur) of its predicted reflection, not within reach of another bar's; each (view, bar)
    group's raster is the predicted reflection's box with that reach. Returns the pixels per bar
    and the per-(view, bar) counts."""
    groups = [[] for _ in rects]
    per_view = {}
    for ci, cam in enumerate(cameras):
        img = images.get(cam.name)
        if img is None:
            continue
        Y = img.mean(axis=2) if img.ndim == 3 else img
        if Y.shape != (cam.height, cam.width):
            raise FaceLightError(f"mirror photo of {cam.name} is {Y.shape[1]}x{Y.shape[0]}, "
                                 f"expected {cam.width}x{cam.height}")
        if not np.all(np.isfinite(Y)):
            raise FaceLightError(f"mirror photo of {cam.name} has NaN or infinite pixels")
        spread = 2.0 * blur[ci] + 0.5
        reach = opts.band_px + spread
        polys, boxes = [], []
        for rect in rects:
            uv, ok = project_reflection(cam, center, radius, _boundary_3d(rect, opts.boundary_samples))
            if not ok.all():
                polys.append(None)
                boxes.append(None)
                continue
            pad = reach + opts.neighbour_margin_px + 1.0
            lo = np.maximum(np.floor(uv.min(axis=0) - pad).astype(int), 0)
            hi = np.minimum(np.ceil(uv.max(axis=0) + pad).astype(int), [cam.width - 1, cam.height - 1])
            polys.append(uv)
            boxes.append((lo, hi))
        for s, box in enumerate(boxes):
            if box is None:
                continue
            (u0, v0), (u1, v1) = box
            vv, uu = np.mgrid[v0 : v1 + 1, u0 : u1 + 1]
            pix = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
            keep = _signed_distance(pix, polys[s]) <= reach
            for o, other in enumerate(polys):
                if o == s or other is None:
                    continue
                (a0, b0), (a1, b1) = boxes[o]
                if a0 > u1 or a1 < u0 or b0 > v1 or b1 < v0:
                    continue
                keep &= _signed_distance(pix, other) > spread + opts.neighbour_margin_px
            if keep.sum() < opts.min_pixels:
                continue
            pix = pix[keep].astype(int)
            # the raster holds the whole predicted reflection with its reach, not only the measured
            # pixels: in a blurred view the light of a part left out (near another bar) still
            # spreads into the measured ones
            W, H = u1 - u0 + 1, v1 - v0 + 1
            index = (pix[:, 1] - v0) * W + (pix[:, 0] - u0)
            ends, _ = project_reflection(cam, center, radius, rects[s].center + np.outer(
                [-0.5, 0.5], rects[s].height * rects[s].height_axis))
            groups[s].append(Group(ci, (int(u0), int(v0)), (int(H), int(W)), index,
                                   Y[pix[:, 1], pix[:, 0]].astype(np.float64),
                                   half_length_px=max(0.5 * float(np.linalg.norm(ends[1] - ends[0])), 1.0)))
            per_view[(cam.name, names[s])] = int(len(pix))
    return [BarPixels(g) for g in groups], per_view


def _prepare_groups(edges: OutlineEdges, bars: list[BarData], c, opts: OutlineOptions) -> None:
    """Drop the measured pixels whose cells cross the sphere's silhouette and the groups that show
    too little of their bar at the start geometry; set each group's radiance scale L there."""
    for j, bar in enumerate(bars):
        px = edges.pixels[j]
        if not px.groups:
            continue
        rect = (bar.t0, bar.R0)
        cov = edges.coverage(j, rect, c, bar.width, bar.height)
        _, _, on = edges.reflected(j, c)
        ras = edges.rasters[j][0]
        cell_on = on[ras.corners].all(axis=1)
        kept, start, pos = [], 0, 0
        for g, (m, full, n) in zip(px.groups, ras.parts):
            ok = cell_on[start:start + n]
            start += n
            if full:
                H, W = g.shape
                ok = ok.reshape(H, m, W, m).all(axis=(1, 3)).ravel()[g.index]
            k = g.y.size
            cg, yg = cov[pos:pos + k], g.y
            pos += k
            L = _fit_radiance(cg[ok], yg[ok], np.zeros(int(ok.sum()), int), 1)[0] if ok.any() else 0.0
            if L > 0 and cg[ok].sum() >= opts.min_bar_pixels and ok.sum() >= opts.min_pixels:
                kept.append(Group(g.view, g.origin, g.shape, g.index[ok], g.y[ok], float(L), g.half_length_px))
        edges.pixels[j] = BarPixels(kept)
    edges.build()


def estimate_edge_sigma(edges: OutlineEdges, bars: list[BarData], P: np.ndarray, c, floor: float) -> float:
    """The pixels' noise in coverage units: 1.4826 x the median absolute residual, corrected for
    the fitted degrees of freedom (6 per bar, 9 per group), floored."""
    r, dof = [], 0
    for j, bar in enumerate(bars):
        res = edges.pixel_residuals(j, LightModel.rect(bar, P[j]), c, bar.width, bar.height)
        if res.size:
            r.append(res)
            dof += 6 + 9 * len(edges.pixels[j].groups)
    if not r:
        return floor
    r = np.concatenate(r)
    if r.size <= dof + 4:
        return max(float(np.sqrt(np.mean(r * r))), floor)
    return max(1.4826 * float(np.median(np.abs(r))) * np.sqrt(r.size / (r.size - dof)), floor)


def estimate_model_sigma(edges: OutlineEdges, bars: list[BarData], P: np.ndarray, c, floor: float) -> float:
    """How far, in px, each (view, bar) group's reflection sits from where the geometry puts it
    when it may move, stretch and turn freely (the nuisances' coefficients times their lever arms
    at the reflection's ends): 1.4826 x their median absolute value over every group, floored. It
    is what the photos and the model disagree by per view and bar beyond pixel noise (render or
    optics errors, calibration), and the nuisances' prior: a bar's pitch and yaw move its ends
    between views by only ~0.002 px per degree (parallax over a few mm of sphere), so errors of
    that size must not be taken for them."""
    moves = []
    for j, bar in enumerate(bars):
        px = edges.pixels[j]
        if px.enabled and px.y.size:
            _, beta, arm = edges.projection(j, LightModel.rect(bar, P[j]), c, bar.width, bar.height)
            moves.append((beta * arm).ravel())
    if not moves:
        return floor
    return max(1.4826 * float(np.median(np.abs(np.concatenate(moves)))), floor)


def estimate_blur(cameras, radius, pixels: list[BarPixels], bars: list[BarData], P: np.ndarray, c, views,
                  opts: OutlineOptions) -> np.ndarray:
    """Per view, the Gaussian blur (px) that best explains the view's pixels at the given geometry.
    Every group's whole raster at 4 cells per pixel is made once; each trial blur only filters
    and sums it. At a geometry off by a fraction of a pixel more blur would explain the
    misalignment too, so each group may shift by (du, dv), linearized (the blurred raster's
    gradient) and eliminated with the radiance, background (and its gradient, hidden where the
    bar covers) and width (grouped_residuals): what is left to the blur is the edges' profile. A
    golden-section search over `blur_range`, every view's at once (a view's cost, the median over its groups of their
    mean squared residual, depends on its own blur only)."""
    views = np.asarray(list(views), dtype=int)
    fine_blur = np.full(len(cameras), 0.25)  # 4 cells per pixel in every view
    est = OutlineEdges(cameras, radius, [BarPixels(list(px.groups)) for px in pixels], fine_blur, whole=True,
                       shifts=False)
    fine = []
    for j, bar in enumerate(bars):
        rect = LightModel.rect(bar, P[j])
        fine.append((est.fine_rasters(j, rect, c, bar.width, bar.height),
                     est.fine_rasters(j, rect, c, bar.width * (1.0 + WIDTH_STEP), bar.height)))

    def costs(values):
        blur = np.zeros(len(cameras))
        blur[views] = values
        per_group = [[] for _ in cameras]  # each group's mean squared residual, by view
        for j, (sharp, wide) in enumerate(fine):
            px = est.pixels[j]
            if not px.groups:
                continue
            cols = [[] for _ in range(4)]
            for g, f0, f1 in zip(px.groups, sharp, wide):
                b = blur[g.view] * 4
                f0b = gaussian_filter(f0, b, mode="constant", truncate=BLUR_TRUNCATE) if b > 0 else f0
                f1b = gaussian_filter(f1, b, mode="constant", truncate=BLUR_TRUNCATE) if b > 0 else f1
                gv, gu = np.gradient(f0b, 0.25)
                H, W = g.shape
                to_px = lambda a: a.reshape(H, 4, W, 4).mean(axis=(1, 3)).ravel()[g.index]  # noqa: E731
                cov = to_px(f0b)
                for k, col in enumerate((cov, (to_px(f1b) - cov) / WIDTH_STEP, to_px(gu), to_px(gv))):
                    cols[k].append(col)
            cols = [np.concatenate(k) for k in cols]
            res = grouped_residuals([np.ones_like(px.y), px.du * (1.0 - cols[0]), px.dv * (1.0 - cols[0])] + cols,
                                    px.y, px.group, len(px.groups))
            res = res / px.scale[px.group]
            ms = np.bincount(px.group, res * res, len(px.groups)) / np.bincount(px.group, minlength=len(px.groups))
            for g, m in zip(px.groups, ms):
                per_group[g.view].append(m)
        # the median over a view's groups: one bar's reflection that the geometry misses (a
        # mis-annotated bar, until the stage drops it) must not pass for blur
        return np.array([np.median(per_group[v]) if per_group[v] else 0.0 for v in views])

    g = (np.sqrt(5.0) - 1.0) / 2.0
    a = np.full(views.size, float(opts.blur_range[0]))
    b = np.full(views.size, float(opts.blur_range[1]))
    x1, x2 = b - g * (b - a), a + g * (b - a)
    f1, f2 = costs(x1), costs(x2)
    for _ in range(16):  # (hi - lo) x 0.618^16 < 0.005 px
        left = f1 <= f2  # the minimum lies in [a, x2]
        b = np.where(left, x2, b)
        a = np.where(left, a, x1)
        x1n = np.where(left, b - g * (b - a), x2)
        x2n = np.where(left, x1, a + g * (b - a))
        new = np.where(left, x1n, x2n)  # the one point each view has not evaluated yet
        fn = costs(new)
        f1, f2 = np.where(left, fn, f2), np.where(left, f1, fn)
        x1, x2 = x1n, x2n
    out = np.zeros(len(cameras))
    out[views] = np.where(f1 <= f2, x1, x2)
    return np.where(out < BLUR_MIN_PX, 0.0, out)


def _corner_chi2(model: LightModel, j: int, p: np.ndarray, c: np.ndarray, sigma: float) -> float:
    r = model.corner_residuals(j, p, c)
    return float(r @ r) / (sigma * sigma)


def refine_with_outlines(first: LightFitResult, cameras: list[Camera], images: dict, radius: float,
                         circles: dict, options: OutlineOptions | None = None,
                         fit_options: LightFitOptions | None = None) -> LightFitResult:
    """Refine a corner-based fit (stage 1) against the reflections in `images` (camera name ->
    HDR mirror photo (H, W[, 3])); see the module docstring."""
    opts = options or OutlineOptions()
    fopts = fit_options or LightFitOptions()
    t0 = time.perf_counter()
    names = list(first.rectangles)
    rects0 = [first.rectangles[n] for n in names]
    c0 = first.sphere_center.copy()
    views = sorted({ci for ci, cam in enumerate(cameras) if cam.name in images})
    obs = first.observations
    index_of = {n: i for i, n in enumerate(first.bar_names)}
    bars = []
    for name, rect in zip(names, rects0):
        sel = obs.bar == index_of[name]
        bars.append(BarData(name, rect.width, rect.height, rect.rotation, rect.center, obs.cam[sel], obs.corner[sel],
                            obs.uv[sel]))
    P0 = np.array([np.concatenate([b.t0, np.zeros(3)]) for b in bars])

    def measured(blur):
        pixels, per_view = gather_pixels(cameras, images, c0, radius, rects0, names, opts, blur)
        if not per_view:
            raise FaceLightError("no bar reflection found in the mirror photos where the corners put them")
        edges = OutlineEdges(cameras, radius, pixels, blur)
        _prepare_groups(edges, bars, c0, opts)
        return edges, per_view

    aim = first.aim_point
    solve_opts = LightFitOptions(**{**fopts.__dict__, "loss": opts.loss, "f_scale": opts.f_scale,
                                    "max_nfev": opts.max_nfev})
    if fopts.joint:
        solve_opts.outer_iterations = opts.block_sweeps
    given = opts.blur is not None
    blur = np.full(len(cameras), float(opts.blur or 0.0))
    record = {"blur_source": "given" if given else "estimated per view", "blur_rounds": []}
    evals = outer = 0
    sharp = None  # the first round's solve (blur 0), kept in case the rounds do not settle
    settled = given
    for _ in range(1 if given else opts.blur_rounds):
        # every round from the stage-1 geometry: the pixels, their noise and the solve
        edges, per_view = measured(blur)
        edges.model_sigma = opts.model_sigma or opts.model_sigma_floor  # aligned first, then measured
        edges.sigma = estimate_edge_sigma(edges, bars, P0, c0, opts.edge_sigma_floor)
        model = LightModel(cameras, radius, bars, circles if fopts.fit_sphere else {}, aim,
                           fopts.prior_sigma_rad if aim is not None else None,
                           first.corner_sigma_px or fopts.corner_sigma_start_px, fopts.circle_weight,
                           edges=_BoundEdges(edges, bars))
        c, P, e1, o1, messages, converged = solve_fit(model, c0, P0, fopts.fit_sphere, solve_opts)
        c, P, e1, o1, messages, converged = _adapt_edge_sigma(model, edges, bars, c, P, fopts.fit_sphere, solve_opts,
                                                              e1, o1, messages, converged, opts)
        evals, outer = evals + e1, outer + o1
        if given:
            break
        # the blur that best explains the pixels at this geometry; another round with it when it
        # differs by more than 0.05 px (measured after a solve: at the stage-1 geometry more
        # blur would explain the misalignment too)
        tt = time.perf_counter()
        found = estimate_blur(cameras, radius, edges.pixels, bars, P, c, views, opts)
        record["blur_rounds"].append({"blur_px": {cameras[v].name: float(blur[v]) for v in views},
                                      "found_px": {cameras[v].name: float(found[v]) for v in views},
                                      "seconds": time.perf_counter() - tt})
        if sharp is None:
            sharp = (blur.copy(), edges, per_view, model, c, P, messages, converged)
        if np.max(np.abs(found[views] - blur[views])) < 0.05 or any(
                np.max(np.abs(found[views] - np.array(list(r["blur_px"].values())))) < 0.05
                for r in record["blur_rounds"][:-1]):  # settled, or back to a blur already solved with
            settled = True
            break
        blur = found
    if not settled and sharp is not None:
        # the blur chased the geometry's error round after round (on 36 px spheres with 30 mm
        # stage-1 corners: 0.17 -> 0.16 -> 0.42 -> 0 px, and the last-bit differences between
        # two CPUs' BLAS turned that into a sphere 1.5 or 6.8 mm off): these pixels cannot tell
        # blur from misalignment, so the stage keeps its first, sharp solve
        blur, edges, per_view, model, c, P, messages, converged = sharp
        record["blur_settled"] = False
        record["blur_decision"] = (f"the blur did not settle in {len(record['blur_rounds'])} rounds: the pixels "
                                   "cannot tell blur from the geometry's error; solved as sharp")
        messages = messages + [record["blur_decision"]]
    else:
        record["blur_settled"] = True
    c, P, evals, outer, messages, converged, dropped = _drop_contradicted(model, edges, bars, c, P, first, fopts,
                                                                          solve_opts, evals, outer, messages,
                                                                          converged, opts)
    record.update({"blur_px": {cameras[v].name: float(blur[v]) for v in views},
                   "edge_sigma": edges.sigma, "model_sigma_px": edges.model_sigma, "dropped": dropped})
    slot_of_bar = {index_of[n]: j for j, n in enumerate(names)}
    out = finish_fit(model, c, P, fopts.fit_sphere, solve_opts, first, obs, first.bar_names, slot_of_bar, evals,
                     outer, messages, t0, "outlines", first.image_radius_px, first.skipped_bars, converged,
                     first.corner_sigma_source, first.aim_source)
    out.edge_points = {f"{cam}/{bar}": n for (cam, bar), n in per_view.items()}
    out.outline = record
    return out


def _adapt_edge_sigma(model, edges, bars, c, P, fit_sphere, solve_opts, evals, outer, messages, converged, opts):
    """Re-weigh by the pixels' noise and the groups' free shifts the fit's own residuals show, and
    solve again (joint, warm) until both estimates settle within a factor 1.5 (as
    lights.solve.adapt_corner_sigma)."""
    for _ in range(5):
        est = estimate_edge_sigma(edges, bars, P, c, opts.edge_sigma_floor)
        shift = opts.model_sigma or estimate_model_sigma(edges, bars, P, c, opts.model_sigma_floor)
        if abs(np.log(est / edges.sigma)) < np.log(1.5) and abs(np.log(shift / edges.model_sigma)) < np.log(1.5):
            break
        edges.sigma, edges.model_sigma = est, shift
        c, P, e2, it2, m2, converged = solve_joint(model, c, P, fit_sphere, solve_opts)
        evals, outer = evals + e2, outer + it2
        messages = [m for m in messages if not m.startswith("joint solve")] + m2 + (
            [f"joint solve converged in {it2} iterations, re-weighted by the pixels' noise"] if converged else [])
    return c, P, evals, outer, messages, converged


def _drop_contradicted(model, edges, bars, c, P, first, fopts, solve_opts, evals, outer, messages, converged, opts):
    """Bars whose corners the outline stage contradicts (module docstring) keep their corners-only
    fit; the rest is solved again with those bars' pixels left out. Returns the solver's tuple
    and {bar: why}."""
    sigma = max(first.corner_sigma_px or fopts.corner_sigma_start_px, DROP_SIGMA_FLOOR_PX)
    c1 = first.sphere_center
    dropped = {}
    for j, bar in enumerate(bars):
        if not bar.corner_uv.shape[0] or not edges.pixels[j].y.size:
            continue
        before = _corner_chi2(model, j, np.concatenate([bar.t0, np.zeros(3)]), c1, sigma)
        after = _corner_chi2(model, j, P[j], c, sigma)
        if after - before > opts.drop_chi2:
            dropped[bar.name] = {"corner_chi2_stage1": before, "corner_chi2_outlines": after,
                                 "reason": f"the outline fit raised the corners' chi^2 by {after - before:.1f} "
                                           f"(> {opts.drop_chi2:g}) at a corner noise of {sigma:.3g} px"}
            edges.pixels[j].enabled = False
            P[j] = np.concatenate([bar.t0, np.zeros(3)])
    if dropped:
        c, P, e2, it2, m2, converged = solve_joint(model, c, P, fopts.fit_sphere, solve_opts)
        evals, outer = evals + e2, outer + it2
        messages = [m for m in messages if not m.startswith("joint solve")] + m2 + (
            [f"joint solve converged in {it2} iterations without the dropped bars' pixels"] if converged else [])
    return c, P, evals, outer, messages, converged, dropped
