"""Blender operators (thin: Blender data <-> core types, one call into blender_render or the core).

`classes`: every class of the package in registration order, the PropertyGroups (props.py) first.
"""

from . import annotate, capture, compare, fit, lights, props, report

classes = (*props.classes, *capture.classes, *lights.classes, *annotate.classes, *fit.classes, *compare.classes,
           *report.classes)
