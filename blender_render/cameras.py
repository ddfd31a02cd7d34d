"""Create and read Blender camera objects from core `Camera`s (exact intrinsics, OpenCV axes)."""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from .core import import_names

BlenderCameraParams, Camera, from_blender, to_blender = import_names(
    "geometry.camera", "BlenderCameraParams", "Camera", "from_blender", "to_blender")


def apply_render_settings(scene: "bpy.types.Scene", p: BlenderCameraParams) -> None:
    """Resolution and pixel aspect live on the scene in Blender: set them for this camera."""
    r = scene.render
    r.resolution_x, r.resolution_y = p.resolution_x, p.resolution_y
    r.resolution_percentage = 100
    r.pixel_aspect_x, r.pixel_aspect_y = p.pixel_aspect_x, p.pixel_aspect_y


def apply_camera(obj: "bpy.types.Object", p: BlenderCameraParams) -> None:
    data = obj.data
    data.type = "PERSP"
    data.lens_unit = "MILLIMETERS"
    data.lens = p.lens_mm
    data.sensor_fit = p.sensor_fit
    data.sensor_width = p.sensor_width_mm
    data.sensor_height = p.sensor_height_mm
    data.shift_x, data.shift_y = p.shift_x, p.shift_y
    obj.matrix_world = Matrix(np.asarray(p.matrix_world).tolist())


def camera_object(cam: Camera, collection: "bpy.types.Collection", clip=(0.01, 100.0)) -> "bpy.types.Object":
    """A new camera object reproducing `cam`; the OpenCV data is kept as custom properties."""
    p = to_blender(cam)
    data = bpy.data.cameras.new(cam.name)
    data.clip_start, data.clip_end = clip
    obj = bpy.data.objects.new(cam.name, data)
    collection.objects.link(obj)
    apply_camera(obj, p)
    obj["facelight_K"] = cam.K.ravel().tolist()
    obj["facelight_distortion"] = cam.distortion.tolist()
    obj["facelight_resolution"] = [cam.width, cam.height]
    obj["facelight_pixel_aspect"] = [p.pixel_aspect_x, p.pixel_aspect_y]
    if cam.polarizer_angle_deg is not None:
        obj["facelight_polarizer_deg"] = float(cam.polarizer_angle_deg)
    return obj


def read_camera(obj: "bpy.types.Object", scene: "bpy.types.Scene" = None) -> Camera:
    """The pinhole camera a Blender camera object renders, at the resolution stored on it
    (or the scene's render resolution when it was not made by FaceLight)."""
    data = obj.data
    if "facelight_resolution" in obj:
        w, h = (int(v) for v in obj["facelight_resolution"])
        ax, ay = (float(v) for v in obj.get("facelight_pixel_aspect", (1.0, 1.0)))
    else:
        r = (scene or bpy.context.scene).render
        w, h = r.resolution_x * r.resolution_percentage // 100, r.resolution_y * r.resolution_percentage // 100
        ax, ay = r.pixel_aspect_x, r.pixel_aspect_y
    p = BlenderCameraParams(
        lens_mm=data.lens, sensor_fit=data.sensor_fit, sensor_width_mm=data.sensor_width,
        sensor_height_mm=data.sensor_height, shift_x=data.shift_x, shift_y=data.shift_y,
        resolution_x=w, resolution_y=h, pixel_aspect_x=ax, pixel_aspect_y=ay,
        matrix_world=np.array(obj.matrix_world, dtype=np.float64),
    )
    dist = np.array(obj.get("facelight_distortion", [0.0] * 5), dtype=np.float64)
    pol = obj.get("facelight_polarizer_deg")
    return from_blender(obj.name, p, dist, None if pol is None else float(pol))
