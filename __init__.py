"""FaceLight: facial appearance capture with near-field LED-bar lighting (Blender extension).

register()/unregister() only; the operators and the scene's properties live in operators/, the
panels in panels/, the science in facelight_addon/ (no bpy) and the scene building in
blender_render/.
"""

import os

import bpy

from . import operators, panels
from .operators import props, status

classes = (*operators.classes, *panels.classes)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def menu_import(self, context):
    self.layout.operator(operators.capture.FACELIGHT_OT_import_capture.bl_idname,
                         text="FaceLight Capture (capture.json)")


# facelight_addon.appearance.specular_kernel.CACHE_DIR_ENV (not imported here: that imports numba)
NUMBA_CACHE_DIR_ENV = "FACELIGHT_NUMBA_CACHE_DIR"


def _numba_cache_in_user_folder():
    """numba's disk cache of the fit's kernel goes to this extension's user folder: the extension's
    own folder may be read-only (a system repository) and is replaced whole on update. A folder
    the user or a pipeline set stays."""
    if __package__.startswith("bl_ext."):  # installed as an extension (not the test suite's add-on)
        os.environ.setdefault(NUMBA_CACHE_DIR_ENV,
                              bpy.utils.extension_path_user(__package__, path="numba", create=True))


def register():
    _numba_cache_in_user_folder()
    _register_classes()
    for name, group in props.SCENE_PROPERTIES:
        setattr(bpy.types.Scene, name, bpy.props.PointerProperty(type=group))
    bpy.types.TOPBAR_MT_file_import.append(menu_import)
    bpy.app.handlers.load_post.append(status.on_load_post)


def unregister():
    if status.on_load_post in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(status.on_load_post)
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    for name, _ in reversed(props.SCENE_PROPERTIES):
        delattr(bpy.types.Scene, name)
    _unregister_classes()
