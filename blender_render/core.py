"""The one way from the Blender side to the core (`facelight_addon`).

The core is the sibling package of `blender_render`: `<extension>.facelight_addon` inside the
installed extension (this package is then `bl_ext.<repo>.facelight.blender_render`), the top-level
`facelight_addon` when the repository runs itself (the CLI, the tests, the child Blender of Render
Comparison), where `blender_render` is top-level too. The core's name is worked out here, once, from
this module's own package; a core module is imported when it is first asked for (Python keeps it).
This is the glTF add-on's split between its pure `io/` half and its `bpy` half, which reaches the
pure half through one place; the core's way back is `facelight_addon.base.blender_side`.

blender_render takes the names it needs from the core's light modules (no scipy, no numba) at
module top (`import_names`, the `from ... import` of this place), and the heavy modules (the corner
snapper, the calibration, the fit) inside the function that needs them (`module`), so that
registering the extension imports neither. operators/ and panels/ run only inside the extension and
import the core's light modules with relative imports; they use `module` for the heavy ones.
"""

from __future__ import annotations

import importlib
from types import ModuleType

#: The core package's import name: beside this package (resolved once, without importing it).
PACKAGE = f"{__package__.rpartition('.')[0]}.facelight_addon".lstrip(".")


def module(name: str, what: str | None = None) -> ModuleType:
    """The core module `name` ("io.capture", "lights.corner_snap"), imported on first use.

    With `what` ("the appearance fit"), a module that cannot be imported (a bundled wheel missing
    from this build) raises the core's FaceLightError "<what> is not available in this build (...)",
    one line for a report, instead of ImportError."""
    try:
        return importlib.import_module(f"{PACKAGE}.{name}")
    except ImportError as err:
        if what is None:
            raise
        raise importlib.import_module(f"{PACKAGE}.base.errors").FaceLightError(
            f"{what} is not available in this build ({err})") from None


def import_names(name: str, *names: str) -> tuple:
    """`from <core>.<name> import <names>`: the names, in the order given."""
    found = module(name)
    return tuple(getattr(found, n) for n in names)
