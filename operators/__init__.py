"""Blender operators (thin: Blender data <-> core types, one call into blender_render or the core)."""

from . import capture, properties, status

classes = (*properties.classes, *capture.classes)
