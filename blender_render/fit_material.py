"""Fitted appearance maps as Blender images and a Principled BSDF material on the face mesh.

A maps folder (the fit's output, or a capture's ground-truth folder `gt/`, same file names) holds
`diffuse.exr` (RGB linear albedo), `specular.exr` (one channel, specular intensity rho_s),
`normal_tangent.exr` (tangent-space normal stored as 0.5 t + 0.5), `mask.exr` (1 where texels were
observed), `normal.exr` (world-space normal, not used by the material) and, from a fit,
`fit.json`. Row 0 of every map is the top of the texture (v near 1): Blender's EXR reader puts it
at the top as well, so the files are loaded as they are.

Images (file-backed, loaded with `bpy.data.images.load`; Blender's reader returns the stored
float values unchanged, one-channel maps as grey RGB, alpha 1):

    <mesh> diffuse          colour space scene-linear ('Linear Rec.709'): linear albedo
    <mesh> specular         Non-Color
    <mesh> normal_tangent   Non-Color
    <mesh> mask             Non-Color

Material `FaceLight <mesh>` (node tree rebuilt on every load, datablock kept):

    UV Map (the mesh's UV map) -> Vector of every Image Texture
    diffuse.Color                              -> Principled Base Color
    specular.Color -> Separate Color.Red -> x 0.5 (Math) -> Principled Specular IOR Level
    normal_tangent.Color -> Normal Map (TANGENT, the mesh's UV map) -> Principled Normal
    mask                                       (loaded, not linked: shows which texels were observed)
    Roughness r, IOR eta, distribution GGX (single scatter), Specular Tint white, Metallic 0,
    Subsurface Weight 0, Diffuse Roughness 0 (where the input exists, Blender 4.3+)

r and eta come from `fit.json` "model_params" {"roughness", "ior"} if present, else from the
capture's `ground_truth.params` when the folder is that capture's ground-truth maps folder, else
0.45 and 1.4 (what the synthetic captures were rendered with). The specular mapping is the
synthetic captures' (docs/synthetic-captures.md, "Reflectance model and the Principled mapping"):
they render rho_s as Principled's GGX lobe at Specular IOR Level 0.5 weighted by rho_s / 2 and
x 2; in one Principled material the nearest equivalent is Specular IOR Level = 0.5 rho_s (it scales
F0 by rho_s but also bends the Fresnel curve slightly).

Loading again replaces in place: a new image per map is loaded and decoded first (all or
nothing: a missing or corrupt file raises FaceLightError and leaves the scene unchanged), then the
old image of that role is remapped to it (`user_remap`) and removed, and the new one takes its
name: no `.001` duplicates, and whatever showed the old image shows the new one.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import bpy

from . import images as photos
from .core import module

FaceLightError = module("base.errors").FaceLightError
exr_info = module("io.exr").exr_info
capture_relpath = module("base.paths").capture_relpath

#: Map files of a maps folder: role -> (file name, required, colour space: "linear" or "data").
MAPS = {
    "diffuse": ("diffuse.exr", True, "linear"),
    "specular": ("specular.exr", True, "data"),
    "normal_tangent": ("normal_tangent.exr", True, "data"),
    "mask": ("mask.exr", False, "data"),
}
FIT_JSON = "fit.json"
#: Roughness and IOR the synthetic captures were rendered with (capture.json ground_truth.params).
DEFAULT_ROUGHNESS = 0.45
DEFAULT_IOR = 1.4
#: Specular IOR Level = SPECULAR_LEVEL_SCALE * rho_s (docs/synthetic-captures.md).
SPECULAR_LEVEL_SCALE = 0.5

#: Custom properties on the images and the material made here.
PROP_MAP = "facelight_map"  # role, e.g. "diffuse"
PROP_MESH = "facelight_map_mesh"  # name of the mesh object the image / material belongs to
PROP_MAPS_DIR = "facelight_maps"  # absolute maps folder
PROP_PARAMS = "facelight_params_source"  # where roughness and IOR came from

NODE_PREFIX = "FaceLight "


@dataclass
class MapsMaterial:
    material: "bpy.types.Material"
    images: dict  # role -> bpy.types.Image
    roughness: float
    ior: float
    params_source: str  # "fit.json", "capture.json ground truth" or "defaults"
    report: dict | None  # fit.json contents, if any
    resolution: tuple[int, int]
    seconds: dict = field(default_factory=dict)

    def summary(self, sep: str = ", ") -> str:
        w, h = self.resolution
        return (f"'{self.material.name}': {len(self.images)} maps {w} x {h}{sep}roughness {self.roughness:g}, "
                f"IOR {self.ior:g} ({self.params_source})")


def image_name(obj_name: str, role: str) -> str:
    return f"{obj_name} {role}"


def material_name(obj_name: str) -> str:
    return f"FaceLight {obj_name}"


# --- the maps folder ----------------------------------------------------------------------------
def read_fit_json(folder: Path) -> dict | None:
    """fit.json of a maps folder, or None when there is none. Raises FaceLightError if unreadable."""
    f = Path(folder) / FIT_JSON
    if not f.is_file():
        return None
    try:
        doc = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise FaceLightError(f"cannot read {FIT_JSON}: {err}".splitlines()[0], str(f)) from None
    if not isinstance(doc, dict):
        raise FaceLightError(f"{FIT_JSON} is not a JSON object", str(f))
    return doc


def _ground_truth_params(folder: Path) -> dict | None:
    """ground_truth.params of the capture whose ground-truth maps live in `folder`, if any."""
    folder = folder.resolve()
    for cap in (folder.parent / "capture.json", folder / "capture.json"):
        try:
            doc = json.loads(cap.read_text(encoding="utf-8"))
            gt = doc.get("ground_truth") or {}
            maps = gt.get("maps") or {}
            diffuse = maps.get("diffuse")
            if diffuse and (cap.parent / capture_relpath(diffuse).as_posix()).resolve().parent == folder:
                return gt.get("params") or {}
        except (OSError, ValueError, AttributeError, TypeError):
            continue
    return None


def material_params(folder: Path, report: dict | None) -> tuple[float, float, str]:
    """(roughness, ior, source) for a maps folder."""
    mp = (report or {}).get("model_params") or {}
    if isinstance(mp, dict) and "roughness" in mp and "ior" in mp:
        return float(mp["roughness"]), float(mp["ior"]), FIT_JSON
    gt = _ground_truth_params(Path(folder))
    if gt and "roughness" in gt and "ior" in gt:
        return float(gt["roughness"]), float(gt["ior"]), "capture.json ground truth"
    return DEFAULT_ROUGHNESS, DEFAULT_IOR, "defaults"


def check_maps_folder(folder) -> dict[str, Path]:
    """The map files of a folder (role -> path) after a header check of each; raises
    FaceLightError (one line) for a missing folder or file, a file that is not a readable EXR, or
    maps of different sizes."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FaceLightError("maps folder not found", str(folder))
    found, sizes = {}, {}
    for role, (fname, required, _) in MAPS.items():
        p = folder / fname
        if not p.is_file():
            if required:
                raise FaceLightError(f"no {fname} in the maps folder", str(folder))
            continue
        info = exr_info(p)  # FaceLightError "<path>: not an OpenEXR file ..." etc.
        found[role] = p
        sizes[role] = (info.width, info.height)
    if len(set(sizes.values())) > 1:
        listed = ", ".join(f"{MAPS[r][0]} {w}x{h}" for r, (w, h) in sizes.items())
        raise FaceLightError(f"maps of different sizes: {listed}", str(folder))
    return found


# --- the face mesh ------------------------------------------------------------------------------
def face_mesh(scene, capture_path: str = "") -> "bpy.types.Object | None":
    """The imported mesh of the capture (tagged by the import), else the active mesh object."""
    if capture_path:
        for obj in scene.objects:
            if obj.type == "MESH" and obj.get("facelight_mesh") and obj.get(photos.PROP_CAPTURE) == capture_path:
                return obj
    obj = bpy.context.view_layer.objects.active if bpy.context.view_layer else None
    return obj if obj is not None and obj.type == "MESH" else None


def uv_map_name(obj) -> str:
    layers = obj.data.uv_layers
    if not len(layers):
        raise FaceLightError(f"mesh '{obj.name}' has no UV map: the maps are in texture space")
    active = layers.active or layers[0]
    for layer in layers:  # the one the renders use
        if getattr(layer, "active_render", False):
            return layer.name
    return active.name


# --- images -------------------------------------------------------------------------------------
def _load_new(path: Path, role: str, colorspace: str) -> "bpy.types.Image":
    try:
        img = bpy.data.images.load(str(path), check_existing=False)
    except RuntimeError as err:
        raise FaceLightError(f"Blender cannot open it: {str(err).splitlines()[0]}", str(path)) from None
    img.colorspace_settings.name = colorspace
    if tuple(img.size) == (0, 0) or not img.has_data:  # .size decodes it
        bpy.data.images.remove(img)
        raise FaceLightError("Blender cannot decode it (corrupt or unsupported EXR)", str(path))
    return img


def _owned(kind: str, obj_name: str, role: str | None = None):
    coll = bpy.data.images if kind == "image" else bpy.data.materials
    for x in coll:
        if x.get(PROP_MESH) == obj_name and (role is None or x.get(PROP_MAP) == role):
            return x
    return None


def load_map_images(folder, obj_name: str, files: dict[str, Path] | None = None) -> dict:
    """Load every map of `folder` as an image owned by the mesh `obj_name`, replacing earlier ones
    in place. All or nothing: raises FaceLightError and removes what it loaded."""
    folder = Path(folder).resolve()
    files = check_maps_folder(folder) if files is None else files
    new = {}
    try:
        for role, path in files.items():
            space = photos.linear_colorspace() if MAPS[role][2] == "linear" else "Non-Color"
            new[role] = _load_new(path, role, space)
    except BaseException:
        for img in new.values():
            bpy.data.images.remove(img)
        raise
    for role, img in new.items():
        name = image_name(obj_name, role)
        old = _owned("image", obj_name, role)
        clash = bpy.data.images.get(name)
        if old is not None:
            old.user_remap(img)
            bpy.data.images.remove(old)
        if clash is not None and clash != old and clash.name in bpy.data.images:
            clash.name = name + " (old)"  # someone else's image of that name: keep it, renamed
        img.name = name
        img[PROP_MAP] = role
        img[PROP_MESH] = obj_name
        img[PROP_MAPS_DIR] = str(folder)
    stale = _owned("image", obj_name, "mask") if "mask" not in new else None
    if stale is not None:  # a folder without mask.exr: the earlier mask would be misleading
        bpy.data.images.remove(stale)
    return new


# --- the material -------------------------------------------------------------------------------
def _set_input(node, name: str, value) -> bool:
    sock = node.inputs.get(name)
    if sock is None:
        return False
    sock.default_value = value
    return True


def build_node_tree(mat, imgs: dict, uv_name: str, roughness: float, ior: float) -> None:
    """(Re)build the material's nodes from the map images (see the module docstring)."""
    if mat.node_tree is None:  # Blender 4.x; 5.0 gives every material a node tree (use_nodes deprecated)
        mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    nodes, links = nt.nodes, nt.links

    def node(kind, name, x, y, label=None):
        n = nodes.new(kind)
        n.name = NODE_PREFIX + name
        n.label = label or name
        n.location = (x, y)
        return n

    out = node("ShaderNodeOutputMaterial", "Output", 600, 300)
    bsdf = node("ShaderNodeBsdfPrincipled", "Principled", 250, 300)
    if hasattr(bsdf, "distribution"):
        bsdf.distribution = "GGX"
    links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    _set_input(bsdf, "Roughness", float(roughness))
    _set_input(bsdf, "IOR", float(ior))
    _set_input(bsdf, "Metallic", 0.0)
    _set_input(bsdf, "Specular Tint", (1.0, 1.0, 1.0, 1.0))
    _set_input(bsdf, "Subsurface Weight", 0.0)
    _set_input(bsdf, "Diffuse Roughness", 0.0)
    _set_input(bsdf, "Coat Weight", 0.0)
    _set_input(bsdf, "Sheen Weight", 0.0)

    uv = node("ShaderNodeUVMap", "UV", -1000, 300, "UV Map")
    uv.uv_map = uv_name

    def tex(role, y):
        t = node("ShaderNodeTexImage", role, -700, y, MAPS[role][0])
        t.image = imgs[role]
        t.interpolation = "Linear"
        t.extension = "EXTEND"
        links.new(uv.outputs["UV"], t.inputs["Vector"])
        return t

    diffuse = tex("diffuse", 600)
    links.new(diffuse.outputs["Color"], bsdf.inputs["Base Color"])

    spec = tex("specular", 300)
    sep = node("ShaderNodeSeparateColor", "Specular Channel", -400, 300, "Specular (one channel)")
    links.new(spec.outputs["Color"], sep.inputs["Color"])
    level = node("ShaderNodeMath", "Specular Level", -200, 300, f"Specular IOR Level = {SPECULAR_LEVEL_SCALE:g} x specular")
    level.operation = "MULTIPLY"
    level.inputs[1].default_value = SPECULAR_LEVEL_SCALE
    links.new(sep.outputs["Red"], level.inputs[0])
    links.new(level.outputs["Value"], bsdf.inputs["Specular IOR Level"])

    nrm = tex("normal_tangent", 0)
    nmap = node("ShaderNodeNormalMap", "Normal Map", -300, 0)
    nmap.space = "TANGENT"
    nmap.uv_map = uv_name
    links.new(nrm.outputs["Color"], nmap.inputs["Color"])
    links.new(nmap.outputs["Normal"], bsdf.inputs["Normal"])

    if "mask" in imgs:
        tex("mask", -300)  # not linked: shows which texels the fit observed


def assign_material(obj, mat) -> None:
    """Make `mat` the object's first material (replacing what slot 0 held), on every face."""
    mats = obj.data.materials
    if not len(mats):
        mats.append(mat)
    elif mats[0] != mat:
        mats[0] = mat
    if len(mats) > 1 or any(p.material_index for p in obj.data.polygons):
        import numpy as np

        obj.data.polygons.foreach_set("material_index", np.zeros(len(obj.data.polygons), dtype=np.int32))


def build_maps_material(obj, folder) -> MapsMaterial:
    """Load a maps folder onto a mesh object: images, material, assignment. Raises
    FaceLightError (one line) and leaves the scene unchanged on bad input."""
    t0 = time.perf_counter()
    folder = Path(folder).resolve()
    if obj is None or obj.type != "MESH":
        raise FaceLightError("no face mesh: import a capture (or select a mesh with a UV map) first")
    uv_name = uv_map_name(obj)
    files = check_maps_folder(folder)
    report = read_fit_json(folder)
    roughness, ior, source = material_params(folder, report)
    t1 = time.perf_counter()
    imgs = load_map_images(folder, obj.name, files)
    t2 = time.perf_counter()
    mat = _owned("material", obj.name)
    if mat is None:
        name = material_name(obj.name)
        clash = bpy.data.materials.get(name)
        if clash is not None:
            clash.name = name + " (old)"
        mat = bpy.data.materials.new(name)
        mat[PROP_MESH] = obj.name
    build_node_tree(mat, imgs, uv_name, roughness, ior)
    mat[PROP_MAPS_DIR] = str(folder)
    mat[PROP_PARAMS] = source
    mat["facelight_roughness"] = roughness
    mat["facelight_ior"] = ior
    assign_material(obj, mat)
    t3 = time.perf_counter()
    size = tuple(imgs["diffuse"].size)
    return MapsMaterial(mat, imgs, roughness, ior, source, report, size,
                        seconds={"check": t1 - t0, "images": t2 - t1, "material": t3 - t2, "total": t3 - t0})


__all__ = ["MAPS", "MapsMaterial", "build_maps_material", "check_maps_folder", "face_mesh", "load_map_images",
           "material_params", "read_fit_json"]
