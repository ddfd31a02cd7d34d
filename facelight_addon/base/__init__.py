"""The lowest layer: errors, atomic writes, vector helpers, batched small solves, the Blender gateway."""
