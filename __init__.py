"""FaceLight: facial appearance capture with near-field LED-bar lighting (Blender extension).

register()/unregister() only; the operators live in operators/, the panels in panels/, the
science in facelight_addon/ (no bpy) and the scene building in blender_render/.
"""

import bpy

from . import operators, panels
from .operators import annotate as _annotate
from .operators import compare as _compare
from .operators import fit as _fit
from .operators import lights as _lights
from .panels import fit as _fit_panels
from .panels import lights as _lights_panels

classes = (*operators.classes, *panels.classes, *_lights.classes, *_annotate.classes, *_lights_panels.classes,
           *_fit.classes, *_compare.classes, *_fit_panels.classes)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def menu_import(self, context):
    self.layout.operator(operators.capture.FACELIGHT_OT_import_capture.bl_idname,
                         text="FaceLight Capture (capture.json)")


def register():
    _register_classes()
    bpy.types.Scene.facelight = bpy.props.PointerProperty(type=operators.properties.FACELIGHT_PG_capture)
    bpy.types.Scene.facelight_lights = bpy.props.PointerProperty(type=_lights.FACELIGHT_PG_lights)
    bpy.types.Scene.facelight_fit = bpy.props.PointerProperty(type=_fit.FACELIGHT_PG_fit)
    bpy.types.Scene.facelight_compare = bpy.props.PointerProperty(type=_compare.FACELIGHT_PG_compare)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)
    bpy.app.handlers.load_post.append(operators.status.on_load_post)


def unregister():
    if operators.status.on_load_post in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(operators.status.on_load_post)
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    del bpy.types.Scene.facelight_compare
    del bpy.types.Scene.facelight_fit
    del bpy.types.Scene.facelight_lights
    del bpy.types.Scene.facelight
    _unregister_classes()
