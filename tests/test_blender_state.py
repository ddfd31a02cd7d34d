"""The Blender side's state and presentation (the PyPI bpy module).

- the overlay's labels avoid each other.
"""

from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy")

from blender_extension import submodule as _sub  # noqa: E402


def test_overlay_labels_avoid_each_other():
    """place_labels: spread-out quads keep the usual spots; crowded ones (a small photo) get labels
    that do not overlap, bar names before corner indices."""
    overlay = _sub("blender_render.annotation_overlay")
    BAR_LABEL_SPOTS, CORNER_LABEL_SPOTS, place_labels = (overlay.BAR_LABEL_SPOTS, overlay.CORNER_LABEL_SPOTS,
                                                         overlay.place_labels)

    def labels(spacing):
        out = []
        for b in range(6):  # 6 bars side by side, a quad of 4 corners each
            x0 = 100 + spacing * b
            quad = [(x0, 100), (x0 + 0.3 * spacing, 100), (x0 + 0.3 * spacing, 100 + spacing), (x0, 100 + spacing)]
            out += [(p, (6.0, 8.0), 2, CORNER_LABEL_SPOTS) for p in quad]
            out.append((quad[2], (34.0, 9.0), 0 if b == 3 else 1, BAR_LABEL_SPOTS))
        return out

    def boxes(lab, at):
        return [(x, y, x + w, y + h) for ((_, (w, h), _, _), p) in zip(lab, at) if p is not None for x, y in [p]]

    for spacing in (60.0, 12.0, 6.0, 2.0):
        lab = labels(spacing)
        at = place_labels(lab)
        b = boxes(lab, at)
        for i in range(len(b)):
            for j in range(i + 1, len(b)):
                bi, bj = b[i], b[j]
                assert bi[2] <= bj[0] or bj[2] <= bi[0] or bi[3] <= bj[1] or bj[3] <= bi[1], (spacing, i, j)
        assert at[5 * 3 + 4] is not None  # the active bar's name is always shown
        if spacing >= 12:  # room for every bar's name, the corner indices make way
            assert all(a is not None for (_, _, rank, _), a in zip(lab, at) if rank < 2)
        if spacing == 60:  # nothing crowded: every label shown, the names where they always were
            assert None not in at
            for (p, (w, h), rank, spots), a in zip(lab, at):
                if rank < 2:
                    assert a == (p[0] + spots[0][0] * w + spots[0][2], p[1] + spots[0][1] * h + spots[0][3])
    assert any(a is None for a in place_labels(labels(2.0)))  # crowded: some labels are left out
