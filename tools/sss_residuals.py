"""How well FaceLight's SSS models explain a synthetic capture's photos under its ground-truth maps:
the photo residual of the direct + indirect model with no scattering, with the fit's SSS ratio
(the scattered over the unscattered *unshadowed* irradiance, multiplying the diffuse terms) and
with an additive scattered term from the *shadowed* irradiance (rho_d (E + S(E) - E)), at
profile scales 1/4 ... 4 (docs/fit.md, "Subsurface scale").

    PYTHONPATH=. python tools/sss_residuals.py CAPTURE LIGHTS [--resolution 256] [--rays 16]

Printed per class of observations: all, "edge" (texels where the additive term at scale 1 moves
some frame's irradiance by more than 5 % of its largest), the cross-polarized views and the
unfiltered ones: the sum of squared residuals and the mean absolute residual over the mean photo.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from facelight_addon.appearance import indirect as ind
from facelight_addon.appearance import solver as fs
from facelight_addon.appearance.fit import FitOptions
from facelight_addon.appearance.fit import run as fr
from facelight_addon.appearance.fit.report import StageClock
from facelight_addon.appearance.fit.texel_maps import sss_ratio, unshadowed_irradiance
from facelight_addon.optics.sss import SKIN, TextureSSS

sys.path.insert(0, str(Path(__file__).parent))
from indirect_share import truth_at_texels  # noqa: E402  (tools/, beside this file)

SCALES = (0.25, 0.5, 1.0, 2.0, 4.0)
EDGE = 0.05


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("capture")
    ap.add_argument("lights")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--rays", type=int, default=16)
    a = ap.parse_args(argv)
    opts = FitOptions(model="full", resolution=a.resolution, sss=False, holdout=[], roughness=0.45,
                      indirect_threshold=1.0, indirect_rays=a.rays, coarse_to_fine=False)
    run = fr.load_run(a.capture, a.lights, opts, StageClock(), lambda f, m: None, lambda: None)
    lv = fr.LevelFit(run, 0)
    geom, ip = lv.geom, lv.indirect
    alb, rhos, nrm = truth_at_texels(geom, a.capture)
    cv = np.asarray(run.fresnel.c_view, np.float32)
    F = len(run.frames)
    E_shadowed = np.zeros((geom.n_texels, F, 3))
    seen = np.zeros(geom.n_texels)
    tiles = []
    for s in range(0, lv.observed.size, opts.tile_texels):
        tex = lv.observed[s:s + opts.tile_texels]
        pk = lv.prepare(tex, normals=nrm[tex])
        t = pk.terms
        ip.record(tex, t, nrm[tex])
        D = fs.diffuse_shading(t.M, nrm[tex][t.obs_texel]) / cv[t.obs_view][:, None, None]
        np.add.at(E_shadowed, tex[t.obs_texel], D)
        np.add.at(seen, tex[t.obs_texel], 1)
        tiles.append((tex, pk))
    E_shadowed /= np.maximum(seen, 1)[:, None, None]
    L = ip.sources.outgoing(alb, rhos, ind.specular_albedo(run.model.lobe, run.model.ior))
    E_open = unshadowed_irradiance(geom, run.ls, nrm, lv.observed, F)
    stretch, mask = geom.to_image(geom.stretch.astype(np.float64), fill=1.0), geom.mask_image()

    def scattered(E, s):
        op = TextureSSS(stretch, mask, profile=SKIN.scaled(s))
        return np.stack([geom.from_image(op.apply(geom.to_image(E[:, f]))) for f in range(F)], axis=1)

    added = {s: scattered(E_shadowed, s) - E_shadowed for s in SCALES}
    ratio = {s: sss_ratio(geom, E_open, SKIN.scaled(s)) for s in SCALES}
    classes = ("all", "edge", "cross-polarized", "unfiltered")
    sums = {}
    for tex, pk in tiles:
        t = pk.terms
        gti = tex[t.obs_texel]
        D = fs.diffuse_shading(t.M, nrm[tex][t.obs_texel])
        _, S = fs.evaluate(t, np.zeros((len(tex), 2)))
        kd, ks, _ = ind.indirect_terms(ip.samples, ip.row_of[tex], nrm[tex], geom.normal[tex], t, ip.cross, cv,
                                       run.model.lobe, run.model.ior, L, None)
        a_ = alb[gti][:, None, :]
        rest = (S + ks) * rhos[gti][:, None, None] + kd * a_
        preds = {"none": D * a_ + rest}
        for s in SCALES:
            preds[f"ratio {s:g}"] = D * ratio[s][gti] * a_ + rest
            preds[f"additive {s:g}"] = (D + cv[t.obs_view][:, None, None] * added[s][gti]) * a_ + rest
        rel = np.abs(added[1.0][gti]).max(axis=(1, 2)) / np.maximum(E_shadowed[gti].max(axis=(1, 2)), 1e-9)
        cross = ip.cross[t.obs_view]
        masks = dict(zip(classes, (np.ones(len(gti), bool), rel > EDGE, cross, ~cross)))
        v = pk.valid[..., None]
        for k, p in preds.items():
            r = (pk.y - p) * v
            for c, m in masks.items():
                acc = sums.setdefault((k, c), np.zeros(3))
                acc += (float((r[m] ** 2).sum()), float(np.abs(r[m]).sum()), float((pk.y[m] * v[m]).sum()))
    print("| model | " + " | ".join(f"{c}: SSE, mean abs / photo" for c in classes) + " |")
    print("|---" * (len(classes) + 1) + "|")
    for k in ["none"] + [f"{m} {s:g}" for m in ("ratio", "additive") for s in SCALES]:
        print(f"| {k} | " + " | ".join(f"{sums[(k, c)][0]:.5g}, {sums[(k, c)][1] / sums[(k, c)][2]:.4f}"
                                      for c in classes) + " |")


if __name__ == "__main__":
    main()
