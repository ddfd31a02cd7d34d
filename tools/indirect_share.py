"""How much light a synthetic capture's photos hold beyond FaceLight's direct model, per openness
class and view kind, with the ground-truth maps; and how much of it the full model's indirect
estimator predicts from the same maps (docs/model.md, "Texture-space indirect illumination").

    PYTHONPATH=. python tools/indirect_share.py CAPTURE LIGHTS [--sss] [--resolution 256] [--rays 64]

Every observed texel shoots rays (threshold 1); the sources' radiance comes from terms built at
the ground-truth normals, the maps are the ground truth's (bilinear at the texels).
"""

from __future__ import annotations

import argparse

import numpy as np

from facelight_addon.appearance import indirect as ind
from facelight_addon.appearance import solver as fs
from facelight_addon.appearance import texels as ts
from facelight_addon.appearance.fit import FitOptions
from facelight_addon.appearance.fit import run as fr
from facelight_addon.appearance.fit.report import StageClock
from facelight_addon.bench import fit as bf
from facelight_addon.io.capture import load_capture


def at_texels(geom, img):
    G = img.shape[0]
    uv = geom.uv()
    pix = np.stack([uv[:, 0] * G - 0.5, (1 - uv[:, 1]) * G - 0.5], 1)
    im = img if img.ndim == 3 else img[..., None]
    return ts.bilinear(im.astype(np.float64), pix)[0]


def truth_at_texels(geom, capture_path) -> tuple:
    """(albedo (N, 3), rho_s (N,), unit normals (N, 3)): a synthetic capture's ground-truth maps,
    bilinear at the bake's texels."""
    gt = bf.read_gt(load_capture(capture_path))
    alb = at_texels(geom, gt["diffuse"][..., :3])
    rhos = at_texels(geom, gt["specular"] if gt["specular"].ndim == 2 else gt["specular"][..., 0])[:, 0]
    nrm = at_texels(geom, gt["normal"][..., :3])
    return alb, rhos, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("capture")
    ap.add_argument("lights")
    ap.add_argument("--sss", action="store_true", help="the fit's SSS ratio on the diffuse terms (scale 1)")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--rays", type=int, default=64)
    a = ap.parse_args(argv)
    opts = FitOptions(model="full", resolution=a.resolution, sss=a.sss, sss_scale=1.0 if a.sss else None,
                      holdout=[], roughness=0.45, indirect_threshold=1.0, indirect_rays=a.rays, coarse_to_fine=False)
    run = fr.load_run(a.capture, a.lights, opts, StageClock(), lambda f, m: None, lambda: None)
    lv = fr.LevelFit(run, 0)
    geom, ip = lv.geom, lv.indirect
    alb, rhos, nrm = truth_at_texels(geom, a.capture)
    for s in range(0, lv.observed.size, opts.tile_texels):
        tex = lv.observed[s:s + opts.tile_texels]
        ip.record(tex, lv.prepare(tex, normals=nrm[tex]).terms, nrm[tex])
    L = ip.sources.outgoing(alb, rhos, ind.specular_albedo(run.model.lobe, run.model.ior))
    tex = ip.samples.texels
    pk = lv.prepare(tex, normals=nrm[tex])
    t = pk.terms
    D, S = fs.evaluate(t, np.zeros((len(tex), 2)))
    ti = t.obs_texel
    direct = D * alb[tex][ti][:, None, :] + S * rhos[tex][ti][:, None, None]
    kap = None if lv.kappa is None else lv.kappa[tex].astype(np.float32)
    kd, ks, _ = ind.indirect_terms(ip.samples, ip.row_of[tex], nrm[tex], geom.normal[tex], t, ip.cross,
                                   run.fresnel.c_view, run.model.lobe, run.model.ior, L, kap)
    spec = ks * rhos[tex][ti][:, None, None]
    indirect = kd * alb[tex][ti][:, None, :] + spec
    valid = pk.valid & (D.sum(axis=2) > 0)
    o = ip.openness[tex][ti]
    cross = ip.cross[t.obs_view]
    print("| views | openness | texels | photo / direct | predicted indirect / direct (its specular) "
          "| photo / (direct + indirect) |\n|---|---|---|---|---|---|")
    for lo, hi in ((0.0, 0.7), (0.7, 0.8), (0.8, 0.9), (0.9, 1.01)):
        for cls in (False, True):
            m = valid & ((o >= lo) & (o < hi) & (cross == cls))[:, None]
            if not m.any():
                continue
            Y, Dd, Ii, Is = (float(x[m].sum()) for x in (pk.y, direct, indirect, spec))
            n_t = len(np.unique(ti[m.any(axis=1)]))
            print(f"| {'cross-polarized' if cls else 'unfiltered'} | {lo:.1f}-{min(hi, 1.0):.1f} | {n_t} "
                  f"| {Y / Dd:.4f} | {Ii / Dd:.4f} ({Is / Dd:.4f}) | {Y / (Dd + Ii):.4f} |")


if __name__ == "__main__":
    main()
