"""Cycles's light and material units, measured (the synthetic captures rely on them).

A plane at z = 0 under one rectangular area light, seen by an orthographic camera looking down
(so every pixel sees the plane along +Z). Expected pixel values come from a numerical integral
over the light rectangle (1600 cells):
- Lambertian albedo rho:  rho / pi * sum L cos(theta_light) cos(theta_surface) / d^2 dA
  (Diffuse BSDF, and Principled with Specular IOR Level 0, Diffuse Roughness 0);
- Principled specular only (black Base Color, Specular IOR Level 0.5, GGX, IOR 1.4):
  sum L f_s cos(theta_surface) cos(theta_light) / d^2 dA with f_s = D G2 F / (4 cos_i cos_o),
  D = GGX with alpha = roughness^2, G2 = 1 / (1 + Lambda_i + Lambda_o), F = dielectric Fresnel
  at the half vector (our facelight_addon.optics.polarization.fresnel_unpolarized);
- the same closure through a Mix Shader with Fac 0.4 and nothing in its first input: 0.4x;
- a perfect mirror (Glossy BSDF, roughness 0) seeing the light: the light's radiance L.
The light is set with power P = pi * w * h * L (normalize on): the test checks that it emits L.

Run with the bpy module; the renders are small (64 x 64 px) and take a few seconds.
"""

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

from blender_render import synth_render as sr  # noqa: E402
from facelight_addon.io.exr import read_exr  # noqa: E402
from facelight_addon.optics.polarization import fresnel_unpolarized  # noqa: E402
from facelight_addon.synth.principled import skin_subsurface  # noqa: E402

W = H = 64
SCALE = 1.0  # ortho_scale: the image spans 1 m x 1 m of the plane
LIGHT_W, LIGHT_H = 0.20, 0.10
LIGHT_HEIGHT = 0.6
LIGHT_TILT_DEG = 25.0  # the light's normal tilted about +X
RADIANCE = 20.0
ALBEDO = 0.5
ROUGHNESS = 0.5
IOR = 1.4


def _light_frame():
    t = np.deg2rad(LIGHT_TILT_DEG)
    normal = np.array([0.0, np.sin(t), -np.cos(t)])  # emitting side, towards the plane
    width_axis = np.array([1.0, 0.0, 0.0])
    height_axis = np.cross(-normal, width_axis)  # width x height = -normal (Blender local -Z)
    center = np.array([0.05, -0.08, LIGHT_HEIGHT])
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = width_axis, height_axis, -normal, center
    return center, width_axis, height_axis, normal, m


def _pixel_points():
    j, i = np.meshgrid(np.arange(W), np.arange(H))
    x = (j + 0.5 - W / 2) / W * SCALE
    y = (H / 2 - i - 0.5) / H * SCALE
    return np.stack([x, y, np.zeros_like(x)], axis=-1)


def _light_cells(n=40):
    c, wa, ha, nrm, _ = _light_frame()
    t = (np.arange(n) + 0.5) / n - 0.5
    A, B = np.meshgrid(t * LIGHT_W, t * LIGHT_H)
    q = c + A.reshape(-1, 1) * wa + B.reshape(-1, 1) * ha
    return q, nrm, LIGHT_W * LIGHT_H / (n * n)


def expected_diffuse():
    p = _pixel_points()[..., None, :]
    q, nrm, dA = _light_cells()
    d = q - p
    r2 = np.sum(d * d, axis=-1)
    l = d / np.sqrt(r2)[..., None]
    cos_s = np.clip(l[..., 2], 0, None)
    cos_l = np.clip(-(l @ nrm), 0, None)
    E = RADIANCE * np.sum(cos_s * cos_l / r2, axis=-1) * dA
    return ALBEDO / np.pi * E


def expected_specular():
    p = _pixel_points()[..., None, :]
    q, nrm, dA = _light_cells()
    d = q - p
    r2 = np.sum(d * d, axis=-1)
    l = d / np.sqrt(r2)[..., None]
    v = np.array([0.0, 0.0, 1.0])
    h = l + v
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    a2 = ROUGHNESS ** 4
    cos_h = h[..., 2]
    D = a2 / (np.pi * (cos_h ** 2 * (a2 - 1) + 1) ** 2)

    def lam(cos):
        tan2 = (1 - cos ** 2) / np.maximum(cos ** 2, 1e-12)
        return 0.5 * (-1 + np.sqrt(1 + a2 * tan2))

    cos_i = np.clip(l[..., 2], 1e-6, None)
    G2 = 1.0 / (1.0 + lam(cos_i) + lam(1.0))
    F = fresnel_unpolarized(np.sum(h * l, axis=-1), IOR)
    f = D * G2 * F / (4 * cos_i * 1.0)
    cos_l = np.clip(-(l @ nrm), 0, None)
    return RADIANCE * np.sum(f * cos_i * cos_l / r2, axis=-1) * dA


def _render(tmp_path, name, build_material, samples=256, mirror=False, passes=None):
    """The Combined pass's red channel; with `passes` (view-layer use_pass_* names) every part of
    the multilayer EXR instead, {part name: (H, W, 3)}."""
    scene = sr.reset_scene()
    sr.deterministic_cycles(scene, samples, seed=1, max_bounces=1, diffuse_bounces=1, glossy_bounces=1)
    for kind in passes or ():
        setattr(scene.view_layers[0], f"use_pass_{kind}", True)
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = W, H, 100
    me = bpy.data.meshes.new("plane")
    s = 5.0
    me.from_pydata([(-s, -s, 0), (s, -s, 0), (s, s, 0), (-s, s, 0)], [], [(0, 1, 2, 3)])
    plane = bpy.data.objects.new("plane", me)
    scene.collection.objects.link(plane)
    me.materials.append(build_material())
    *_, m = _light_frame()
    light = sr.area_light("light", LIGHT_W, LIGHT_H, [RADIANCE] * 3, m, scene.collection)
    if mirror:
        light.visible_camera = False
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = SCALE
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    cam.location = (0.0, 0.0, 0.3 if not mirror else 2.0)
    scene.camera = cam
    path = sr.render_to(scene, tmp_path / f"{name}.exr")
    if passes is not None:
        import OpenEXR

        parts = {part.name(): part.channels for part in OpenEXR.File(str(path), separate_channels=True).parts}
        return {name.split(".", 1)[1]: np.stack([np.asarray(ch[f"{name}.{c}"].pixels, np.float64) for c in "RGB"], -1)
                for name, ch in parts.items() if f"{name}.R" in ch}
    return read_exr(path, ["R", "G", "B"], part="ViewLayer.Combined", layer="ViewLayer.Combined")[..., 0]


def _material(kind, fac=None):
    def build():
        mat = bpy.data.materials.new(kind)
        tree = sr.ensure_nodes(mat)
        nodes, links = tree.nodes, tree.links
        nodes.clear()
        out = nodes.new("ShaderNodeOutputMaterial")
        if kind == "diffuse_bsdf":
            b = nodes.new("ShaderNodeBsdfDiffuse")
            b.inputs["Color"].default_value = (ALBEDO, ALBEDO, ALBEDO, 1)
            b.inputs["Roughness"].default_value = 0.0
        elif kind == "mirror":
            b = nodes.new("ShaderNodeBsdfGlossy")
            b.inputs["Color"].default_value = (1, 1, 1, 1)
            b.inputs["Roughness"].default_value = 0.0
        else:
            b = sr._principled(nodes, ROUGHNESS, IOR)
            if kind.startswith("principled_sss"):  # the principled-sss route's subsurface scattering
                sub = skin_subsurface()
                b.subsurface_method = sub.method
                b.inputs["Subsurface Weight"].default_value = sub.weight if kind == "principled_sss" else 0.0
                b.inputs["Subsurface Radius"].default_value = sub.radius_m
                b.inputs["Subsurface Scale"].default_value = sub.scale
                b.inputs["Subsurface IOR"].default_value = sub.ior
                b.inputs["Base Color"].default_value = (ALBEDO, 0.33, 0.25, 1)
                b.inputs["Specular IOR Level"].default_value = 0.5
            elif kind == "principled_diffuse":
                b.inputs["Base Color"].default_value = (ALBEDO, ALBEDO, ALBEDO, 1)
                b.inputs["Specular IOR Level"].default_value = 0.0
            elif kind == "principled_full":
                b.inputs["Base Color"].default_value = (ALBEDO, ALBEDO, ALBEDO, 1)
                b.inputs["Specular IOR Level"].default_value = 0.5
            else:
                b.inputs["Base Color"].default_value = (0, 0, 0, 1)
                b.inputs["Specular IOR Level"].default_value = 0.5
        if fac is not None:
            mix = nodes.new("ShaderNodeMixShader")
            mix.inputs["Fac"].default_value = fac
            links.new(b.outputs["BSDF"], mix.inputs[2])
            links.new(mix.outputs["Shader"], out.inputs["Surface"])
        else:
            links.new(b.outputs["BSDF"], out.inputs["Surface"])
        return mat
    return build


def _agreement(img, ref, rel_floor=0.3):
    """Ratio of sums over the brighter pixels, and the pixel RMS relative error there."""
    sel = ref > rel_floor * ref.max()
    ratio = img[sel].sum() / ref[sel].sum()
    rms = np.sqrt(np.mean((img[sel] / ref[sel] - 1) ** 2))
    return float(ratio), float(rms)


@pytest.fixture(scope="module")
def tmp_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cycles_units")


def test_area_light_lambertian_units(tmp_dir):
    ref = expected_diffuse()
    for kind in ("diffuse_bsdf", "principled_diffuse"):
        img = _render(tmp_dir, kind, _material(kind))
        ratio, rms = _agreement(img, ref)
        print(f"{kind}: Cycles / closed form = {ratio:.4f}, pixel RMS {rms:.4f}")
        assert ratio == pytest.approx(1.0, abs=0.01), kind
        assert rms < 0.05, kind


@pytest.mark.slow
def test_principled_specular_is_single_scatter_ggx(tmp_dir):
    ref = expected_specular()
    img = _render(tmp_dir, "principled_specular", _material("principled_specular"), samples=512)
    ratio, rms = _agreement(img, ref)
    print(f"principled specular: Cycles / GGX closed form = {ratio:.4f}, pixel RMS {rms:.4f}")
    assert ratio == pytest.approx(1.0, abs=0.02)
    assert rms < 0.08
    half = _render(tmp_dir, "principled_specular_mix", _material("principled_specular", fac=0.4), samples=512)
    np.testing.assert_allclose(half.sum() / img.sum(), 0.4, rtol=0.02)


def specular_albedo_normal_view(n=4000):
    """E(v = n): directional albedo of the GGX dielectric lobe for a view along the normal."""
    theta = (np.arange(n) + 0.5) / n * (np.pi / 2)
    a2 = ROUGHNESS ** 4
    cos_l = np.cos(theta)
    h_cos = np.cos(theta / 2)  # half vector between l and v = n
    D = a2 / (np.pi * (h_cos ** 2 * (a2 - 1) + 1) ** 2)
    tan2 = (1 - cos_l ** 2) / cos_l ** 2
    G2 = 1.0 / (1.0 + 0.5 * (-1 + np.sqrt(1 + a2 * tan2)))
    F = fresnel_unpolarized(np.cos(theta / 2), IOR)
    f = D * G2 * F / (4 * cos_l)
    return float(np.sum(f * cos_l * np.sin(theta)) * (np.pi / 2 / n) * 2 * np.pi)


@pytest.mark.slow
def test_principled_layering_scales_the_diffuse(tmp_dir):
    """With Specular IOR Level 0.5 Principled scales its diffuse by ~(1 - E_spec(view)): measured
    (documented in docs/synthetic-captures.md); the synthetic renders avoid it (level 0)."""
    full = _render(tmp_dir, "principled_full", _material("principled_full"), samples=512)
    spec = _render(tmp_dir, "principled_specular_l", _material("principled_specular"), samples=512)
    diff = _render(tmp_dir, "principled_diffuse_l", _material("principled_diffuse"))
    sel = diff > 0.3 * diff.max()
    factor = float((full - spec)[sel].sum() / diff[sel].sum())
    E = specular_albedo_normal_view()
    print(f"Principled layering: diffuse x {factor:.4f}; 1 - E_spec(normal view) = {1 - E:.4f}")
    assert factor < 1.0
    assert factor == pytest.approx(1 - E, abs=0.01)


def test_mirror_sees_the_light_radiance(tmp_dir):
    img = _render(tmp_dir, "mirror", _material("mirror"), samples=16, mirror=True)
    inside = img[img > 0.5 * RADIANCE]
    assert inside.size > 20
    assert np.median(inside) == pytest.approx(RADIANCE, rel=1e-3)


SPLIT_PASSES = ("diffuse_direct", "diffuse_indirect", "diffuse_color", "glossy_direct", "glossy_indirect",
                "glossy_color", "subsurface_direct", "subsurface_indirect", "subsurface_color")


def test_principled_subsurface_light_is_inside_the_diffuse_passes(tmp_dir):
    """bpy 5.0.1: with random-walk SSS on, Cycles writes no Subsurface parts (even with the
    passes switched on), and Combined = Diffuse Color x (Direct + Indirect) + Glossy Color x
    (Direct + Indirect): the subsurface light is in the diffuse passes. Its share is not small:
    the same plane without SSS has a diffuse part within 10 % of it (measured 0.954 / 0.935 / 0.925
    R, G, B with this scene's 1 bounce; 0.994 / 0.975 / 0.965 with the captures' 4): the light is
    there, not lost. The principled-sss route's cross-polarized photos rely on this
    (synth.principled)."""
    parts = {}
    for kind in ("principled_sss", "principled_sss_off"):
        parts[kind] = _render(tmp_dir, kind, _material(kind), samples=64, passes=SPLIT_PASSES)
    p = parts["principled_sss"]
    assert not [k for k in p if k.lower().startswith("subsurface")], sorted(p)
    diffuse = p["Diffuse Color"] * (p["Diffuse Direct"] + p["Diffuse Indirect"])
    glossy = p["Glossy Color"] * (p["Glossy Direct"] + p["Glossy Indirect"])
    np.testing.assert_allclose(diffuse + glossy, p["Combined"], rtol=1e-5, atol=1e-7)
    q = parts["principled_sss_off"]
    plain = q["Diffuse Color"] * (q["Diffuse Direct"] + q["Diffuse Indirect"])
    sel = plain.mean(-1) > 0.3 * plain.mean(-1).max()
    ratio = diffuse[sel].sum(0) / plain[sel].sum(0)
    print("diffuse passes with SSS / without, R G B:", np.round(ratio, 4), "glossy share",
          round(float(glossy[sel].sum() / p["Combined"][sel].sum()), 4))
    assert np.all(np.abs(ratio - 1) < 0.1)
