"""Cycles renders of a synthetic capture (bpy side of facelight_addon.synth).

Route (verified in bpy 5.0.1, see docs/synthetic-captures.md): per camera two face renders to a
multilayer EXR, each with one light group per LED-bar pair (`view_layer.lightgroups`,
`object.lightgroup`): a diffuse-only render (Principled with Specular IOR Level 0) and a
specular-only render (black Base Color; Normal and Position passes too). `render(write_still=True)`
with media_type 'MULTI_LAYER_IMAGE' writes every enabled pass as its own part
('ViewLayer.Combined_pair03', ...). With settings.twin_seed, the same two renders again with that
seed (independent noise: the all-on photo and the noise twin, facelight_addon.synth). Plus one
mirror-sphere render per camera (all bars on).

skin "principled-sss" (facelight_addon.synth.principled): one Principled material with random-walk
subsurface scattering, and one render per camera and frame (only that frame's bars on): the
unpolarized views keep the Combined pass, the cross-polarized ones also write the Diffuse and
Glossy passes and Position/Normal (the core composes their photos).

Deterministic: fixed seed, no adaptive sampling, no denoising, box pixel filter 1 px, no
clamping, view transform 'Standard', 32-bit float EXR.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from .cameras import apply_render_settings, camera_object
from .core import import_names, module

FaceLightError = module("base.errors").FaceLightError
to_blender = module("geometry.camera").to_blender
outline_pixels = module("lights.mirror_sphere").outline_pixels
render_seeds = module("synth.principled").render_seeds
RawRenders, SceneSpec = import_names("synth.scene", "RawRenders", "SceneSpec")

VIEW_LAYER = "ViewLayer"


def ensure_nodes(idblock):
    """Node tree of a material/world: always there in Blender 5.0 (`use_nodes` is deprecated),
    switched on explicitly in older versions."""
    if getattr(idblock, "node_tree", None) is None:
        idblock.use_nodes = True
    return idblock.node_tree


# --- scene set-up ----------------------------------------------------------------------------------
def reset_scene() -> "bpy.types.Scene":
    """An empty factory scene. Not read_factory_settings: that also resets the preferences, which
    disables every extension, and Blender then removes their wheels from the shared
    extensions/.local folder, the FaceLight wheels the artist's own Blender (and a batch's other
    steps) import from (seen in Blender 4.3). The preferences are not the scene's business."""
    bpy.ops.wm.read_homefile(use_factory_startup=True, use_empty=True)
    scene = bpy.context.scene
    scene.view_layers[0].name = VIEW_LAYER
    world = bpy.data.worlds.new("black")
    bg = ensure_nodes(world).nodes.get("Background")
    if bg is not None:
        bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
        bg.inputs["Strength"].default_value = 0.0
    scene.world = world
    return scene


def deterministic_cycles(scene, samples: int, seed: int, max_bounces=4, diffuse_bounces=3, glossy_bounces=2,
                         threads: int = 0) -> None:
    """Cycles CPU settings for reproducible, unbiased, linear renders."""
    scene.render.engine = "CYCLES"
    c = scene.cycles
    c.device = "CPU"
    c.samples = int(samples)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.seed = int(seed)
    c.use_animated_seed = False
    c.pixel_filter_type = "BOX"
    c.filter_width = 1.0
    c.sample_clamp_direct = 0.0
    c.sample_clamp_indirect = 0.0
    c.blur_glossy = 0.0
    c.caustics_reflective = True
    c.caustics_refractive = True
    c.max_bounces = int(max_bounces)
    c.diffuse_bounces = int(diffuse_bounces)
    c.glossy_bounces = int(glossy_bounces)
    c.transmission_bounces = 0
    c.volume_bounces = 0
    c.transparent_max_bounces = 0
    c.use_light_tree = True
    if hasattr(c, "use_guiding"):
        c.use_guiding = False
    scene.render.film_transparent = True  # alpha = coverage (for the Normal/Position passes)
    scene.render.threads_mode = "FIXED" if threads else "AUTO"
    if threads:
        scene.render.threads = int(threads)
    vs = scene.view_settings
    vs.view_transform = "Standard"
    vs.look = "None"
    vs.exposure = 0.0
    vs.gamma = 1.0
    im = scene.render.image_settings
    if hasattr(im, "media_type"):  # Blender 5.0+; 4.x lists OPEN_EXR_MULTILAYER among the file formats
        im.media_type = "MULTI_LAYER_IMAGE"
    im.file_format = "OPEN_EXR_MULTILAYER"
    im.color_depth = "32"
    im.exr_codec = "ZIP"
    scene.render.use_compositing = False
    scene.render.use_sequencer = False


def image_from_array(name: str, array: np.ndarray, colorspace: str) -> "bpy.types.Image":
    """A float image from (H, W[, C]) pixels, row 0 = top (Blender stores rows bottom-up)."""
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    h, w, c = a.shape
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = a if c >= 3 else np.repeat(a[..., :1], 3, axis=-1)
    img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    img.colorspace_settings.name = colorspace
    img.pixels.foreach_set(np.flipud(rgba).ravel())
    img.pack()
    return img


def mesh_object(name: str, vertices, faces, uvs, face_uvs, collection) -> "bpy.types.Object":
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(vertices, dtype=np.float64).tolist(), [], np.asarray(faces, dtype=np.int64).tolist())
    uv = me.uv_layers.new(name="UVMap")
    loops_uv = np.asarray(uvs, dtype=np.float32)[np.asarray(face_uvs).ravel()]  # loops follow face order
    uv.data.foreach_set("uv", loops_uv.ravel())
    me.polygons.foreach_set("use_smooth", np.ones(len(me.polygons), dtype=bool))
    me.validate()
    me.update()
    obj = bpy.data.objects.new(name, me)
    collection.objects.link(obj)
    return obj


def _principled(nodes, roughness: float, ior: float):
    p = nodes.new("ShaderNodeBsdfPrincipled")
    p.distribution = "GGX"
    p.subsurface_method = "BURLEY"
    p.inputs["Roughness"].default_value = roughness
    p.inputs["IOR"].default_value = ior
    p.inputs["Metallic"].default_value = 0.0
    p.inputs["Diffuse Roughness"].default_value = 0.0
    p.inputs["Subsurface Weight"].default_value = 0.0
    p.inputs["Specular Tint"].default_value = (1.0, 1.0, 1.0, 1.0)
    p.inputs["Transmission Weight"].default_value = 0.0
    p.inputs["Coat Weight"].default_value = 0.0
    p.inputs["Sheen Weight"].default_value = 0.0
    p.inputs["Emission Strength"].default_value = 0.0
    p.inputs["Anisotropic"].default_value = 0.0
    return p


def _texture(nodes, links, image, uvmap):
    t = nodes.new("ShaderNodeTexImage")
    t.image = image
    t.interpolation = "Linear"
    t.extension = "EXTEND"
    links.new(uvmap.outputs["UV"], t.inputs["Vector"])
    return t


def head_materials(spec: SceneSpec):
    """(diffuse-only material, specular-only material) sharing the normal map."""
    maps = spec.maps
    return maps_materials(maps.diffuse, maps.specular, maps.normal_tangent, spec.roughness, spec.ior,
                          spec.specular_scale)


def maps_materials(diffuse, specular, normal_tangent, roughness: float, ior: float, specular_scale: float,
                   prefix: str = "gt", name: str = "head"):
    """(diffuse-only, specular-only) materials from map arrays (row 0 = top), the Principled
    mapping of docs/synthetic-captures.md; the specular closure is weighted by specular / specular_scale."""
    img_d = image_from_array(f"{prefix}_diffuse", diffuse, "Linear Rec.709")
    img_s = image_from_array(f"{prefix}_specular", specular / specular_scale, "Non-Color")
    img_n = image_from_array(f"{prefix}_normal_tangent", normal_tangent, "Non-Color")
    out = []
    for kind in ("diffuse", "specular"):
        mat = bpy.data.materials.new(f"{name}_{kind}")
        tree = ensure_nodes(mat)
        nodes, links = tree.nodes, tree.links
        nodes.clear()
        uvmap = nodes.new("ShaderNodeUVMap")
        uvmap.uv_map = "UVMap"
        nmap = _normal_map(nodes, links, img_n, uvmap)
        p = _principled(nodes, roughness, ior)
        links.new(nmap.outputs["Normal"], p.inputs["Normal"])
        output = nodes.new("ShaderNodeOutputMaterial")
        output.target = "CYCLES"
        if kind == "diffuse":
            links.new(_texture(nodes, links, img_d, uvmap).outputs["Color"], p.inputs["Base Color"])
            p.inputs["Specular IOR Level"].default_value = 0.0
            links.new(p.outputs["BSDF"], output.inputs["Surface"])
        else:
            p.inputs["Base Color"].default_value = (0.0, 0.0, 0.0, 1.0)
            p.inputs["Specular IOR Level"].default_value = 0.5
            mix = nodes.new("ShaderNodeMixShader")  # input 1 left empty: weight (1 - fac) of nothing
            links.new(_texture(nodes, links, img_s, uvmap).outputs["Color"], mix.inputs["Fac"])
            links.new(p.outputs["BSDF"], mix.inputs[2])
            links.new(mix.outputs["Shader"], output.inputs["Surface"])
        out.append(mat)
    return out


def principled_sss_material(diffuse, level, normal_tangent, roughness: float, ior: float, subsurface,
                            prefix: str = "gt", name: str = "head_principled_sss"):
    """One Principled material from map arrays (row 0 = top): Base Color = diffuse, Specular IOR
    Level = `level` (the core's synth.principled.specular_level), the normal map, and
    random-walk subsurface scattering (`subsurface`: synth.scene.Subsurface)."""
    img_d = image_from_array(f"{prefix}_diffuse", diffuse, "Linear Rec.709")
    img_l = image_from_array(f"{prefix}_specular_level", level, "Non-Color")
    img_n = image_from_array(f"{prefix}_normal_tangent", normal_tangent, "Non-Color")
    mat = bpy.data.materials.new(name)
    tree = ensure_nodes(mat)
    nodes, links = tree.nodes, tree.links
    nodes.clear()
    uvmap = nodes.new("ShaderNodeUVMap")
    uvmap.uv_map = "UVMap"
    p = _principled(nodes, roughness, ior)
    links.new(_normal_map(nodes, links, img_n, uvmap).outputs["Normal"], p.inputs["Normal"])
    links.new(_texture(nodes, links, img_d, uvmap).outputs["Color"], p.inputs["Base Color"])
    links.new(_texture(nodes, links, img_l, uvmap).outputs["Color"], p.inputs["Specular IOR Level"])
    p.subsurface_method = subsurface.method
    p.inputs["Subsurface Weight"].default_value = subsurface.weight
    p.inputs["Subsurface Radius"].default_value = tuple(subsurface.radius_m)
    p.inputs["Subsurface Scale"].default_value = subsurface.scale
    p.inputs["Subsurface IOR"].default_value = subsurface.ior
    p.inputs["Subsurface Anisotropy"].default_value = subsurface.anisotropy
    output = nodes.new("ShaderNodeOutputMaterial")
    output.target = "CYCLES"
    links.new(p.outputs["BSDF"], output.inputs["Surface"])
    return mat


def _normal_map(nodes, links, image, uvmap):
    """Tangent-space Normal Map node on "UVMap" (Blender's MikkTSpace tangents) fed by `image`."""
    nmap = nodes.new("ShaderNodeNormalMap")
    nmap.space = "TANGENT"
    nmap.uv_map = "UVMap"
    nmap.inputs["Strength"].default_value = 1.0
    links.new(_texture(nodes, links, image, uvmap).outputs["Color"], nmap.inputs["Color"])
    return nmap


def mirror_material():
    mat = bpy.data.materials.new("perfect_mirror")
    tree = ensure_nodes(mat)
    nodes, links = tree.nodes, tree.links
    nodes.clear()
    g = nodes.new("ShaderNodeBsdfGlossy")  # reflectance = colour at every angle (no Fresnel)
    g.distribution = "GGX"  # roughness 0: a perfect mirror whatever the distribution
    g.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    g.inputs["Roughness"].default_value = 0.0
    output = nodes.new("ShaderNodeOutputMaterial")
    links.new(g.outputs["BSDF"], output.inputs["Surface"])
    return mat


def area_light(name: str, width: float, height: float, radiance_rgb, matrix_world, collection,
               lightgroup: str | None = None) -> "bpy.types.Object":
    """A one-sided rectangular area light of radiance `radiance_rgb` (photo units).

    Blender: radiance = colour * power / (pi * w * h) with `normalize` on (checked by
    tests/test_cycles_units.py), so power = pi * w * h * max(L) and colour = L / max(L).
    Emits along the object's local -Z; local X = width, Y = height.
    """
    L = np.asarray(radiance_rgb, dtype=np.float64)
    ref = float(L.max())
    data = bpy.data.lights.new(name, "AREA")
    data.shape = "RECTANGLE"
    data.size, data.size_y = float(width), float(height)
    data.energy = float(np.pi * width * height * ref)
    data.color = tuple((L / ref).tolist())
    if hasattr(data, "normalize"):  # Blender 4.4+; before it, power is always normalized by the area
        data.normalize = True
    data.spread = np.pi
    if hasattr(data, "exposure"):  # Blender 4.4+
        data.exposure = 0.0
    if hasattr(data, "use_temperature"):
        data.use_temperature = False
    data.use_shadow = True
    obj = bpy.data.objects.new(name, data)
    collection.objects.link(obj)
    obj.matrix_world = Matrix(np.asarray(matrix_world).tolist())
    obj.visible_camera = False  # the photos do not show the bars themselves
    if lightgroup:
        obj.lightgroup = lightgroup
    return obj


def set_passes(view_layer, geometry: bool) -> None:
    view_layer.use_pass_combined = True
    view_layer.use_pass_normal = geometry
    view_layer.use_pass_position = geometry


@contextlib.contextmanager
def _stdout_silenced(enabled: bool = True):
    """Send file descriptor 1 to /dev/null (Cycles logs every render there; progress goes to
    stderr through the caller's callback)."""
    if not enabled:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def _border_to_sphere(scene, cam, rig, margin_px: float = 4.0) -> None:
    """Render border around the mirror sphere's image (Blender's border: normalized, origin
    bottom-left). Pixels outside are left black: mirror photos are used only inside the sphere's
    image, and the border halves the cost of their many samples."""
    uv = outline_pixels(cam, rig.sphere_center, rig.sphere_radius, n=360)
    lo = np.maximum(uv.min(axis=0) - margin_px, -0.5)
    hi = np.minimum(uv.max(axis=0) + margin_px, [cam.width - 0.5, cam.height - 0.5])
    r = scene.render
    r.use_border, r.use_crop_to_border = True, False
    r.border_min_x = float((lo[0] + 0.5) / cam.width)
    r.border_max_x = float((hi[0] + 0.5) / cam.width)
    r.border_min_y = float(1.0 - (hi[1] + 0.5) / cam.height)
    r.border_max_y = float(1.0 - (lo[1] + 0.5) / cam.height)


def render_to(scene, path: Path, quiet: bool = False) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scene.render.filepath = str(path)
    scene.render.use_file_extension = False
    with _stdout_silenced(quiet):
        bpy.ops.render.render(write_still=True)
    if not path.exists():
        raise RuntimeError(f"Cycles did not write {path}")
    return path


def render_capture(spec: SceneSpec, progress=lambda s: None, on_camera=None) -> RawRenders:
    """Every raw render of a synthetic capture into spec.out_dir (see module docstring).

    `on_camera(camera, paths)`, when given, runs after each camera's renders (the core composes
    that camera's photos and may delete the files). Skin "facelight": paths {"diffuse", "specular",
    "mirror"} (with settings.twin_seed also "diffuse_twin" and "specular_twin"); "principled-sss":
    {"pairs": {pair: path}, "twin": {pair: path}, "all_on": path, "mirror": path}.
    """
    st = spec.settings
    if not bpy.app.background:
        raise FaceLightError("synthetic captures reset Blender to factory settings: run them headless "
                           "(python -m facelight_addon synth, or blender --background)")
    scene = reset_scene()
    deterministic_cycles(scene, st.samples, st.seed, st.max_bounces, st.diffuse_bounces, st.glossy_bounces, st.threads)
    principled = spec.skin == "principled-sss"
    head, sphere, bars = _build_scene(scene, spec, principled)
    face_renders = _principled_face_renders if principled else _component_face_renders
    out = RawRenders({}, {}, {}, {})
    t_face = t_mirror = 0.0
    for cam in spec.rig.cameras:
        cam_obj = camera_object(cam, scene.collection)
        scene.camera = cam_obj
        apply_render_settings(scene, to_blender(cam))
        head.hide_render, sphere.hide_render = False, True
        t0 = time.perf_counter()
        paths = face_renders(scene, spec, cam, head, bars, progress, out)
        t_face += time.perf_counter() - t0
        scene.cycles.seed = int(st.seed)
        head.hide_render, sphere.hide_render = True, False
        scene.cycles.samples = st.mirror_samples
        set_passes(scene.view_layers[VIEW_LAYER], geometry=False)
        progress(f"render {cam.name} mirror sphere ({st.mirror_samples} spp)")
        t0 = time.perf_counter()
        _border_to_sphere(scene, cam, spec.rig)  # only the sphere's pixels are not black: skip the rest
        out.mirror[cam.name] = render_to(scene, spec.out_dir / f"{cam.name}_mirror.exr", st.quiet)
        scene.render.use_border = False
        t_mirror += time.perf_counter() - t0
        if on_camera is not None:
            on_camera(cam, {**paths, "mirror": out.mirror[cam.name]})
    out.seconds = {"face_renders": t_face, "mirror_renders": t_mirror}
    return out


def _build_scene(scene, spec: SceneSpec, principled: bool):
    """The head (its material), the hidden mirror sphere and the bars as area lights: (head,
    sphere, {bar name: light object}). The component route adds one light group per pair."""
    col = scene.collection
    m = spec.mesh
    head = mesh_object("head", m.vertices, m.faces, m.uvs, m.face_uvs, col)
    if principled:
        maps = spec.maps
        head.data.materials.append(principled_sss_material(maps.diffuse, maps.specular / spec.specular_scale,
                                                           maps.normal_tangent, spec.roughness, spec.ior,
                                                           spec.subsurface))
        scene.render.use_persistent_data = True  # many renders of one scene: keep Cycles's data between them
    else:
        mat_d, mat_s = head_materials(spec)
        head.data.materials.append(mat_d)
        head["facelight_materials"] = [mat_d.name, mat_s.name]
    rig = spec.rig
    bpy.ops.mesh.primitive_uv_sphere_add(segments=256, ring_count=128, radius=rig.sphere_radius,
                                         location=tuple(rig.sphere_center.tolist()))
    sphere = bpy.context.active_object
    sphere.name = "mirror_sphere"
    sphere.data.polygons.foreach_set("use_smooth", np.ones(len(sphere.data.polygons), dtype=bool))
    sphere.data.update()
    sphere.data.materials.append(mirror_material())
    sphere.hide_render = True
    pair_of = {}
    if not principled:
        view_layer = scene.view_layers[VIEW_LAYER]
        for name in spec.pair_names:
            view_layer.lightgroups.add(name=name)
        pair_of = {b: name for name, bars in rig.pairs for b in bars}
    bars = {b.name: area_light(b.name, b.width, b.height, b.radiance, b.matrix_world(), col, pair_of.get(b.name))
            for b in rig.bars}
    return head, sphere, bars


def _component_face_renders(scene, spec: SceneSpec, cam, head, bars, progress, out: RawRenders) -> dict:
    """The facelight route: the diffuse-only and specular-only renders of one camera (light groups
    per pair), and with settings.twin_seed both again with that seed."""
    st = spec.settings
    view_layer = scene.view_layers[VIEW_LAYER]
    mat_d, mat_s = (bpy.data.materials[n] for n in head["facelight_materials"])
    scene.cycles.samples = st.samples
    twin = {}
    for seed, suffix in ((st.seed, ""),) + (((st.twin_seed, "_twin"),) if st.twin_seed is not None else ()):
        scene.cycles.seed = int(seed)
        for kind, mat in (("diffuse", mat_d), ("specular", mat_s)):
            head.data.materials[0] = mat
            set_passes(view_layer, geometry=(kind == "specular"))
            progress(f"render {cam.name} {kind}{suffix.replace('_', ' ')} ({cam.width}x{cam.height}, "
                     f"{st.samples} spp, seed {seed})")
            path = render_to(scene, spec.out_dir / f"{cam.name}_{kind}{suffix}.exr", st.quiet)
            if suffix:
                twin[f"{kind}{suffix}"] = path
            else:
                getattr(out, kind)[cam.name] = path
    return {"diffuse": out.diffuse[cam.name], "specular": out.specular[cam.name], **twin}


def _set_principled_passes(view_layer, cross: bool) -> None:
    """Combined; a cross-polarized view also the Diffuse and Glossy passes (Color, Direct,
    Indirect) and Position/Normal, from which the core makes its photo."""
    set_passes(view_layer, geometry=cross)
    for kind in ("diffuse", "glossy"):
        for part in ("direct", "indirect", "color"):
            setattr(view_layer, f"use_pass_{kind}_{part}", cross)


def _principled_face_renders(scene, spec: SceneSpec, cam, head, bars, progress, out: RawRenders) -> dict:
    """The principled-sss route: one render per pair (only its bars on), the all-on render, and
    the twin's pair renders (synth.principled.render_seeds)."""
    st = spec.settings
    seeds = render_seeds(st.seed, st.twin_seed, len(spec.pair_names))
    _set_principled_passes(scene.view_layers[VIEW_LAYER], cam.polarizer_angle_deg is not None)
    scene.cycles.samples = st.pair_samples
    pairs = dict(spec.rig.pairs)
    jobs = [("pairs", n, pairs[n], seeds["pairs"][k], "") for k, n in enumerate(spec.pair_names)]
    jobs.append(("all_on", "all_on", list(bars), seeds["all_on"], ""))
    jobs += [("twin", n, pairs[n], seeds["twin"][k], "_twin") for k, n in enumerate(spec.pair_names)
             if seeds["twin"]]
    paths: dict = {"pairs": {}, "twin": {}}
    for group, name, lit, seed, suffix in jobs:
        for bar_name, obj in bars.items():
            obj.hide_render = bar_name not in lit
        scene.cycles.seed = int(seed)
        progress(f"render {cam.name} {name}{suffix.replace('_', ' ')} ({cam.width}x{cam.height}, "
                 f"{st.pair_samples} spp, seed {seed})")
        path = render_to(scene, spec.out_dir / f"{cam.name}_{name}{suffix}.exr", st.quiet)
        if group == "all_on":
            paths["all_on"] = path
        else:
            paths[group][name] = path
    for obj in bars.values():
        obj.hide_render = False
    _set_principled_passes(scene.view_layers[VIEW_LAYER], cross=False)
    return paths
