"""Synthetic captures: the procedural head, the ground truth, and the tiny preset end to end
(rendered twice with Cycles: byte-identical files)."""

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from facelight_addon.base.errors import FaceLightError
from facelight_addon.synth import head, maps, presets
from facelight_addon.synth import rig as rig_mod


# --- pure numpy parts ------------------------------------------------------------------------
def test_head_mesh_shape_and_uvs():
    mesh = head.build_head_mesh(head.HeadGrid(*presets.get_preset("sample").head_grid))
    assert 20_000 <= mesh.n_faces <= 80_000
    assert head.build_head_mesh(head.HeadGrid(*presets.get_preset("tiny").head_grid)).n_faces < 20_000
    assert mesh.validate() == []
    v = mesh.vertices
    face = v[(v[:, 1] < 0.06) & (v[:, 2] > -0.13) & (v[:, 2] < 0.11)]  # the front half
    width = face[:, 0].max() - face[:, 0].min()
    assert 0.13 < width < 0.17
    assert 0.20 < v[:, 2].max() - (-0.115) < 0.30
    assert np.all((mesh.uvs >= 0) & (mesh.uvs <= 1))
    # no UV overlaps: every UV triangle has the same orientation and they tile the unit square
    t = mesh.uvs[mesh.face_uvs]
    area = 0.5 * np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    assert np.all(area >= -1e-15)
    assert area.sum() == pytest.approx(1.0 - 0.5 / presets.get_preset("sample").head_grid[1], rel=1e-9)
    # outward normals: the nose tip (most -Y vertex) faces -Y; the crown faces +Z
    vn = mesh.vertex_normals()
    tip = np.argmin(v[:, 1])
    assert vn[tip, 1] < -0.9 and abs(v[tip, 0]) < 1e-3
    assert vn[0, 2] > 0.99


def test_head_concavities():
    """Concave spots where the paper needs them: eye sockets, beside the nose, under the nose,
    under the chin (the surface lies inside the convex hull of its neighbourhood)."""
    def depth(x, z):  # y of the front surface along a ray from the front
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh
        mesh = head.build_head_mesh(head.HeadGrid(160, 100))
        sc = rtcs.EmbreeScene()
        TriangleMesh(sc, mesh.vertices[mesh.faces].astype(np.float32))
        o = np.stack([x, np.full_like(x, -1.0), z], -1).astype(np.float32)
        d = np.tile(np.array([0, 1, 0], np.float32), (len(x), 1))
        return -1.0 + sc.run(o, d, output=1)["tfar"]
    # eye socket is deeper than the brow above and the cheek below it
    y = depth(np.array([0.033, 0.033, 0.033]), np.array([0.032, 0.010, -0.02]))
    assert y[1] > y[0] + 0.004 and y[1] > y[2] + 0.004
    # beside the nose is deeper than the nose ridge
    y = depth(np.array([0.0, 0.018]), np.array([-0.02, -0.02]))
    assert y[1] > y[0] + 0.01


def test_ground_truth_maps():
    m = maps.make_maps(128, seed=3)
    assert m.diffuse.shape == (128, 128, 3) and m.specular.shape == (128, 128)
    assert 0.0199 <= m.diffuse.min() and m.diffuse.max() <= 0.9
    assert 0.1499 <= m.specular.min() and m.specular.max() <= 2.0
    np.testing.assert_allclose(np.linalg.norm(m.normal, axis=-1), 1.0, atol=1e-5)
    nt = 2 * m.normal_tangent - 1
    np.testing.assert_allclose(np.linalg.norm(nt, axis=-1), 1.0, atol=1e-5)
    assert nt[..., 2].min() > 0.5
    assert np.all(m.mask == 1)
    # row 0 is the top (the crown, hair: dark)
    assert m.diffuse[:4].mean() < m.diffuse[60:70, 60:68].mean()
    assert m.position[0, :, 2].min() > 0.12 and m.position[-1, :, 2].max() < -0.15
    # the world normal map is the geometric normal plus detail: it faces -Y at the face centre
    assert m.normal[64, 64, 1] < -0.8
    again = maps.make_maps(128, seed=3)
    assert np.array_equal(again.diffuse, m.diffuse) and np.array_equal(again.normal, m.normal)
    assert not np.array_equal(maps.make_maps(128, seed=4).diffuse, m.diffuse)


def test_rig_layout_and_ground_truth_lights():
    p = presets.get_preset("sample")
    rig = rig_mod.make_rig(p, seed=0)
    assert len(rig.cameras) == 12 and len(rig.bars) == 32 and len(rig.pairs) == 16
    cross = [c for c in rig.cameras if c.polarizer_angle_deg is not None]
    assert len(cross) == 4 and all(c.polarizer_angle_deg == 90.0 for c in cross)
    below = [c for c in rig.cameras if c.center[2] < -0.1]
    assert len(below) == 6
    for c in rig.cameras:
        assert 0.6 <= np.linalg.norm(c.center) <= 1.0
        _, _, r = rig_mod.sphere_outline(c, rig.sphere_center, rig.sphere_radius)
        assert r >= 150
    tilts = []
    for b in rig.bars:
        assert 0.9 < np.linalg.norm(b.center) < 1.1
        np.testing.assert_allclose(np.cross(b.width_axis, b.height_axis), -b.normal, atol=1e-12)
        aim = -b.center / np.linalg.norm(b.center)
        tilts.append(np.degrees(np.arccos(np.clip(b.normal @ aim, -1, 1))))
        assert b.center @ rig_mod.FRONT > 0  # frontal hemisphere
    assert max(tilts) < 12 and np.mean(tilts) > 1.0  # aimed at the face, tilted by a few degrees
    lights = rig_mod.lights_json(rig, n_rays=20_000)
    b0 = lights["bars"][0]
    assert len(b0["points"]) == 10
    np.testing.assert_allclose(np.sum([q["intensity"] for q in b0["points"]], axis=0),
                               rig.bars[0].radiance * 0.06 * 0.60)
    assert len(lights["envmap"]["directions"]) == 450
    env = np.array(lights["envmap"]["intensities"])
    # total env-map irradiance ~ sum over bars of L * A / d^2 (bars ~1 m away, facing the sphere)
    expected = sum(b.radiance * b.area / np.sum((b.center - rig.sphere_center) ** 2) for b in rig.bars)
    np.testing.assert_allclose(env.sum(axis=0), expected, rtol=0.1)


def test_mirror_reflection_points_obey_the_law_of_reflection():
    rng = np.random.default_rng(0)
    C = np.array([0.1, -0.8, 0.2])
    c = np.array([0.0, 0.0, 0.01])
    Q = rng.normal(size=(50, 3))
    Q = Q / np.linalg.norm(Q, axis=1, keepdims=True)
    Q[:, 1] = -np.abs(Q[:, 1])
    p, n, _ = rig_mod.mirror_reflection_points(C, Q, c, 0.05)
    np.testing.assert_allclose(np.linalg.norm(p - c, axis=1), 0.05)
    v = (p - C) / np.linalg.norm(p - C, axis=1, keepdims=True)
    r = v - 2 * np.sum(v * n, axis=1, keepdims=True) * n
    to_q = (Q - p) / np.linalg.norm(Q - p, axis=1, keepdims=True)
    np.testing.assert_allclose(r, to_q, atol=1e-9)


def test_unknown_preset_is_a_clear_error():
    with pytest.raises(FaceLightError, match="unknown synth preset"):
        presets.get_preset("huge")
    assert presets.get_preset("studio").sphere_image_radius_px >= 150


# --- the tiny preset, rendered ---------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    pytest.importorskip("bpy")
    from facelight_addon.synth import run_synth

    root = tmp_path_factory.mktemp("synth")
    messages = []
    a = run_synth(root / "a", "tiny", seed=5, progress=messages.append, keep_raw=True)
    b = run_synth(root / "b", "tiny", seed=5)
    return root / "a", root / "b", a, b, messages


def _hashes(folder: Path, skip=("raw_renders",)):
    return {str(f.relative_to(folder)): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(folder.rglob("*")) if f.is_file() and f.relative_to(folder).parts[0] not in skip}


def test_tiny_is_byte_deterministic(tiny_runs):
    a, b, rec_a, rec_b, messages = tiny_runs
    ha, hb = _hashes(a), _hashes(b)
    assert ha.keys() == hb.keys()
    assert ha == hb
    assert "capture.json" in ha and "gt/lights.json" in ha and "frames/all_on/cam01.exr" in ha
    assert messages and rec_b.cameras == 3 and rec_b.bars == 4 and rec_b.frames == 3
    assert rec_b.seconds["total"] > 0 and rec_b.bytes > 0 and "wrote" in rec_b.summary()


def test_tiny_capture_is_valid(tiny_runs):
    from facelight_addon.io.capture import load_capture, validate_capture

    _, b, rec, _, _ = tiny_runs
    problems = validate_capture(b)
    assert [p for p in problems if p.severity == "error"] == []
    assert rec.validation_problems == [f"{q.severity}: {q.json_path}: {q.message}" for q in problems]
    cap = load_capture(b)
    assert len(cap.cameras) == 3 and len(cap.frames) == 3
    doc = json.loads((b / "capture.json").read_text())
    gt = doc["ground_truth"]
    assert gt["lights"] == "gt/lights.json" and set(gt["maps"]) >= {"diffuse", "specular", "normal"}
    assert gt["params"]["seed"] == 5 and gt["params"]["preset"] == "tiny"
    assert doc["frames"][1]["lights_on"] == ["bar06", "bar07"]


def test_tiny_gt_maps_on_disk(tiny_runs):
    from facelight_addon.io.exr import read_exr

    _, b, *_ = tiny_runs
    d = read_exr(b / "gt/diffuse.exr")
    s = read_exr(b / "gt/specular.exr")
    n = read_exr(b / "gt/normal.exr")
    nt = read_exr(b / "gt/normal_tangent.exr")
    assert d.shape == (256, 256, 3) and s.shape == (256, 256)
    assert 0.0199 <= d.min() and d.max() <= 0.9 and 0.1499 <= s.min() and s.max() <= 2.0
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-4)
    assert 0.0 <= nt.min() and nt.max() <= 1.0


def test_mirror_photos_show_the_bars_where_annotated(tiny_runs):
    from facelight_addon.io.exr import read_exr

    _, b, *_ = tiny_runs
    ann = json.loads((b / "mirror/annotations.json").read_text())
    lights = json.loads((b / "gt/lights.json").read_text())
    L = min(np.max(q["points"][0]["intensity"]) for q in lights["bars"]) / (0.06 * 0.60 / 10)
    for cam, bars in ann["corners"].items():
        img = read_exr(b / f"mirror/{cam}.exr").mean(axis=-1)
        assert len(bars) == 4, cam  # tiny: every bar's reflection is fully visible
        yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
        near = np.zeros(img.shape, bool)
        for quad in bars.values():
            q = np.array(quad)
            centre = q.mean(axis=0)
            # a bright pixel inside each annotated quad
            r = np.hypot(xx - centre[0], yy - centre[1])
            assert img[r <= 1.5].max() > 0.3 * L, (cam, quad)
            lo, hi = q.min(axis=0) - 1.5, q.max(axis=0) + 1.5
            near |= (xx >= lo[0]) & (xx <= hi[0]) & (yy >= lo[1]) & (yy <= hi[1])
        # (almost) all the light in the photo lies at the annotated reflections
        assert img[near].sum() > 0.97 * img.sum()
        sphere = ann["sphere"][cam]
        assert sphere["radius"] == pytest.approx(36.0, rel=0.01)


def test_cross_polarized_camera_loses_its_highlights(tiny_runs):
    """In specular highlights, the cross-polarized camera (cam01) keeps far less specular light
    than its stereo neighbours (cam00, cam02), and is dimmer there than an unfiltered camera."""
    from facelight_addon.io.exr import read_exr

    a, *_ = tiny_runs
    raw = a / "raw_renders"
    share = {}
    for cam in ("cam00", "cam01", "cam02"):
        spec = read_exr(raw / f"{cam}_specular.exr", ["R", "G", "B"], part="ViewLayer.Combined",
                        layer="ViewLayer.Combined").mean(-1)
        diff = read_exr(raw / f"{cam}_diffuse.exr", ["R", "G", "B"], part="ViewLayer.Combined",
                        layer="ViewLayer.Combined").mean(-1)
        photo = read_exr(a / f"frames/all_on/{cam}.exr").mean(-1)
        hl = spec >= np.quantile(spec[spec > 0], 0.97)  # the highlights of this view
        diffuse_part = (0.5 if cam == "cam01" else 1.0) * diff[hl]
        share[cam] = float(np.mean((photo[hl] - diffuse_part) / photo[hl]))
        if cam == "cam01":
            unfiltered = diff[hl] + 2.0 * spec[hl]  # what the same view would see without analyzer
            assert np.mean(photo[hl]) < 0.6 * np.mean(unfiltered)
    print("specular share at highlights:", {k: round(v, 3) for k, v in share.items()})
    assert share["cam01"] < 0.05
    assert share["cam00"] > 3 * max(share["cam01"], 0.01) and share["cam02"] > 3 * max(share["cam01"], 0.01)


def test_pair_factors_match_the_mueller_chain():
    """The component-wise composition factors equal the Mueller chain of polarization.py for a
    one-point bar (f = 1 - s0, r = s0 / F, x = s0 through the analyzer / F)."""
    from facelight_addon.geometry.camera import Camera, look_at
    from facelight_addon.optics import polarization as pol
    from facelight_addon.synth import compose

    rng = np.random.default_rng(2)
    p = presets.get_preset("sample")
    bar = rig_mod.make_rig(p, 0).bars[5]
    cam = Camera("c", 100, 100, np.diag([200.0, 200.0, 1.0]), look_at([0.3, -0.7, -0.3], [0, 0, 0]))
    P = rng.normal(scale=0.05, size=(500, 3))
    n = rng.normal(size=(500, 3))
    n[:, 1] = -np.abs(n[:, 1]) - 0.5
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    v = cam.center - P
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    geom = compose.PixelGeometry(P, n, v, np.arange(500))
    analyzer = pol.analyzer_axis_world(cam.world_to_camera, 90.0)
    fac = compose.pair_factors(geom, [bar], 0.45, 1.4, analyzer, points_per_bar=1)
    l = bar.center - P
    l /= np.linalg.norm(l, axis=1, keepdims=True)
    g = pol.specular_gains(l, v, bar.width_axis, analyzer, eta=1.4)
    lit = (np.sum(n * l, axis=1) > 0) & (np.sum(n * v, axis=1) > 0)
    assert lit.sum() > 100
    np.testing.assert_allclose(fac.diffuse[lit], 1 - g.free[lit], rtol=1e-9)
    np.testing.assert_allclose(fac.specular_free[lit], g.free[lit] / g.unpolarized[lit], rtol=1e-8)
    np.testing.assert_allclose(fac.specular_analyzed[lit], g.analyzed[lit] / g.unpolarized[lit], rtol=1e-7, atol=1e-12)


def test_all_on_is_its_own_exposure_and_the_pairs_have_a_noise_twin(tiny_runs):
    """The all-on photo comes from the second face render (seed + TWIN_SEED_OFFSET), so it is not
    the sum of the pair photos but agrees with it up to noise; that render's pair frames are the
    noise twin, listed in ground_truth.noise_twin, equal to the photos in the mean and not
    pixel for pixel."""
    from facelight_addon.io.exr import read_exr
    from facelight_addon.synth import TWIN_SEED_OFFSET

    a, b, *_ = tiny_runs
    doc = json.loads((b / "capture.json").read_text())
    twin = doc["ground_truth"]["noise_twin"]
    assert twin["seed"] == 5 + TWIN_SEED_OFFSET and twin["samples"] == 8
    pairs = [f["name"] for f in doc["frames"] if f["name"] != "all_on"]
    assert set(twin["images"]) == set(pairs)
    for cam in ("cam00", "cam01", "cam02"):
        total = sum(read_exr(b / f"frames/{p}/{cam}.exr").astype(np.float64) for p in pairs)
        all_on = read_exr(b / f"frames/all_on/{cam}.exr").astype(np.float64)
        face = total.mean(-1) > 1e-3
        assert not np.allclose(all_on[face], total[face], rtol=1e-3)
        assert all_on[face].mean() == pytest.approx(total[face].mean(), rel=0.02)
        for p in pairs:
            photo = read_exr(b / f"frames/{p}/{cam}.exr")[face]
            other = read_exr(b / twin["images"][p][cam])[face]
            assert other.mean() == pytest.approx(photo.mean(), rel=0.03)
            assert np.mean(np.abs(other - photo)) > 0.05 * photo.mean()
    assert (a / "raw_renders/cam00_diffuse_twin.exr").exists()


def test_a_bad_noise_twin_entry_is_named(tiny_runs):
    from facelight_addon.io.capture import validate_document

    _, b, *_ = tiny_runs
    doc = json.loads((b / "capture.json").read_text())
    doc["ground_truth"]["noise_twin"]["images"]["pair99"] = {"cam00": "gt/twin/pair99/cam00.exr"}
    doc["ground_truth"]["noise_twin"]["images"]["pair03"]["cam00"] = "gt/twin/missing.exr"
    errors = [p for p in validate_document(doc, b, "capture.json") if p.severity == "error"]
    paths = {p.json_path for p in errors}
    assert "ground_truth.noise_twin.images.pair99" in paths
    assert "ground_truth.noise_twin.images.pair03.cam00" in paths
    doc["ground_truth"]["noise_twin"] = {"images": 3}
    errors = [p for p in validate_document(doc, b, "capture.json", check_files=False) if p.severity == "error"]
    assert [p.json_path for p in errors] == ["ground_truth.noise_twin.images"]


def test_without_the_noise_twin_all_on_is_the_sum_of_the_pairs(tmp_path):
    """synth --no-noise-twin: one face render per camera, no gt/twin, and the all-on photo the sum
    of the pair photos (to half-float rounding)."""
    from facelight_addon.io.exr import read_exr
    from facelight_addon.synth import run_synth

    out = tmp_path / "one"
    rec = run_synth(out, "tiny", seed=5, noise_twin=False)
    doc = json.loads((out / "capture.json").read_text())
    assert "noise_twin" not in doc["ground_truth"] and not (out / "gt/twin").exists()
    assert "sum of the pair photos" in doc["ground_truth"]["params"]["all_on_photos"]
    pairs = [f["name"] for f in doc["frames"] if f["name"] != "all_on"]
    for cam in ("cam00", "cam01"):
        total = sum(read_exr(out / f"frames/{p}/{cam}.exr").astype(np.float64) for p in pairs)
        np.testing.assert_allclose(read_exr(out / f"frames/all_on/{cam}.exr"), total, rtol=2e-3, atol=1e-4)
    assert rec.frames == 3


# --- the facelight route is unchanged; the options ---------------------------------------------
GOLDEN = Path(__file__).parent / "data" / "synth_tiny_seed0.json"
#: Cycles' own photos (path traced) are compared as 20 px block means, JSON files by value (to
#: JSON_ATOL: OpenBLAS picks its kernels by CPU, and the last bits of the cameras, corners and
#: points differ, by at most 5e-14, between an AVX-512 Zen and a Skylake-X machine); every other
#: file byte for byte.
RENDERED = ("frames/", "gt/twin/")
JSON_ATOL = 1e-9
BLOCK_PX = 20
#: A Cycles photo's file mean and each of its block means may move this much (relative) between
#: CPUs: Cycles' float results differ by kernel (SSE / AVX2), and a rare sample takes another
#: path. A reseed of the same scene moves block means by 0.7-1 % (median), 4-19 % (max), so these
#: bounds still see a changed route, material or seed.
FILE_MEAN_RTOL, BLOCK_RTOL, BLOCK_ATOL = 0.005, 0.03, 2e-4


def _fingerprint(folder: Path) -> dict:
    """What the golden test holds of a synth output: SHA-256 of each file Cycles does not draw,
    block means of each one it does."""
    from facelight_addon.io.exr import read_exr

    exact, rendered, values = {}, {}, {}
    for name, digest in _hashes(folder).items():
        if name.endswith(".json"):
            values[name] = json.loads((folder / name).read_text())
            continue
        if not name.startswith(RENDERED):
            exact[name] = digest
            continue
        a = read_exr(folder / name).astype(np.float64)
        h, w = (a.shape[0] // BLOCK_PX) * BLOCK_PX, (a.shape[1] // BLOCK_PX) * BLOCK_PX
        blocks = a[:h, :w].reshape(h // BLOCK_PX, BLOCK_PX, w // BLOCK_PX, BLOCK_PX, -1).mean((1, 3))
        rendered[name] = {"mean": float(a.mean()), "blocks": np.round(blocks, 7).tolist()}
    return {"exact": exact, "json": values, "rendered": rendered}


def _assert_same_json(got, want, where: str) -> None:
    """The same structure and text, and numbers within JSON_ATOL."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), where
        for k in want:
            _assert_same_json(got[k], want[k], f"{where}/{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want)):
            _assert_same_json(g, w, f"{where}[{i}]")
    elif isinstance(want, float) or (isinstance(want, int) and not isinstance(want, bool)):
        assert isinstance(got, (int, float)) and not isinstance(got, bool) and abs(got - want) <= JSON_ATOL, \
            (where, got, want)
    else:
        assert got == want, (where, got, want)


@pytest.mark.slow
def test_the_default_route_matches_its_golden_output(tmp_path):
    """`synth --preset tiny --seed 0` writes what it wrote before the principled-sss route and
    --roughness existed (recorded with bpy 5.0.1 at commit 367418b's output; regenerate with
    `python tests/test_synth.py --golden` only for a deliberate change). Byte identity of Cycles'
    photos does not hold across CPUs (the first recording, on another machine, differed in 13 of
    its 27 files here and in CI), so those are held to block means; nor that of the JSON files'
    floats (OpenBLAS's kernels differ by CPU), held to JSON_ATOL. Another bpy: skipped."""
    bpy = pytest.importorskip("bpy")
    if bpy.app.version_string != "5.0.1":
        pytest.skip(f"golden output is of bpy 5.0.1 (this is {bpy.app.version_string})")
    from facelight_addon.synth import run_synth

    want = json.loads(GOLDEN.read_text())
    out = tmp_path / "tiny0"
    run_synth(out, "tiny", seed=0)
    got = _fingerprint(out)
    assert got["exact"] == want["exact"]
    assert got["json"].keys() == want["json"].keys()
    for name, ref in want["json"].items():
        _assert_same_json(got["json"][name], ref, name)
    assert got["rendered"].keys() == want["rendered"].keys()
    for name, ref in want["rendered"].items():
        g = got["rendered"][name]
        assert g["mean"] == pytest.approx(ref["mean"], rel=FILE_MEAN_RTOL), name
        np.testing.assert_allclose(g["blocks"], ref["blocks"], rtol=BLOCK_RTOL, atol=BLOCK_ATOL, err_msg=name)


def test_bad_skin_and_roughness_are_named():
    from facelight_addon.synth import check_roughness, check_skin

    for bad in (0.0, -0.2, 1.5):
        with pytest.raises(FaceLightError, match="--roughness must be in"):
            check_roughness(bad)
    assert check_roughness(0.3) == 0.3
    with pytest.raises(FaceLightError, match="--skin must be one of facelight, principled-sss"):
        check_skin("phong")


def test_roughness_option_is_rendered_and_recorded(tiny_runs, tmp_path):
    """--roughness 0.3 (facelight route): recorded in ground_truth.params, and the specular
    render's highlights are brighter at their peak than at the default 0.45 (a narrower lobe)."""
    from facelight_addon.io.exr import read_exr
    from facelight_addon.synth import run_synth

    a, *_ = tiny_runs
    out = tmp_path / "r03"
    run_synth(out, "tiny", seed=5, noise_twin=False, keep_raw=True, roughness=0.3)
    params = json.loads((out / "capture.json").read_text())["ground_truth"]["params"]
    assert params["roughness"] == 0.3 and params["ggx_alpha"] == pytest.approx(0.09)
    assert params["principled"]["Roughness"] == 0.3
    peak = {}
    for name, root in (("0.3", out), ("0.45", a)):
        spec = read_exr(root / "raw_renders/cam00_specular.exr", ["R", "G", "B"], part="ViewLayer.Combined",
                        layer="ViewLayer.Combined").mean(-1)
        peak[name] = float(np.quantile(spec, 0.999))
    print("specular render's 99.9th percentile:", peak)
    assert peak["0.3"] > 1.5 * peak["0.45"]


# --- the principled-sss route ----------------------------------------------------------------
@pytest.fixture(scope="module")
def principled_run(tmp_path_factory):
    pytest.importorskip("bpy")
    from facelight_addon.synth import run_synth

    out = tmp_path_factory.mktemp("synth_principled") / "p"
    rec = run_synth(out, "tiny", seed=5, skin="principled-sss", keep_raw=True)
    return out, rec


def _raw_part(path, name, channels=("R", "G", "B")):
    from facelight_addon.io.exr import read_layers

    return read_layers(path, [f"ViewLayer.{name}"], channels)[f"ViewLayer.{name}"].astype(np.float64)


def test_principled_capture_validates_and_records_its_route(principled_run):
    import subprocess
    import sys

    from facelight_addon.io.exr import read_exr
    from facelight_addon.synth import principled

    out, rec = principled_run
    r = subprocess.run([sys.executable, "-m", "facelight_addon", "validate", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert rec.validation_problems == [] and rec.skin == "principled-sss" and "skin principled-sss" in rec.summary()
    gt = json.loads((out / "capture.json").read_text())["ground_truth"]
    params = gt["params"]
    assert params["skin"] == "principled-sss" and params["roughness"] == 0.45
    sub = params["subsurface"]
    assert sub["method"].startswith("RANDOM_WALK") and sub["weight"] > 0 and sub["scale"] == 1.0
    radius = np.array(sub["radius_m"])
    assert np.all((0.1e-3 < radius) & (radius < 5e-3)) and radius[0] > radius[1] > radius[2]  # red goes deepest
    assert "Jensen" in sub["radius_source"] and params["principled"]["Subsurface Radius"] == sub["radius_m"]
    assert params["specular_level_mapping"]["clip"] == [0.0, 1.0]
    render = params["render"]
    assert render["samples"] == 8 and gt["noise_twin"]["samples"] == 8
    seeds = render["pair_seeds"] + render["twin_seeds"] + [render["all_on_seed"]]
    assert len(seeds) == 5 and len(set(seeds)) == 5 and params["all_on_seed"] == render["all_on_seed"]
    # the ground-truth specular is what the level rendered: 2 x clip(rho_s / 2) of the maps
    _, rendered = principled.specular_level(maps.make_maps(256, 5).specular, 2.0)
    np.testing.assert_array_equal(read_exr(out / "gt/specular.exr"), rendered)


def test_principled_photos_are_cycles_passes(principled_run):
    """Unpolarized photos are the Combined pass of their own render (to half-float rounding); a
    cross-polarized photo is 0.5 x its render's diffuse passes + the analyzer leak x its Glossy
    Direct + 0.5 x its Glossy Indirect (the face's own light, depolarized by its diffuse bounce),
    the leak from compose.pair_factors at the render's Position/Normal; the diffuse and glossy
    passes add up to Combined (the subsurface light is inside the diffuse ones)."""
    from facelight_addon.io.capture import load_capture
    from facelight_addon.io.exr import read_exr
    from facelight_addon.optics.polarization import analyzer_axis_world
    from facelight_addon.synth import compose, principled

    out, _ = principled_run
    cap = load_capture(out)
    rig = rig_mod.make_rig(presets.get_preset("tiny"), 5)
    raw = out / "raw_renders"
    for cam in cap.cameras:
        for frame in ("pair03", "pair12", "all_on"):
            photo = read_exr(out / f"frames/{frame}/{cam.name}.exr").astype(np.float64)
            path = raw / f"{cam.name}_{frame}.exr"
            combined = _raw_part(path, "Combined")
            if cam.polarizer_angle_deg is None:
                np.testing.assert_allclose(photo, combined, rtol=1e-3, atol=1e-5)
                continue
            d, g = (_raw_part(path, f"{k} Color") * (_raw_part(path, f"{k} Direct") + _raw_part(path, f"{k} Indirect"))
                    for k in ("Diffuse", "Glossy"))
            np.testing.assert_allclose(d + g, combined, rtol=1e-5, atol=1e-7)
            alpha = _raw_part(path, "Combined", ("A",))[..., 0]
            geom = compose.pixel_geometry(cam, _raw_part(path, "Position", "XYZ"), _raw_part(path, "Normal", "XYZ"),
                                          alpha)
            bars = rig.bars if frame == "all_on" else rig.bars_of_pair(frame)
            leak = compose.pair_factors(geom, bars, 0.45, 1.4, analyzer_axis_world(cam.world_to_camera, 90.0),
                                        4).specular_analyzed
            gi = _raw_part(path, "Glossy Color") * _raw_part(path, "Glossy Indirect")
            gd = (g - gi).reshape(-1, 3)
            want = 0.5 * (d + g).reshape(-1, 3)
            want[geom.index] = (0.5 * (d.reshape(-1, 3)[geom.index] + gi.reshape(-1, 3)[geom.index])
                                + gd[geom.index] * leak[:, None])
            np.testing.assert_allclose(photo, want.reshape(photo.shape), rtol=1e-3, atol=1e-5)
            # the analyzer passes only a weak share of the bars' glossy light (0.5 would be no polarization)
            share = float((photo - 0.5 * (d + gi)).sum() / gd.sum())
            print(f"{cam.name} {frame}: glossy share of Combined {g.sum() / combined.sum():.3f}, leak {share:.3f}")
            assert 0.0 <= share < 0.25 and g.sum() > 0.01 * combined.sum()
    assert principled.DIFFUSE_PASSES[0] == "Diffuse Color"


def _plane_with_a_shadow_edge(build_material):
    """`build_material()` on a plane under a small area light 0.6 m above, half shadowed by a black occluder 1 mm above
    it (edge along y at x = 0, penumbra ~0.03 mm), seen from above by an orthographic camera
    24 mm x 6 mm wide (0.25 mm pixels); returns the Combined image."""
    import bpy

    from blender_render import synth_render as sr
    from facelight_addon.io.exr import read_exr

    scene = sr.reset_scene()
    sr.deterministic_cycles(scene, 64, seed=1)
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 96, 24, 100
    s = 0.1  # the plane and the occluder: 0.2 m, far beyond the view
    uv = [(0, 0), (1, 0), (1, 1), (0, 1)]
    plane = sr.mesh_object("plane", [(-s, -s, 0), (s, -s, 0), (s, s, 0), (-s, s, 0)], [(0, 1, 2), (0, 2, 3)],
                           uv, [(0, 1, 2), (0, 2, 3)], scene.collection)
    plane.data.materials.append(build_material())
    occluder = sr.mesh_object("occluder", [(0, -s, 1e-3), (s, -s, 1e-3), (s, s, 1e-3), (0, s, 1e-3)],
                              [(0, 1, 2), (0, 2, 3)], uv, [(0, 1, 2), (0, 2, 3)], scene.collection)
    black = bpy.data.materials.new("black")
    sr.ensure_nodes(black).nodes.clear()
    p = sr._principled(black.node_tree.nodes, 0.5, 1.4)
    p.inputs["Base Color"].default_value = (0, 0, 0, 1)
    p.inputs["Specular IOR Level"].default_value = 0.0
    out = black.node_tree.nodes.new("ShaderNodeOutputMaterial")
    black.node_tree.links.new(p.outputs["BSDF"], out.inputs["Surface"])
    occluder.data.materials.append(black)
    occluder.visible_camera = False
    light = np.eye(4)
    light[:3, 3] = (0.0, 0.0, 0.6)  # emits along local -Z: down
    sr.area_light("light", 0.02, 0.02, [2000.0] * 3, light, scene.collection)
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type, cam_data.ortho_scale = "ORTHO", 0.024
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    cam.location = (0.0, 0.0, 0.3)
    scene.camera = cam
    import tempfile

    path = sr.render_to(scene, Path(tempfile.mkdtemp()) / "edge.exr", quiet=True)
    return read_exr(path, ["R", "G", "B"], part="ViewLayer.Combined", layer="ViewLayer.Combined").astype(np.float64)


def _edge_spread_mm(profile, pixel_mm, reach_mm=5.0):
    """How far light crosses a falling edge: with p the profile scaled to 1 on the lit plateau and 0
    in the shadow (the outer sixths), the light beyond the ideal step at p = 0.5 on the shadow side
    plus the light missing on the lit side, within `reach_mm` of the edge, in mm (signed sums, so
    the photo noise averages out)."""
    k = len(profile) // 6
    p = (profile - profile[-k:].mean()) / (profile[:k].mean() - profile[-k:].mean())
    i = int(np.argmax(p < 0.5))
    x50 = i - 1 + (p[i - 1] - 0.5) / (p[i - 1] - p[i])  # in pixels, between pixel centres
    x = np.arange(len(p))
    lit = np.clip(x50 - (x - 0.5), 0.0, 1.0)  # the ideal step, integrated over each pixel
    near = np.abs(x - x50) <= reach_mm / pixel_mm
    side = np.where(x > x50, 1.0, -1.0)
    return float(np.sum((side * (p - lit))[near]) * pixel_mm)


def test_principled_sss_blurs_a_shadow_edge():
    """Subsurface scattering is on: the route's material (synth_render.principled_sss_material with
    principled.skin_subsurface, as the capture renders it) carries light across a sharp shadow
    edge, where the facelight route's diffuse material keeps a step; red (the longest mean free
    path) spreads most. Measured spread (mm, R G B): facelight 0.004 (all channels), principled-sss
    0.236 / 0.216 / 0.171. Cycles applies the albedo at the visible point, so an albedo edge under
    even light stays sharp either way (checked by hand: 10-90 % width 0.22 mm, a pixel, in both):
    SSS shows in the irradiance, as the fit's texture-space SSS models it."""
    pytest.importorskip("bpy")
    from blender_render import synth_render as sr
    from facelight_addon.synth import principled

    n = 2048  # texels along u: 0.1 mm on the 0.2 m plane
    albedo = np.broadcast_to(np.array([0.5, 0.33, 0.25], np.float32), (4, n, 3)).copy()
    level = np.full((4, n), 0.25, np.float32)
    flat = np.broadcast_to(np.array([0.5, 0.5, 1.0], np.float32), (4, n, 3)).copy()
    widths = {}
    for route in ("facelight", "principled-sss"):
        if route == "facelight":
            def build():
                return sr.maps_materials(albedo, 2 * level, flat, 0.45, 1.4, 2.0, name="edge")[0]
        else:
            def build():
                return sr.principled_sss_material(albedo, level, flat, 0.45, 1.4, principled.skin_subsurface())
        profile = _plane_with_a_shadow_edge(build).mean(axis=0)
        widths[route] = [_edge_spread_mm(profile[:, c], 0.25) for c in range(3)]
    print("shadow edge spread (mm, R G B):", {k: np.round(v, 3).tolist() for k, v in widths.items()})
    assert max(widths["facelight"]) < 0.03  # a step: far below the 0.25 mm pixel
    assert widths["principled-sss"][0] > max(0.15, 10 * widths["facelight"][0])
    assert widths["principled-sss"][0] > widths["principled-sss"][2]


class _BindingMustNotBeUsed:
    def __getattr__(self, name):
        raise AssertionError(f"OpenEXR.{name} used although the backend is the built-in codec")


@pytest.mark.parametrize("mode", ["OpenEXR", "missing", "clash"])
def test_read_layers_reads_blender_4_single_part(tmp_path, monkeypatch, mode):
    """Blender 4.x writes a multilayer render as one part holding every layer's channels
    ("ViewLayer.Combined_lg00.R"); read_layers reads it with the OpenEXR binding, without it, and
    where it is installed but clashes (the backend says builtin: the binding is never touched), and
    a one-channel layer keeps its channel axis (the coverage alpha)."""
    from facelight_addon.io import exr
    from facelight_addon.io.exr import read_layers, write_exr

    monkeypatch.delenv(exr.BACKEND_ENV, raising=False)
    if mode == "missing":  # as inside a Blender without the binding
        monkeypatch.setitem(sys.modules, "OpenEXR", None)
        monkeypatch.setattr(exr, "_exr", None)
        monkeypatch.setattr(exr, "_exr_missing", True)
    elif mode == "clash":
        monkeypatch.setattr(exr, "openexr_clash", lambda: "a test's clash")
        monkeypatch.setattr(exr, "_exr", _BindingMustNotBeUsed())
    rng = np.random.default_rng(3)
    lg = rng.random((5, 7, 3), dtype=np.float32)
    alpha = rng.random((5, 7), dtype=np.float32)
    names = [f"ViewLayer.Combined_lg00.{c}" for c in "RGB"] + ["ViewLayer.Combined.A"]
    path = write_exr(tmp_path / "render.exr", np.concatenate([lg, alpha[..., None]], axis=-1), channels=names)
    got = read_layers(path, ["ViewLayer.Combined_lg00"])
    assert np.array_equal(got["ViewLayer.Combined_lg00"], lg)
    a = read_layers(path, ["ViewLayer.Combined"], ("A",))["ViewLayer.Combined"]
    assert a.shape == (5, 7, 1) and np.array_equal(a[..., 0], alpha)


if __name__ == "__main__" and sys.argv[1:] == ["--golden"]:  # regenerate tests/data/synth_tiny_seed0.json
    import tempfile

    from facelight_addon.synth import run_synth

    with tempfile.TemporaryDirectory() as tmp:
        run_synth(Path(tmp) / "tiny0", "tiny", seed=0)
        GOLDEN.write_text(json.dumps(_fingerprint(Path(tmp) / "tiny0"), indent=1, sort_keys=True) + "\n")
    print("wrote", GOLDEN)
