"""The Blender side's state and presentation (the PyPI bpy module).

- progress lines an artist reads, from the core's wording;
- the overlay's labels avoid each other.
"""

from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy")

from blender_extension import ext, submodule as _sub  # noqa: E402,F401  (ext: a fixture)


# --- progress in words --------------------------------------------------------------------------------------
def test_progress_reads_the_core_messages(ext):
    """The core's progress messages, worded as run_fit and run_calibrate word them today (a real run's
    lines are checked in test_reconstruct_twice_replaces_its_lights and tests/test_blender_fit.py)."""
    from facelight_addon.calibrate import CalibrateOptions

    progress = _sub("operators.progress")
    fit = progress.FitProgress([256, 512])
    seen = [fit.update(f, m) for f, m in (
        (0.0, "level 256: bake"), (0.0, "level 256: specular pass on 8192 texels"),
        (0.0, "roughness search on 8192 texels over 0.20..0.80"),
        (0.02, "level 256: 256/0 iteration 5: cost 2.65468e+06"),  # the example, before any tile
        (0.25, "level 256: tile 2/2"), (0.30, "level 256: 256/1 iteration 3: cost 1.2e+06"),
        (0.5, "level 512: bake"), (0.1, "level 512: tile 1/5"))]
    assert [p.text for p in seen] == [
        "Fitting 256² (level 1 of 2) · baking texels",
        "Fitting 256² (level 1 of 2) · specular pass on 8192 texels",
        "Fitting 256² (level 1 of 2) · searching the roughness 0.20-0.80",
        "Fitting 256² (level 1 of 2) · solving, iteration 5",
        "Fitting 256² (level 1 of 2) · tile 2 of 2 · lighting terms",
        "Fitting 256² (level 1 of 2) · tile 2 of 2 · solving, pass 2 iteration 3",
        "Fitting 512² (level 2 of 2) · baking texels",
        "Fitting 512² (level 2 of 2) · tile 1 of 5 · lighting terms"]
    assert [p.stage for p in seen] == ["bake_visibility", "specular_pass", "specular_pass", "solve", "terms", "solve",
                                       "bake_visibility", "terms"]
    assert [p.fraction for p in seen][-2:] == [0.5, 0.5]  # never back
    assert seen[3].line() == "Fitting 256² (level 1 of 2) · solving, iteration 5 · 2 %"
    assert all(p.stage in progress.STAGES for p in seen)

    cal = progress.CalibrateProgress(CalibrateOptions(outline=True))
    got = [cal.update(m) for m in ("geometry from 96 corners in 3 views", "  corners: 4 bars, rms 0.1 px",
                                    "refining against the reflections' outlines", "warning: bar07 moved 2 mm",
                                    "calibrating point-light intensities", "something new")]
    assert [(p.text, round(100 * p.fraction)) for p in got] == [
        ("Reconstructing lights (step 1 of 3) · bars from corners", 0),
        ("Reconstructing lights (step 1 of 3) · bars from corners", 0),
        ("Reconstructing lights (step 2 of 3) · outline refinement", 6),
        ("Reconstructing lights (step 2 of 3) · outline refinement", 6),
        ("Reconstructing lights (step 3 of 3) · intensities", 82),
        ("Reconstructing lights · something new", 82)]  # unknown: said as it is, the bar stays
    assert got[-1].stage is None
    # the panels' stage times use the same words for the ids fit.json and lights.json write
    assert progress.stage_label("geometry_outlines") == "outline refinement"
    assert progress.stage_label("level 512") == "level 512²"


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
