"""Blender UI panels: the "FaceLight" tab of the 3D viewport and Image Editor sidebars.

`classes`: every panel in registration order, which is the order of the tabs' panels.
"""

from . import capture, fit, lights

classes = (*capture.classes, *lights.classes, *fit.classes)
