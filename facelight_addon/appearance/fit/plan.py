"""The fit's plan: which light and polarization model a capture needs, with each decision's reason."""

from __future__ import annotations

import numpy as np

from ...base.errors import FaceLightError
from ...lights.envmap import distant_model_errors
from ...optics import reflectance as rf
from .. import specular as fsp
from .. import terms as ft
from .options import MODELS


def frame_bars(capture):
    bars = capture.bars

    def bars_of(name):
        return capture.frame(name).bars_on(bars)

    return bars_of


def plan_distance(lights, mesh, opts, plan, samples: int = 2000):
    """Would the distant model do? The per-bar irradiance error of the ideal env map of these
    lights (seen from the sphere centre) over the face's vertices, against `distant_tolerance`."""

    rng = np.random.default_rng(0)
    V = np.asarray(mesh.vertices, dtype=np.float64)
    Nv = mesh.vertex_normals()
    pick = rng.choice(len(V), min(samples, len(V)), replace=False)
    err = distant_model_errors(V[pick], Nv[pick], lights)["total"].get("bar_irradiance_error_percent_rms")
    if err is None:
        return
    near = err > 100 * opts.distant_tolerance
    plan.append({"decision": "near-field lights kept" if near else "distant model within tolerance",
                 "reason": f"the distant model's per-bar irradiance error over the face is {err:.2f} % rms "
                           f"({'>' if near else '<='} {100 * opts.distant_tolerance:.1f} %)",
                 "distant_irradiance_error_percent_rms": round(float(err), 3),
                 "note": None if near else "the point lights are evaluated all the same (the distant model "
                                           "saves nothing in this implementation: both are per texel x light)"})


def plan_lights(capture, lights, opts, frames, plan, mesh=None):
    """The LightSet and reflectance Model of the chosen variant, with their plan decisions."""
    kind, mode = MODELS[opts.model]
    polarized_views = [c.name for c in capture.cameras if c.polarizer_angle_deg is not None]
    axes = {b.name: b.polarizer_axis for b in capture.bars}
    polarized_bars = [n for n, a in axes.items() if a]
    if mode == "mueller" and not polarized_views and not polarized_bars:
        mode = "none"
        plan.append({"decision": "no Mueller work", "reason": "no camera has an analyzer and no bar a polarizer: "
                     "the Mueller chain reduces to unpolarized Fresnel", "saving": "Stokes/Mueller terms"})
    elif mode == "mueller":
        plan.append({"decision": "Mueller model", "reason": f"{len(polarized_views)} cross-polarized views, "
                     f"{len(polarized_bars)} polarized bars"})
    lobe = rf.make_lobe(opts.lobe, fsp.ROUGHNESS_START if opts.roughness is None else opts.roughness)
    model = rf.Model(lobe=lobe, ior=opts.ior, polarization=mode, separation_fresnel=opts.separation_fresnel)
    if mode == "separation":
        plan.append({"decision": f"perfect separation, {opts.separation_fresnel} Fresnel in the unfiltered views",
                     "reason": "the baseline's polarization model: cross-polarized views purely diffuse, the others "
                               + ("ordinary unpolarized Fresnel (physics.md's wording; --separation-fresnel "
                                  "unpolarized)" if opts.separation_fresnel == "unpolarized"
                                  else "the p-polarized Fresnel curve (the paper's description of Riviere et al. "
                                       "2020: with the bars' light polarized along their width, the closer curve)")})
    bars_of = frame_bars(capture)
    if kind == "envmap":
        if lights.envmap is None:
            raise FaceLightError("the baseline needs the distant env map: lights.json has no 'envmap' "
                                 "(run calibrate again)")
        ls = ft.light_set_from_envmap(lights.envmap, lights, frames, bars_of)
        plan.append({"decision": "distant lights", "reason": f"the baseline model: {ls.n_lights} env-map directions"})
    else:
        missing = [b.name for b in capture.bars if b.name not in {x.name for x in lights.bars}]
        if missing:
            raise FaceLightError(f"lights.json has no bar {missing[0]} of the capture")
        ls = ft.light_set_from_bars(lights, frames, bars_of, axes if mode == "mueller" else None)
        if mesh is not None:
            plan_distance(lights, mesh, opts, plan)
        plan.append({"decision": "near-field point lights",
                     "reason": f"{len(lights.bars)} bars x {ls.n_lights // max(len(lights.bars), 1)} points",
                     "transmission_per_bar": True, "specular_gain_per_point": bool(opts.fresnel_per_light),
                     "saving": f"diffuse transmission evaluated for {len(lights.bars)} bar centres instead of "
                               f"{ls.n_lights} points (1 - s0 is within a few % of 1 and varies smoothly over a "
                               f"bar); the specular gain is "
                               + ("per point (it turns with the plane of incidence along the bar)"
                                  if opts.fresnel_per_light else "per bar centre (--fresnel-per-bar)")})
    return ls, model
