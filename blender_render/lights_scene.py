"""Reconstructed LED bars as Blender lights: one rectangular AREA light per bar, optionally the
bar's point lights as POINT lights, in a "FaceLight Lights" collection (created or updated).

One set of lights per capture: a rebuild finds the capture's lights wherever they are (tagged with
the capture folder) and updates them in place, so running it again never duplicates them; a bar's
placeholder empty of the import (`facelight_bar`, uncalibrated) is removed once the bar has its
light, and so is the placeholders' collection once it is empty.

Pose (local X = the bar's width axis, local -Z = its normal) and power (P = pi sum_k I_k of the
bar's points' radiant intensities, Blender's normalized area-light convention) are the core's
(`facelight_addon.lights.emitters`: `bar_matrix`, `bar_power`, `energy_color`).

Point lights (optional): power 4 pi I_k (the flux of an isotropic point of intensity I_k, so the
head-on irradiance I_k / d^2 is kept; Blender's point lights have no cosine fall-off), colour
from the RGB ratio, radius 0.
"""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from .core import import_names

bar_matrix, bar_power, energy_color = import_names("lights.emitters", "bar_matrix", "bar_power", "energy_color")

#: Name of the collection holding the reconstructed lights.
COLLECTION = "FaceLight Lights"
#: Custom properties on the objects made here.
PROP_BAR = "facelight_bar_light"  # bar name
PROP_KIND = "facelight_light_kind"  # "area" or "point"
PROP_CAPTURE = "facelight_capture"  # the capture folder (on the collection and every light)


def lights_collection(scene, parent=None, capture: str = "") -> "bpy.types.Collection":
    """The "FaceLight Lights" collection under `parent` (else the scene's), made if missing; with
    `capture`, that capture's lights collection wherever it is (linked under `parent` if it is not)."""
    parent = parent or scene.collection
    for c in parent.children:
        if c.get(PROP_KIND) == "collection":
            return c
    if capture:
        for c in bpy.data.collections:
            if c.get(PROP_KIND) == "collection" and c.get(PROP_CAPTURE) == capture:
                parent.children.link(c)
                return c
    col = bpy.data.collections.new(COLLECTION)
    col[PROP_KIND] = "collection"
    parent.children.link(col)
    return col


def remove_placeholders(scene, bars, capture: str = "") -> int:
    """Remove the import's placeholder empties of `bars` (names) in `scene` (of `capture`, if given),
    and a placeholder collection left empty. Returns how many empties went."""
    n = 0
    homes = set()
    for obj in list(scene.objects):
        mine = not capture or obj.get(PROP_CAPTURE) == capture
        if obj.type == "EMPTY" and obj.get("facelight_bar") in bars and mine:
            homes.update(c for c in obj.users_collection)
            bpy.data.objects.remove(obj)
            n += 1
    for col in homes:
        if not col.objects and not col.children and col.get(PROP_KIND) != "collection":
            bpy.data.collections.remove(col)
    return n


def _light_object(col, existing: dict, key, name: str, kind: str) -> "bpy.types.Object":
    obj = existing.pop(key, None)
    if obj is not None and obj.type == "LIGHT" and obj.data.type == kind:
        return obj
    if obj is not None:
        bpy.data.objects.remove(obj)
    data = bpy.data.lights.new(name, kind)
    obj = bpy.data.objects.new(name, data)
    col.objects.link(obj)
    return obj


def build_lights(scene, lights, parent=None, point_lights: bool = False, capture: str = "") -> dict:
    """Create or update the area (and point) lights of `lights` (facelight_addon.lights.model.Lights).

    Objects of bars no longer present (or point lights when switched off) are removed; existing
    ones (in the collection, or tagged with `capture` anywhere in the file) are updated in place
    (same names, so drivers and links keep working); a duplicate is removed. The placeholders of
    the bars that got a light are removed (`remove_placeholders`). Returns {"collection", "area":
    {bar: object}, "point": {bar: [objects]}, "removed": n, "placeholders": n}.
    """
    col = lights_collection(scene, parent, capture)
    if capture:
        col[PROP_CAPTURE] = capture
    existing, duplicates = {}, []
    mine = list(col.objects) + [o for o in bpy.data.objects
                                if capture and o.get(PROP_CAPTURE) == capture and o.name not in col.objects]
    for obj in mine:
        if PROP_BAR in obj:
            key = (obj[PROP_BAR], obj.get(PROP_KIND), obj.get("facelight_point", -1))
            if key in existing:
                duplicates.append(obj)
            else:
                existing[key] = obj
    area, points = {}, {}
    for bar in lights.bars:
        r = bar.rect
        L, P = bar_power(bar)
        obj = _light_object(col, existing, (bar.name, "area", -1), f"{bar.name} Area", "AREA")
        data = obj.data
        data.shape = "RECTANGLE"
        data.size, data.size_y = float(r.width), float(r.height)
        data.energy, data.color = energy_color(P)
        if hasattr(data, "normalize"):  # Blender 4.4+; earlier versions always normalize
            data.normalize = True
        data.spread = np.pi
        obj.matrix_world = Matrix(bar_matrix(r).tolist())
        obj.scale = (1.0, 1.0, 1.0)
        obj[PROP_BAR], obj[PROP_KIND] = bar.name, "area"
        if capture:
            obj[PROP_CAPTURE] = capture
        obj["facelight_radiance"] = L.tolist()
        obj["facelight_power"] = P.tolist()
        obj["facelight_residual_px"] = float(bar.residual_px)
        area[bar.name] = obj
        if point_lights:
            points[bar.name] = []
            for k, (pos, inten) in enumerate(zip(bar.positions, bar.intensities)):
                pobj = _light_object(col, existing, (bar.name, "point", k), f"{bar.name} Point {k:02d}", "POINT")
                I = np.maximum(np.asarray(inten, dtype=np.float64), 0.0)
                pobj.data.energy, pobj.data.color = energy_color(4.0 * np.pi * I)
                pobj.data.shadow_soft_size = 0.0
                pobj.matrix_world = Matrix.Translation(tuple(map(float, pos)))
                pobj[PROP_BAR], pobj[PROP_KIND], pobj["facelight_point"] = bar.name, "point", k
                if capture:
                    pobj[PROP_CAPTURE] = capture
                pobj["facelight_intensity"] = I.tolist()
                points[bar.name].append(pobj)
    removed = 0
    for obj in [*existing.values(), *duplicates]:
        data = obj.data
        bpy.data.objects.remove(obj)
        if data is not None and data.users == 0:
            bpy.data.lights.remove(data)
        removed += 1
    placeholders = remove_placeholders(scene, set(area), capture)
    return {"collection": col, "area": area, "point": points, "removed": removed, "placeholders": placeholders}


def emitting_direction(obj) -> np.ndarray:
    """World-space direction an area light emits along: its local -Z, normalized."""
    m = np.array(obj.matrix_world, dtype=np.float64)
    d = -m[:3, 2]
    return d / np.linalg.norm(d)
