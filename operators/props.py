"""Every PropertyGroup of the extension, and what the Scene holds (`SCENE_PROPERTIES`).

`scene.facelight` (FACELIGHT_PG_capture): which capture is imported and what it holds;
`scene.facelight_lights` (FACELIGHT_PG_lights): the annotation state (a quad per camera and bar,
the sphere circles) and the reconstruction's options and results; `scene.facelight_fit`
(FACELIGHT_PG_fit): the appearance fit's options and results; `scene.facelight_compare`
(FACELIGHT_PG_compare): Render Comparison's. The names, types and defaults are what saved .blend
files and scripts read: keep them. `classes` lists the groups in registration order (the groups
others point to first); the extension's `register()` attaches `SCENE_PROPERTIES` to the Scene.
"""

from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from ..blender_render import images as photos
from .lights import redraw_editors
from .status import capture_info, frame_names

# --- scene.facelight: the imported capture --------------------------------------------------------
# Blender keeps only pointers to the strings of dynamic enum items: hold them here.
_ENUM_CACHE: dict[str, list] = {"camera": [], "frame": [], "bars": []}


def _camera_items(self, context):
    names = sorted({img[photos.PROP_CAMERA] for img in photos.capture_photos(self.capture_path)})
    _ENUM_CACHE["camera"] = [(n, n, f"Photos of camera {n}") for n in names] or [("NONE", "No photos", "")]
    return _ENUM_CACHE["camera"]


def _frame_items(self, context):
    seen = []
    for img in photos.capture_photos(self.capture_path):
        if img[photos.PROP_FRAME] not in seen:
            seen.append(img[photos.PROP_FRAME])
    items = [(f, "Mirror sphere" if f == photos.MIRROR_FRAME else f,
              "Mirror-sphere photo" if f == photos.MIRROR_FRAME else f"Frame {f}") for f in seen]
    _ENUM_CACHE["frame"] = items or [("NONE", "No photos", "")]
    return _ENUM_CACHE["frame"]


def show_image(context, img) -> int:
    """Show `img` in the current Image Editor, or else in every Image Editor of the screen."""
    space = getattr(context, "space_data", None)
    if space is not None and space.type == "IMAGE_EDITOR":
        space.image = img
        return 1
    shown = 0
    screen = getattr(context, "screen", None)
    for area in (screen.areas if screen else ()):
        if area.type == "IMAGE_EDITOR":
            area.spaces.active.image = img
            area.tag_redraw()
            shown += 1
    return shown


def _show_selected(self, context):
    img = photos.find_photo(self.capture_path, self.photo_camera, self.photo_frame)
    if img is not None:
        show_image(context, img)


class FACELIGHT_PG_capture(bpy.types.PropertyGroup):
    capture_path: StringProperty(name="Capture", description="Folder of the imported capture")
    capture_name: StringProperty(name="Name", description="Name of the imported capture (its folder name)")
    status: StringProperty(name="Status", default="No capture imported")
    collection: PointerProperty(name="Collection", type=bpy.types.Collection,
                                description="Root collection of the imported capture")
    n_cameras: IntProperty(name="Cameras", min=0)
    n_polarized: IntProperty(name="Cross-polarized cameras", min=0)
    n_bars: IntProperty(name="LED bars", min=0)
    n_frames: IntProperty(name="Frames", min=0)
    n_mirror_photos: IntProperty(name="Mirror-sphere photos", min=0)
    n_photos: IntProperty(name="Photos", min=0)
    n_vertices: IntProperty(name="Mesh vertices", min=0)
    has_annotations: BoolProperty(name="Annotations", description="mirror-sphere annotations file exists")
    has_lights: BoolProperty(name="lights.json", description="calibrated lights exist next to the capture")
    has_maps: BoolProperty(name="Maps", description="fitted appearance maps exist next to the capture")
    import_seconds: FloatProperty(name="Import time", unit="TIME_ABSOLUTE", min=0.0)
    photo_camera: EnumProperty(name="Camera", items=_camera_items, update=_show_selected,
                               description="Camera whose photo the Image Editor shows")
    photo_frame: EnumProperty(name="Frame", items=_frame_items, update=_show_selected,
                              description="Lighting condition (or the mirror sphere) to show")


# --- scene.facelight_lights: annotations and the reconstruction -----------------------------------
def _bar_items(self, context):
    scene = getattr(context, "scene", None)
    names = capture_info(scene.facelight.capture_path)["bars"] if scene else []
    _ENUM_CACHE["bars"] = [(n, n, f"Annotate the corners of bar {n}") for n in names] or [("NONE", "No bars", "")]
    return _ENUM_CACHE["bars"]


def _redraw(self, context):
    redraw_editors(context)


class FACELIGHT_PG_quad(bpy.types.PropertyGroup):
    """One bar's corners in one camera's mirror photo (OpenCV pixels, exact float64 as JSON)."""

    camera: StringProperty(name="Camera")
    bar: StringProperty(name="Bar")
    data: StringProperty(name="Corners", description="JSON: 4 entries [u, v] or null (not placed yet)")
    source: StringProperty(name="Source", description="clicked, detected or file")


class FACELIGHT_PG_circle(bpy.types.PropertyGroup):
    """The sphere's circle in one camera (kept from the annotations file or the detector)."""

    camera: StringProperty(name="Camera")
    data: StringProperty(name="Circle", description='JSON: {"center": [u, v], "radius": r}')


class FACELIGHT_PG_bar_result(bpy.types.PropertyGroup):
    residual_px: FloatProperty(name="Residual", description="RMS corner residual of the bar (pixels)")
    outlier: BoolProperty(name="Outlier")
    reason: StringProperty(name="Why flagged")
    name_source: StringProperty(name="Named by")


class FACELIGHT_PG_timing(bpy.types.PropertyGroup):
    seconds: FloatProperty(name="Seconds")


class FACELIGHT_PG_lights(bpy.types.PropertyGroup):
    quads: CollectionProperty(type=FACELIGHT_PG_quad)
    circles: CollectionProperty(type=FACELIGHT_PG_circle)
    active_bar: EnumProperty(name="Bar", items=_bar_items, update=_redraw,
                             description="Bar whose corners a click places")
    snap: BoolProperty(name="Snap to Corner", default=True,
                       description="Move a click to the sub-pixel corner of the bright reflection near it")
    snap_radius: IntProperty(name="Snap Radius", default=7, min=3, max=30, subtype="PIXEL",
                             description="Search window around a click (image pixels)")
    show_overlay: BoolProperty(name="Show Annotations", default=True, update=_redraw)
    show_reprojection: BoolProperty(name="Show Reconstruction", default=True, update=_redraw,
                                    description="Draw the reconstructed bars' reflections (reprojected)")
    dirty: BoolProperty(name="Unsaved Changes")
    annotations_source: StringProperty(name="Annotations", default="- none yet")
    base: StringProperty(name="Base", description="JSON of the annotations file as last loaded or saved: what a "
                         "save merges the state's changes against (empty: the state started empty)")
    base_file: StringProperty(name="Base File", description="The annotations file `base` was read from")
    point_lights: BoolProperty(name="Point Lights", default=False,
                               description="Also create each bar's point lights as POINT light objects")
    use_outline: BoolProperty(name="Refine on Outlines", default=True,
                              description="Stage 2: refine the bars against the reflections' outlines (slow)")
    use_faces: BoolProperty(name="Intensities from Faces", default=True,
                            description="Calibrate intensities on the cross-polarized face frames as well")
    running: BoolProperty(name="Running")
    progress: FloatProperty(name="Progress", min=0.0, max=1.0, subtype="FACTOR")
    progress_text: StringProperty(name="Stage")
    lights_path: StringProperty(name="lights.json", subtype="FILE_PATH")
    summary: StringProperty(name="Summary")
    median_residual: FloatProperty(name="Median residual (px)")
    bars: CollectionProperty(type=FACELIGHT_PG_bar_result)
    timings: CollectionProperty(type=FACELIGHT_PG_timing)


# --- scene.facelight_fit: the appearance fit ------------------------------------------------------
MODELS = (
    ("baseline", "Baseline", "Distant lights (the env map of lights.json), perfect polarization separation"),
    ("positional", "Positional", "Near-field point lights, perfect polarization separation"),
    ("polarized", "Polarized", "Near-field point lights, Mueller-calculus polarization"),
    ("full", "Full", "Polarized plus texture-space indirect light in the face's concavities"),
)
SEPARATION_FRESNEL = (
    ("p", "p-polarized", "The p-polarized Fresnel curve, as the paper describes the Riviere et al. baseline"),
    ("unpolarized", "Unpolarized", "Ordinary unpolarized Fresnel in the unfiltered views"),
)
RESOLUTIONS = tuple((str(r), str(r), f"{r} x {r} texels per map") for r in (256, 512, 1024, 2048, 4096))


class FACELIGHT_PG_fit_stage(bpy.types.PropertyGroup):
    seconds: FloatProperty(name="Seconds")
    depth: IntProperty(name="Depth", description="0: a stage of fit.json, 1: a part of the stage above")


class FACELIGHT_PG_fit_record(bpy.types.PropertyGroup):
    """The last fit of one model (`name`), from its fit.json."""

    resolution: IntProperty(name="Resolution")
    fit_error: FloatProperty(name="Fitted frames", precision=6, default=-1.0,
                             description="fit_rel_rmse: relative RMSE of the re-rendered fitted frames")
    holdout_error: FloatProperty(name="Held out", precision=6, default=-1.0,
                                 description="holdout_rel_rmse: relative RMSE of the held-out frames (-1: none)")
    holdout_frames: StringProperty(name="Held-out frames")
    folder: StringProperty(name="Maps folder")
    mtime: FloatProperty(name="Written", description="fit.json's modification time (s since the epoch)")


class FACELIGHT_PG_fit(bpy.types.PropertyGroup):
    model: EnumProperty(name="Model", items=MODELS, default="polarized",
                        description="Lighting model of the fit (docs: design.md, lighting models)")
    resolution: EnumProperty(name="Resolution", items=RESOLUTIONS, default="512",
                             description="Width and height of the fitted maps")
    lights_path: StringProperty(name="Lights", subtype="FILE_PATH",
                                description="lights.json to fit with (empty: the capture's lights.json)")
    out_dir: StringProperty(name="Output", subtype="DIR_PATH",
                            description="Folder the maps are written to (empty: the capture's maps/). "
                                        "Replaced whole when the fit completes")
    sss: BoolProperty(name="Subsurface Scattering", default=True,
                      description="Model subsurface scattering in the fit")
    estimate_roughness: BoolProperty(name="Estimate Roughness", default=True,  # the core's FitOptions default
                                     description="Search the global specular roughness (0.2-0.8) at the coarsest "
                                                 "level; off: use the value below")
    roughness: FloatProperty(name="Roughness", default=0.45, min=0.05, max=1.0, precision=3,
                             description="The fixed global specular roughness (GGX alpha = roughness^2)")
    separation_fresnel: EnumProperty(
        name="Fresnel", items=SEPARATION_FRESNEL, default="p",  # the core's FitOptions default
        description="Baseline and Positional: the Fresnel curve of the views without an analyzer")
    # the full model's indirect light (the core's FitOptions defaults)
    indirect_rays: IntProperty(name="Indirect Rays", default=64, min=1, soft_max=256,
                               description="Full: fixed rays per concave texel that gather the light the face sends "
                                           "itself")
    indirect_threshold: FloatProperty(name="Openness Below", default=0.9, min=0.05, max=1.0, precision=2,
                                      description="Full: only texels whose hemisphere is less open than this (the "
                                                  "share that sees no mesh) shoot rays; 1: every texel")
    apply_material: BoolProperty(name="Load Result", default=True,
                                 description="Build the material from the fitted maps on the face mesh")
    maps_dir: StringProperty(name="Maps", subtype="DIR_PATH",
                             description="Maps folder Load Maps reads (empty: the fit's output folder)")
    holdout: StringProperty(name="Hold Out",
                            description="Frames left out of the fit and only scored (names, comma separated): "
                                        "their re-render error is the held-out error")
    # results (written by the operators, shown read-only in the panel)
    running: BoolProperty(name="Running")
    progress: FloatProperty(name="Progress", min=0.0, max=1.0, subtype="FACTOR")
    progress_text: StringProperty(name="Stage")
    stages: CollectionProperty(type=FACELIGHT_PG_fit_stage)
    total_seconds: FloatProperty(name="Fit time", unit="TIME_ABSOLUTE")
    final_error: FloatProperty(name="Final error", precision=6)
    error_label: StringProperty(name="Final error is", description="What the final error measures (from fit.json)")
    holdout_error: FloatProperty(name="Held-out error", precision=6, default=-1.0,
                                 description="Relative RMSE on held-out frames (-1: none held out)")
    fitted_model: StringProperty(name="Fitted model")
    fitted_resolution: IntProperty(name="Fitted resolution")
    fitted_roughness: StringProperty(name="Roughness", description="The roughness of the fit (fit.json)")
    peak_memory_mb: FloatProperty(name="Peak memory (MB)")
    loaded_maps: StringProperty(name="Loaded maps", description="Maps folder the material shows")
    material_summary: StringProperty(name="Material")
    records: CollectionProperty(type=FACELIGHT_PG_fit_record, description="The last fit of each model")


# --- scene.facelight_compare: Render Comparison ---------------------------------------------------
_COMPARE_FRAMES: list = []  # Blender keeps only pointers to dynamic enum strings: hold them here


def _compare_frame_items(self, context):
    scene = getattr(context, "scene", None)
    names = frame_names(scene.facelight.capture_path) if scene is not None else []
    _COMPARE_FRAMES[:] = [(n, n, f"Compare frame {n}") for n in names] or [("NONE", "No frames", "")]
    return _COMPARE_FRAMES


class FACELIGHT_PG_compare(bpy.types.PropertyGroup):
    frame: EnumProperty(name="Frame", items=_compare_frame_items, description="Frame (lighting condition) to render")
    samples: IntProperty(name="Samples", default=32, min=1, soft_max=512,
                         description="Cycles samples per pixel of each of the two renders")
    # results
    running: BoolProperty(name="Running")
    progress: FloatProperty(name="Progress", min=0.0, max=1.0, subtype="FACTOR")
    progress_text: StringProperty(name="Progress text")
    camera: StringProperty(name="Camera", description="Camera of the last comparison")
    compared_frame: StringProperty(name="Compared frame", description="Frame of the last comparison")
    rmse_rel: FloatProperty(name="RMSE", default=-1.0, description="RMSE over face pixels / photo mean (-1: none)")
    bias_rel: FloatProperty(name="Bias", description="(mean render - mean photo) / mean photo over face pixels")
    seconds: FloatProperty(name="Seconds")
    image: StringProperty(name="Image", description="Name of the loaded comparison image")


class FACELIGHT_PG_report(bpy.types.PropertyGroup):
    open_browser: BoolProperty(name="Open in Browser", default=True,
                               description="Open index.html in the system browser when the report is written")
    # results
    running: BoolProperty(name="Running")
    progress: FloatProperty(name="Progress", min=0.0, max=1.0, subtype="FACTOR")
    progress_text: StringProperty(name="Progress text")
    index: StringProperty(name="Report", subtype="FILE_PATH", description="index.html of the last report")
    fits: IntProperty(name="Fits", description="Fits in the last report")
    seconds: FloatProperty(name="Seconds")


#: Registration order: the groups a Pointer- or CollectionProperty points to before the group holding it.
classes = (FACELIGHT_PG_capture, FACELIGHT_PG_quad, FACELIGHT_PG_circle, FACELIGHT_PG_bar_result, FACELIGHT_PG_timing,
           FACELIGHT_PG_lights, FACELIGHT_PG_fit_stage, FACELIGHT_PG_fit_record, FACELIGHT_PG_fit, FACELIGHT_PG_compare,
           FACELIGHT_PG_report)
#: The Scene's pointers to the groups, attached by register() in this order (and removed in reverse).
SCENE_PROPERTIES = (("facelight", FACELIGHT_PG_capture), ("facelight_lights", FACELIGHT_PG_lights),
                    ("facelight_fit", FACELIGHT_PG_fit), ("facelight_compare", FACELIGHT_PG_compare),
                    ("facelight_report", FACELIGHT_PG_report))
