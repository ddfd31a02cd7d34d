"""Build the Blender scene of a capture: cameras, mesh, LED-bar placeholders, photos.

Everything goes into one collection tree, so a capture is one thing to hide, delete or undo:

    FaceLight <capture name>      (custom prop facelight_capture = the capture folder)
      Cameras                     one camera per capture camera, exact intrinsics (cameras.py),
                                  its all-lights-on photo as camera background image
      Mesh                        the OBJ, vertex coordinates as they are (Z up, no axis change), UVs
      Lights                      one empty per LED bar, named by the bar, parked in a row until
                                  the bars are calibrated (facelight_calibrated = False)
      Mirror Sphere               empty for now (the sphere's centre is found by calibration)

Photos are file-backed images decoded on demand (images.py). The capture is validated (file
headers included) before anything is created; if building fails half-way, what was created is
removed again, so a refused import leaves the file as it was.

A scene holds one capture: `import_capture(..., replace=True)` removes the scene's earlier capture
trees (`remove_capture`: their collections, objects, photos and the lights and fitted material
made for them) once the new capture has validated, before building it, so the new tree gets its
plain names (no `.001`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from . import images as photos
from .cameras import apply_render_settings, camera_object
from .core import import_names, module

FaceLightError = module("base.errors").FaceLightError
to_blender = module("geometry.camera").to_blender
CAPTURE_FILE, Capture, CaptureInvalid, load_capture = import_names(
    "io.capture", "CAPTURE_FILE", "Capture", "CaptureInvalid", "load_capture")
load_obj = module("io.obj").load_obj

#: Child collections of a capture's root collection, in this order.
CHILDREN = ("Cameras", "Mesh", "Lights", "Mirror Sphere")
#: Custom property (on the root collection and on every object made here) naming the capture.
PROP_CAPTURE = photos.PROP_CAPTURE
#: Gap between parked bar placeholders, and between the row and the mesh (metres).
PARK_GAP_M = 0.05
#: Object colour of cross-polarized cameras (shown with Solid shading's Object colour).
CROSS_POLARIZED_COLOR = (0.9, 0.35, 0.2, 1.0)


@dataclass
class ImportResult:
    """What `import_capture` made, for the operator's report and for scripts."""

    capture: Capture
    collection: "bpy.types.Collection"
    cameras: dict[str, "bpy.types.Object"] = field(default_factory=dict)
    mesh: "bpy.types.Object | None" = None
    bars: dict[str, "bpy.types.Object"] = field(default_factory=dict)
    photos: list["bpy.types.Image"] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    #: What `replace` removed: one `Removed` per earlier capture tree of the scene.
    removed: list["Removed"] = field(default_factory=list)

    @property
    def n_polarized(self) -> int:
        return sum(1 for c in self.capture.cameras if c.cross_polarized)

    @property
    def n_mirror_photos(self) -> int:
        ms = self.capture.mirror_sphere
        return len(ms.images) if ms else 0

    def summary(self) -> str:
        c = self.capture
        return (f"Imported {c.name}: {len(c.cameras)} cameras ({self.n_polarized} cross-polarized), "
                f"{len(c.bars)} bars, {len(c.frames)} frames, {len(self.photos)} photos, "
                f"{len(self.mesh.data.vertices) if self.mesh else 0} vertices "
                f"in {self.seconds.get('total', 0.0):.2f} s")


def capture_folder(path: str | Path) -> Path:
    """The capture folder from what a file browser returns: the folder, or its capture.json."""
    p = Path(bpy.path.abspath(str(path))) if str(path).startswith("//") else Path(path)
    if p.name == CAPTURE_FILE or p.suffix.lower() == ".json":
        p = p.parent
    return p.resolve()


def import_capture(scene: "bpy.types.Scene", path: str | Path, *, load_photos: bool = True,
                   replace: bool = False) -> ImportResult:
    """Validate and load the capture at `path` (folder or capture.json) and build it in `scene`;
    with `replace`, the scene's earlier capture trees are removed first (once the new capture has
    validated; `ImportResult.removed` says what went).

    Raises `CaptureInvalid` (with `.problems`) for a bad capture and `FaceLightError` for other
    bad input; in both cases nothing in the file has changed.
    """
    t0 = time.perf_counter()
    folder = capture_folder(path)
    capture = load_capture(folder)  # validates first; raises CaptureInvalid listing every problem
    t_load = time.perf_counter()
    mesh = load_obj(capture.path(capture.mesh))
    for i, cam in enumerate(capture.cameras):  # refuse what Blender cannot represent, before building
        try:
            to_blender(cam)
        except FaceLightError as err:
            raise FaceLightError(err.message, f"{folder / CAPTURE_FILE}: cameras[{i}].K") from None
    removed = [remove_capture(root) for root in capture_roots(scene)] if replace else []
    t_mesh = time.perf_counter()
    before = _datablocks()
    try:
        result = build_scene(scene, capture, mesh, load_photos=load_photos)
    except BaseException:
        _remove_new(before)
        raise
    t_end = time.perf_counter()
    result.removed = removed
    result.seconds.update(validate=t_load - t0, read_mesh=t_mesh - t_load, build=t_end - t_mesh, total=t_end - t0)
    return result


def build_scene(scene, capture: Capture, mesh, *, load_photos: bool = True) -> ImportResult:
    """The collection tree of an already loaded capture (see the module docstring)."""
    key = str(capture.root)
    root = bpy.data.collections.new(f"FaceLight {capture.name}")
    root[PROP_CAPTURE] = key
    scene.collection.children.link(root)
    kids = {}
    for name in CHILDREN:
        kids[name] = bpy.data.collections.new(name)
        kids[name][PROP_CAPTURE] = key
        root.children.link(kids[name])
    result = ImportResult(capture, root)

    t = time.perf_counter()
    result.mesh = mesh_object(capture, mesh, kids["Mesh"])
    result.seconds["mesh"] = time.perf_counter() - t

    t = time.perf_counter()
    for cam in capture.cameras:
        obj = camera_object(cam, kids["Cameras"])
        obj[PROP_CAPTURE] = key
        obj["facelight_cross_polarized"] = cam.cross_polarized
        if cam.cross_polarized:
            obj.color = CROSS_POLARIZED_COLOR
        result.cameras[cam.name] = obj
    result.seconds["cameras"] = time.perf_counter() - t

    t = time.perf_counter()
    result.bars = bar_placeholders(capture, kids["Lights"], mesh.vertices)
    ms = capture.mirror_sphere
    sphere = kids["Mirror Sphere"]
    sphere["facelight_radius"] = ms.radius if ms else 0.0
    sphere["facelight_annotations"] = (ms.annotations or "") if ms else ""
    result.seconds["bars"] = time.perf_counter() - t

    t = time.perf_counter()
    if load_photos:
        result.photos = load_capture_photos(capture)
        attach_backgrounds(capture, result.cameras)
    result.seconds["photos"] = time.perf_counter() - t

    if capture.cameras:  # last: the scene's own settings change only once the build succeeded
        first = capture.cameras[0]
        scene.camera = result.cameras[first.name]
        apply_render_settings(scene, to_blender(first))
    return result


def mesh_object(capture: Capture, mesh, collection) -> "bpy.types.Object":
    """The capture mesh built with foreach_set: vertex order, triangles and UVs exactly as in the
    OBJ (positions rounded to Blender's float32), no axis conversion."""
    name = Path(capture.mesh).stem or "mesh"
    me = bpy.data.meshes.new(name)
    nv, nf = mesh.n_vertices, mesh.n_faces
    me.vertices.add(nv)
    me.vertices.foreach_set("co", mesh.vertices.astype(np.float32).ravel())
    me.loops.add(3 * nf)
    me.loops.foreach_set("vertex_index", mesh.faces.astype(np.int32).ravel())
    me.polygons.add(nf)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * nf, 3, dtype=np.int32))
    me.update(calc_edges=True)
    uv = me.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", mesh.uvs[mesh.face_uvs].astype(np.float32).ravel())
    me.polygons.foreach_set("use_smooth", np.ones(nf, dtype=bool))
    me.update()
    obj = bpy.data.objects.new(name, me)
    collection.objects.link(obj)
    obj[PROP_CAPTURE] = str(capture.root)
    obj["facelight_mesh"] = capture.mesh
    return obj


def bar_placeholders(capture: Capture, collection, vertices: np.ndarray) -> dict[str, "bpy.types.Object"]:
    """One empty per LED bar (a box of the bar's size), in a row above the mesh, uncalibrated."""
    lo, hi = (vertices.min(axis=0), vertices.max(axis=0)) if len(vertices) else (np.zeros(3), np.zeros(3))
    centre = (lo + hi) / 2.0
    pitch = max((b.width for b in capture.bars), default=0.0) + PARK_GAP_M
    tallest = max((b.height for b in capture.bars), default=0.0)
    x0 = centre[0] - pitch * (len(capture.bars) - 1) / 2.0
    z = hi[2] + PARK_GAP_M + tallest / 2.0
    out = {}
    for i, bar in enumerate(capture.bars):
        obj = bpy.data.objects.new(bar.name, None)
        obj.empty_display_type = "CUBE"
        obj.empty_display_size = 0.5  # a unit cube; the scale below gives it the bar's size
        obj.scale = (bar.width, bar.height, min(bar.width, bar.height) * 0.1)
        obj.location = (x0 + i * pitch, centre[1], z)
        obj.rotation_euler = (np.pi / 2.0, 0.0, 0.0)  # bar height along world Z, facing -Y
        collection.objects.link(obj)
        obj[PROP_CAPTURE] = str(capture.root)
        obj["facelight_bar"] = bar.name
        obj["width"] = bar.width
        obj["height"] = bar.height
        obj["polarizer_axis"] = bar.polarizer_axis or ""
        obj["facelight_calibrated"] = False
        out[bar.name] = obj
    return out


def load_capture_photos(capture: Capture) -> list["bpy.types.Image"]:
    """File-backed images for every mirror-sphere and frame photo (decoded on demand)."""
    key = str(capture.root)
    out = []
    ms = capture.mirror_sphere
    jobs = [(photos.MIRROR_FRAME, cam, rel) for cam, rel in (ms.images.items() if ms else ())]
    jobs += [(f.name, cam, rel) for f in capture.frames for cam, rel in f.images.items()]
    for frame, cam, rel in jobs:
        try:
            out.append(photos.load_photo(capture.path(rel), capture=key, camera=cam, frame=frame, relpath=rel))
        except RuntimeError as err:  # Blender could not open it although the validator could
            raise FaceLightError(f"Blender cannot read this image: {err}", str(capture.path(rel))) from None
    return out


def all_on_frame(capture: Capture):
    """The frame shown behind the cameras: the first with every bar on, else the first."""
    for f in capture.frames:
        if f.lights_on == "all":
            return f
    return capture.frames[0] if capture.frames else None


def attach_backgrounds(capture: Capture, cameras: dict[str, "bpy.types.Object"]) -> None:
    """Each camera shows its all-on photo as background image (seen when looking through it)."""
    frame = all_on_frame(capture)
    if frame is None:
        return
    for name, obj in cameras.items():
        img = photos.find_photo(str(capture.root), name, frame.name)
        if img is None:
            continue
        bg = obj.data.background_images.new()
        bg.image = img
        bg.alpha = 1.0
        bg.frame_method = "STRETCH"  # the photo is exactly the camera's frame
        obj.data.show_background_images = True


def capture_status(capture: Capture) -> dict:
    """What exists next to the capture (later steps write these files)."""
    root = capture.root
    ms = capture.mirror_sphere
    return {
        "has_annotations": bool(ms and ms.annotations and (root / ms.annotations).is_file()),
        "has_lights": (root / "lights.json").is_file(),
        "has_maps": (root / "maps" / "diffuse.exr").is_file(),
    }


# --- one capture per scene ------------------------------------------------------------------
@dataclass
class Removed:
    """What `remove_capture` removed of one capture tree."""

    name: str
    capture: str
    collections: int = 0
    objects: int = 0
    images: int = 0
    materials: int = 0

    def summary(self) -> str:
        return (f"{self.name}: {self.objects} objects, {self.collections} collections, {self.images} images"
                + (f", {self.materials} material{'s' * (self.materials != 1)}" if self.materials else ""))


def capture_roots(scene) -> list["bpy.types.Collection"]:
    """The root collections of the captures imported into `scene` (tagged, linked to the scene)."""
    return [c for c in scene.collection.children if c.get(PROP_CAPTURE)]


def _tree(root) -> list["bpy.types.Collection"]:
    out, todo = [], [root]
    while todo:
        c = todo.pop()
        if c not in out:
            out.append(c)
            todo.extend(c.children)
    return out


def remove_capture(root: "bpy.types.Collection") -> Removed:
    """Remove a capture's collection tree: its collections and their objects (with the object data
    nothing else uses: meshes, cameras, lights), the capture's photos, and the fitted material and
    map images built for its mesh when nothing else uses them (`fit_material` tags them with the
    mesh's name), and the comparison images loaded for it (`facelight_compare`)."""
    key = root.get(PROP_CAPTURE, "")
    gone = Removed(root.name, key)
    collections = _tree(root)
    objects = {o for c in collections for o in c.objects}
    meshes = {o.name for o in objects if o.type == "MESH" and o.get("facelight_mesh")}
    for obj in objects:
        data = obj.data
        bpy.data.objects.remove(obj)
        gone.objects += 1
        if data is not None and data.users == 0:
            for kind, cls in (("meshes", bpy.types.Mesh), ("cameras", bpy.types.Camera), ("lights", bpy.types.Light)):
                if isinstance(data, cls):
                    getattr(bpy.data, kind).remove(data)
    for c in collections:
        bpy.data.collections.remove(c)
        gone.collections += 1
    for mat in [m for m in bpy.data.materials if m.get("facelight_map_mesh") in meshes and m.users == 0]:
        bpy.data.materials.remove(mat)
        gone.materials += 1
    for img in list(bpy.data.images):
        photo = key and (img.get(PROP_CAPTURE) == key or img.get("facelight_compare") == key)  # compare images too
        fitted = img.get("facelight_map_mesh") in meshes and img.users == 0
        if photo or fitted:
            bpy.data.images.remove(img)
            gone.images += 1
    return gone


# --- all-or-nothing -------------------------------------------------------------------------
_KINDS = ("collections", "objects", "meshes", "cameras", "images")


def _datablocks() -> dict[str, set]:
    return {k: {x.as_pointer() for x in getattr(bpy.data, k)} for k in _KINDS}


def _remove_new(before: dict[str, set]) -> None:
    """Remove the datablocks created since `before` (a failed build leaves nothing behind)."""
    for kind in ("objects", "collections", "meshes", "cameras", "images"):
        coll = getattr(bpy.data, kind)
        for x in [x for x in coll if x.as_pointer() not in before[kind]]:
            coll.remove(x)


__all__ = ["CaptureInvalid", "FaceLightError", "ImportResult", "Removed", "import_capture", "capture_folder",
           "capture_roots", "capture_status", "build_scene", "remove_capture", "CHILDREN"]
