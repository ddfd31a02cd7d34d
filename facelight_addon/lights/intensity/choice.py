"""Each bar's intensities from the two calibrations (`combine_calibrations`): which bars the face
frames can calibrate, (a) and (b) weighted by their uncertainties or (a) alone, with the reason;
`calibrate_intensities` from data in memory and `calibrate_capture` for a loaded capture."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from ...base.errors import FaceLightError
from ...io.exr import read_exr
from ...io.obj import load_obj
from ..decisions import Decided, LightDecision, decision_ids
from ..envmap import default_camera
from ..model import Lights
from .calibration import DEFAULT_POINTS, IntensityCalibration, apply_to_lights, compare
from .face_model import FaceFitOptions, FaceView
from .faces import calibrate_from_faces
from .mirror import calibrate_from_mirror, mirror_uncertainty

#: a bar whose two calibrations disagree by more than this (relative, after the common scale)
#: takes the mirror's: one of them is wrong there, and (a) measures each bar directly
DISAGREEMENT_LIMIT = 0.15


def _lit(bars_on, names) -> set:
    return set(names) if bars_on == "all" else set(bars_on)


def identifiable_bars(frames: Sequence[tuple[str, object]], names: Sequence[str]):
    """Which bars the face frames can calibrate, and with which frames.

    A frame that lights a strict subset of the bars separates them from the rest; a bar lit only
    where every bar is lit (the all-on frame) is tied to all the others: the face photos see only
    their sum, and calibration (b) would have to split it by shading alone (on a capture with 4 of
    12 pairs in frames that split was -93 % ... +400 % off). Returns (identifiable bar names, the
    frames whose bars are all identifiable: those (b) uses, the frames it leaves out)."""
    every = set(names)
    ident = set()
    for _, on in frames:
        lit = _lit(on, names)
        if lit != every:
            ident |= lit
    used = [(f, on) for f, on in frames if _lit(on, names) <= ident]
    left = [f for f, on in frames if not _lit(on, names) <= ident]
    return ident, used, left


@dataclass
class IntensityReport:
    """Both calibrations of a capture, their per-bar disagreement (%), what each bar took and why
    (`choices`), the warnings a user must see, and the lights carrying the result. `chosen`:
    "mirror" when no bar took the faces' calibration, else "per bar" (see `choices`)."""

    mirror: IntensityCalibration
    faces: IntensityCalibration | None
    disagreement: dict
    lights: Lights
    chosen: str
    choices: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    decisions: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"chosen": self.chosen, "mirror": self.mirror.to_dict(),
                "faces": self.faces.to_dict() if self.faces is not None else None,
                "disagreement_percent": {k: v["percent"] for k, v in self.disagreement.items()},
                "per_bar": self.choices, "warnings": list(self.warnings), "decisions": list(self.decisions),
                "decision_ids": decision_ids(self.decisions)}


def _polarizer_axes(capture, lights: Lights, names):
    axes = []
    for name in names:
        try:
            kind = capture.bar(name).polarizer_axis
        except FaceLightError:
            kind = None
        rect = lights.bar(name).rect
        axes.append(rect.width_axis if kind == "width" else rect.height_axis if kind == "height" else None)
    return axes


def _subset(calib: IntensityCalibration, keep: Sequence[str]) -> IntensityCalibration:
    idx = [calib.index(n) for n in keep]
    return IntensityCalibration(calib.method, list(keep), calib.positions[idx], calib.intensities[idx],
                                calib.seen[idx], dict(calib.diagnostics), calib.success, calib.message)


def combine_calibrations(mirror: IntensityCalibration, mirror_sigma: np.ndarray, faces: IntensityCalibration | None,
                         identifiable: set, limit: float = DISAGREEMENT_LIMIT):
    """Each bar's intensities from the two calibrations (the decision is recorded per bar):
    - not identifiable from the face frames (identifiable_bars), or unseen by them: (a);
    - (a) and (b) disagree by more than `limit` after (b)'s scale: (a), with a warning. The scale
      (one per channel and per scale component of (b): the faces see intensities only up to the
      albedo's scale, and nothing ties bars of different components) is refitted without such
      bars, twice, so a wild one cannot move the others;
    - otherwise both, weighted by their uncertainties, jointly over those bars: the log totals x
      minimize (x - a)^T W_a (x - a) + (x - b)^T W_b (x - b), W_a = diag(1 / sigma_a^2) with (a)'s
      spread over views (`mirror_sigma`), W_b the pseudo-inverse of (b)'s relative covariance
      from the photos' noise (diagnostics["bar_covariance_relative"]) without each component's
      scale direction (only the reference sets those). A pair lit only together is tied in (b): its
      split is weakly seen, its sum well, and the joint weighting keeps the sum from (b) and the
      split from (a). Along the bar the points keep (a)'s profile (the mirror images the bar's
      radiance along its length; the faces' profile is their shading's, which interreflection
      and subsurface light skew), scaled to the combined totals.
    Returns (the combined calibration, per-bar records, warnings)."""
    names = list(mirror.names)
    inten = mirror.intensities.copy()
    choices, warnings = {}, []
    Ta = mirror.totals()
    use, keep, unmeasured = {}, [], {}
    if faces is not None:
        fi = {n: faces.index(n) for n in faces.names}
        Tb = {n: faces.totals()[fi[n]] for n in fi}
        cand = [n for n in names if n in fi and n in identifiable and faces.seen[fi[n]].all()
                and mirror.seen[mirror.index(n)].all() and np.all(Ta[mirror.index(n)] > 0) and np.all(Tb[n] > 0)]
        sig_rel = np.asarray(faces.diagnostics.get("bar_sigma_relative", np.zeros(len(faces.names))), dtype=float)
        unmeasured = {n: float(sig_rel[fi[n]]) for n in cand if not sig_rel[fi[n]] <= limit}
        cand = [n for n in cand if n not in unmeasured]
        groups = faces.diagnostics.get("scale_components") or [list(faces.names)]
        comp = {n: k for k, g in enumerate(groups) for n in g}
        for k in range(len(groups)):  # each scale component's own scale, from its bars that agree
            members = [n for n in cand if comp.get(n) == k]
            agree, d, scale = list(members), {}, np.ones(3)
            for _ in range(3):
                if not agree:
                    break
                scale = (np.sum([Ta[mirror.index(n)] for n in agree], axis=0)
                         / np.maximum(np.sum([Tb[n] for n in agree], axis=0), 1e-300))
                d = {n: float(np.mean(Tb[n] * scale) / np.mean(Ta[mirror.index(n)]) - 1.0) for n in members}
                agree = [n for n in members if abs(d[n]) <= limit]
            use.update({n: (d[n], scale) for n in members})
            keep += agree
    weights = {}
    if keep:
        ia = [mirror.index(n) for n in keep]
        ib = [faces.index(n) for n in keep]
        xa = np.log(Ta[ia].mean(axis=1))
        xb = np.log(np.array([(Tb[n] * use[n][1]).mean() for n in keep]))
        Wa = np.diag(1.0 / np.maximum(np.asarray(mirror_sigma, dtype=np.float64)[ia], 1e-6) ** 2)
        cov_b = np.asarray(faces.diagnostics.get("bar_covariance_relative"), dtype=np.float64)
        k = len(keep)
        if cov_b.ndim == 2 and cov_b.shape[0] == len(faces.names) and np.all(np.isfinite(cov_b[np.ix_(ib, ib)])):
            Pm = np.eye(k)  # without each component's scale (only the reference sets those)
            for g in {comp.get(n) for n in keep}:
                e = np.array([1.0 if comp.get(n) == g else 0.0 for n in keep])
                Pm = Pm - np.outer(e, e) / e.sum()
            Wb = Pm @ np.linalg.pinv(Pm @ cov_b[np.ix_(ib, ib)] @ Pm, rcond=1e-10, hermitian=True) @ Pm
        else:  # the photos measured no ratio between these bars (no sample usable in two frames)
            Wb = np.zeros((k, k))
        M = Wa + Wb
        x = np.linalg.solve(M, Wa @ xa + Wb @ xb)
        share = 1.0 - np.diag(np.linalg.solve(M, Wa))  # how much of each bar's estimate is (b)'s
        for n, xi, xbi, sh in zip(keep, x, xb, share):
            weights[n] = (float(np.exp(xi - xbi)), float(np.clip(sh, 0.0, 1.0)))
    for b, n in enumerate(names):
        rec = {"mirror_total": float(Ta[b].mean()), "mirror_sigma_relative": float(mirror_sigma[b])}
        if n not in use:
            why = ("not identifiable from the face frames (lit only where every bar is lit)" if faces is not None
                   and n not in identifiable else "no face calibration" if faces is None
                   else f"the face frames measure it only to ±{100 * unmeasured[n]:.0f} % (limit {100 * limit:g} %): "
                        "too few samples lit in two or more frames" if n in unmeasured
                   else "the face frames see too little of it")
            rec.update({"source": "mirror", "reason": why})
            choices[n] = rec
            continue
        dis, scale = use[n]
        j = faces.index(n)
        sig_b = faces.diagnostics.get("bar_sigma_relative")
        rec.update({"faces_total": float((Tb[n] * scale).mean()), "disagreement_percent": 100.0 * dis,
                    "faces_sigma_relative": float(np.asarray(sig_b)[j]) if sig_b is not None else None})
        if n not in weights:
            rec.update({"source": "mirror",
                        "reason": f"the mirror and face calibrations disagree by {100 * dis:+.1f} % "
                                  f"(limit {100 * limit:g} %)"})
            warnings.append(f"{n}: the mirror and face calibrations disagree by {100 * dis:+.1f} % (limit "
                            f"{100 * limit:g} %): it keeps the mirror's intensities; check its face frames and "
                            "geometry")
            choices[n] = rec
            continue
        factor, fb = weights[n]
        # the joint totals (per channel), along the bar the mirror's profile: the sphere images the
        # bar's radiance along its length directly, the faces see it through their shading only (on
        # a Cycles principled-sss capture their 10-point profiles ran from 0 to 1.7x a uniform bar's,
        # interreflection and subsurface light read as light from one end)
        total = (faces.intensities[j] * scale * factor).sum(axis=0)
        inten[b] = mirror.intensities[b] * (total / np.maximum(mirror.intensities[b].sum(axis=0), 1e-300))
        rec.update({"source": "faces" if fb >= 0.99 else "mirror" if fb <= 0.01 else "combined",
                    "faces_weight": fb, "total": float(inten[b].sum(axis=0).mean()),
                    "reason": f"both, by their uncertainties (the faces' share {fb:.2f})"})
        choices[n] = rec
    if unmeasured:
        warnings.append(f"{len(unmeasured)} bar(s) are measured by the face frames only to worse than "
                        f"±{100 * limit:g} % (too few samples lit in two or more frames): they keep the mirror's "
                        f"intensities ({', '.join(sorted(unmeasured))})")
    out = IntensityCalibration("combined", names, mirror.positions.copy(), inten, mirror.seen.copy(),
                               {"per_bar": choices}, True, "")
    return out, choices, warnings


def calibrate_intensities(lights: Lights, mirror_views: Sequence, plain_views: Sequence, frames: Sequence,
                          face_views_of=None, mesh_of=None, polarizer_axes_of=None,
                          points_per_bar: int = DEFAULT_POINTS, faces: bool = True,
                          options: FaceFitOptions | None = None, reflectance=1.0,
                          disagreement_limit: float = DISAGREEMENT_LIMIT,
                          blur_px: Mapping[str, float] | None = None) -> IntensityReport:
    """Both calibrations and each bar's choice between them (combine_calibrations), from data in
    memory: `mirror_views` [(camera, mirror photo)] for (a), `plain_views` the same for every
    unpolarized view ((a)'s uncertainty), `frames` [(frame name, bars on or "all")] photographed by
    the cross-polarized cameras, `face_views_of(frame names)` -> [FaceView] of those cameras,
    `mesh_of()` -> the face mesh, `polarizer_axes_of(bar names)` -> each bar's polarizer axis
    (world) or None (the callables are called only when calibration (b) runs); `blur_px` the mirror
    photos' blur per camera (calibrate_from_mirror)."""
    names = [b.name for b in lights.bars]
    rects = [b.rect for b in lights.bars]
    mirror = calibrate_from_mirror([c for c, _ in mirror_views], [i for _, i in mirror_views], names, rects,
                                   lights.sphere_center, lights.sphere_radius, points_per_bar, reflectance,
                                   blur_px=blur_px)
    known = {mirror_views[0][0].name: (mirror_views[0][1], mirror)} if len(mirror_views) == 1 else None
    sigma_a, per_view = mirror_uncertainty([c for c, _ in plain_views], [i for _, i in plain_views], names, rects,
                                           lights.sphere_center, lights.sphere_radius, points_per_bar, reflectance,
                                           blur_px=blur_px, known=known)
    mirror.diagnostics["bar_sigma_relative"] = sigma_a
    mirror.diagnostics["per_view_totals"] = per_view
    face, decisions = None, []
    ident, used, left = identifiable_bars(frames, names)
    if faces and face_views_of is not None and used:
        keep = [n for n in names if n in ident]
        if left:
            decisions.append(Decided(LightDecision.FACE_FRAMES_LEFT_OUT,
                                     f"face calibration (b) without frame(s) {', '.join(left)}: they light bars no "
                                     f"other frame separates ({len(names) - len(keep)} bars keep the mirror's "
                                     "intensities)"))
        opt = options or FaceFitOptions(points_per_bar=points_per_bar)
        face = calibrate_from_faces(mesh_of(), face_views_of([f for f, _ in used]), used, keep,
                                    [lights.bar(n).rect for n in keep], reference=_subset(mirror, keep), options=opt,
                                    polarizer_axes=polarizer_axes_of(keep) if polarizer_axes_of else None)
    elif faces and face_views_of is not None and frames:
        decisions.append(Decided(LightDecision.FACE_CALIBRATION_SKIPPED,
                                 "face calibration (b) skipped: no face frame lights a subset of the bars"))
    final, choices, warnings = combine_calibrations(mirror, sigma_a, face, ident, disagreement_limit)
    if face is not None:
        unident = [n for n in names if choices[n]["reason"].startswith("not identifiable")]
        if unident:
            warnings.append(f"{len(unident)} bar(s) are lit only where every bar is lit, so the face frames cannot "
                            f"calibrate them: they keep the mirror's intensities ({', '.join(unident[:8])}"
                            + (", ..." if len(unident) > 8 else "") + ")")
    disagreement = compare(_subset(mirror, face.names), face) if face is not None else {}
    chosen = "per bar" if any(c["source"] != "mirror" for c in choices.values()) else "mirror"
    return IntensityReport(mirror, face, disagreement, apply_to_lights(lights, final), chosen, choices, warnings,
                           decisions)


def calibrate_capture(capture, lights: Lights, points_per_bar: int = DEFAULT_POINTS,
                      mirror_cameras="frontal", faces: bool = True, options: FaceFitOptions | None = None,
                      reflectance=1.0, disagreement_limit: float = DISAGREEMENT_LIMIT,
                      mirror_images: Mapping | None = None,
                      blur_px: Mapping[str, float] | None = None) -> IntensityReport:
    """`calibrate_intensities` for a loaded capture (capture.load_capture) and reconstructed bars.

    mirror_cameras: "frontal" (the paper: the most frontal unpolarized camera), "all" (every
    unpolarized camera with a mirror photo, averaged) or a list of camera names; every
    unpolarized camera's photo measures (a)'s uncertainty. The face calibration uses the
    cross-polarized cameras and the frames that light only identifiable bars
    (identifiable_bars), for those bars only; it is skipped when there are none.
    `mirror_images`: camera name -> mirror photo already read (else read from the capture);
    `blur_px`: camera name -> the mirror photos' blur (the outline stage's estimate).
    """

    ms = capture.mirror_sphere
    if ms is None or not ms.images:
        raise FaceLightError("the capture has no mirror-sphere photos", "capture.json: mirror_sphere")
    with_photo = [c for c in capture.cameras if c.name in ms.images and not c.cross_polarized]
    if not with_photo:
        raise FaceLightError("no unpolarized camera has a mirror-sphere photo", "capture.json: mirror_sphere.images")
    if mirror_cameras == "frontal":
        cams = [default_camera(with_photo, lights.sphere_center)]
    elif mirror_cameras == "all":
        cams = with_photo
    else:
        cams = [capture.camera(n) for n in mirror_cameras]
        for c in cams:
            if c.name not in ms.images:
                raise FaceLightError(f"camera {c.name!r} has no mirror photo", "capture.json: mirror_sphere.images")
    cache = dict(mirror_images or {})

    def photo(cam):
        if cam.name not in cache:
            cache[cam.name] = read_exr(capture.path(ms.images[cam.name]))
        return cache[cam.name]

    cross = [c for c in capture.cameras if c.cross_polarized]
    frames = [f for f in capture.frames if all(c.name in f.images for c in cross)] if cross else []
    return calibrate_intensities(
        lights, [(c, photo(c)) for c in cams], [(c, photo(c)) for c in with_photo],
        [(f.name, f.bars_on(capture.bars)) for f in frames],
        face_views_of=(lambda used: [FaceView(c, {f: read_exr(capture.path(capture.frame(f).images[c.name]))
                                                  for f in used}) for c in cross]) if cross else None,
        mesh_of=lambda: load_obj(capture.path(capture.mesh)),
        polarizer_axes_of=lambda keep: _polarizer_axes(capture, lights, keep),
        points_per_bar=points_per_bar, faces=faces, options=options, reflectance=reflectance,
        disagreement_limit=disagreement_limit, blur_px=blur_px)
