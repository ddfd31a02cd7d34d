"""The vectorized lighting terms (appearance.terms.build_terms, expand_specular) against direct
per-pair formulas on small random problems."""

import numpy as np
import pytest

from facelight_addon.appearance import terms as ft
from facelight_addon.optics import reflectance as rf


def _unit(a):
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def _trilinear(grid, table, P):
    """Reference trilinear interpolation of table (..., Q) at positions P (n, 3), float64."""
    n1 = grid.cells + 1
    x = np.clip((P - grid.lo) / (grid.hi - grid.lo) * grid.cells, 0.0, grid.cells - 1e-9)
    i = np.floor(x).astype(int)
    f = x - i
    out = 0.0
    for d in np.ndindex(2, 2, 2):
        w = np.prod([f[:, k] if d[k] else 1 - f[:, k] for k in range(3)], axis=0)
        q = ((i[:, 0] + d[0]) * n1 + (i[:, 1] + d[1])) * n1 + (i[:, 2] + d[2])
        out = out + w[:, None] * table[:, q].T
    return out


def _problem(seed, blocks):
    rng = np.random.default_rng(seed)
    T, V, G, per = 40, 3, 4, 3
    J = G * per
    P = rng.uniform(-0.1, 0.1, (T, 3))
    N0 = _unit(rng.normal(size=(T, 3)) * 0.4 + [0, 0, 1])
    pos = _unit(rng.normal(size=(J, 3)) * 0.7 + [0, 0, 1]) * 1.2
    lights = rf.PointLights(pos, rng.uniform(0.2, 1.0, (J, 3)), -_unit(pos + rng.normal(size=(J, 3)) * 0.2), None)
    group = np.repeat(np.arange(G), per)
    if blocks:  # frame 0 all lights, then one frame per pair of groups
        member = np.r_[np.ones((1, J), bool), [np.isin(group, (2 * k, 2 * k + 1)) for k in range(G // 2)]]
    else:  # per group, groups 0 and 2 alike: not contiguous blocks (expand_specular's J x 3F path)
        gm = rng.random((5, G)) < 0.5
        gm[:, 2] = gm[:, 0]
        gm[0] = True
        member = gm[:, group]
    ls = ft.LightSet("points", lights, member, group, np.array([pos[group == g].mean(0) for g in range(G)]),
                     None, pos.copy(), [f"f{i}" for i in range(len(member))])
    views = [rf.View(np.array([0.4 * (v - 1), 0.1, 1.5])) for v in range(V)]
    ot = np.sort(rng.integers(0, T, 150))
    ov = rng.integers(0, V, 150)
    model = rf.Model(lobe=rf.make_lobe("ggx", 0.5), ior=1.4, polarization="none")
    fresnel = ft.FresnelGrid(P, views, ls, model, cells=2)
    shadow = rng.uniform(0, 1, (J, T)).astype(np.float32) * (rng.random((J, T)) > 0.2)
    return rng, P, N0, ot, ov, views, ls, model, fresnel, shadow


@pytest.mark.parametrize("blocks", [True, False])
def test_build_terms_matches_per_pair_formulas(blocks):
    rng, P, N0, ot, ov, views, ls, model, fresnel, shadow = _problem(1, blocks)
    terms = ft.build_terms(P, N0, ot, ov, views, ls, model, fresnel, shadow, chunk_pairs=64)
    l, E = ls.lights.incident(P)
    col = ls.lights.intensity
    e = E.sum(-1) / col.sum(-1) * shadow.T * (np.einsum("tjk,tk->tj", l, N0) > 0)
    np.testing.assert_allclose(terms.light_l, l, atol=1e-6)
    np.testing.assert_allclose(terms.light_e, e, rtol=1e-6, atol=1e-7)
    M = np.zeros((len(ot), len(ls.member), 3, 3))
    for o, (t, v) in enumerate(zip(ot, ov)):
        tg = _trilinear(fresnel, fresnel.t[v], P[t:t + 1])[0][ls.group]
        gg = _trilinear(fresnel, fresnel.g[v], P[t:t + 1])[0]
        np.testing.assert_allclose(terms.spec_gain[o], gg, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(terms.to_view[o], _unit(views[v].center - P[t]), atol=1e-12)
        Ej = fresnel.c_view[v] / np.pi * tg * e[t]
        M[o] = np.einsum("fj,j,jc,jk->fck", ls.member, Ej, col, l[t])
    np.testing.assert_allclose(terms.M, M, rtol=1e-5, atol=1e-6 * np.abs(M).max())


@pytest.mark.parametrize("lobe", [rf.make_lobe("ggx", 0.5), rf.make_lobe("beckmann", 0.4),
                                  rf.make_lobe("ggx", 0.5, 0.3, 0.4)])
@pytest.mark.parametrize("blocks", [True, False])
@pytest.mark.parametrize("kernel", ["numpy", "compiled"])
def test_expand_specular_matches_lobe_projected(lobe, blocks, kernel):
    rng, P, N0, ot, ov, views, ls, model, fresnel, shadow = _problem(2, blocks)
    terms = ft.build_terms(P, N0, ot, ov, views, ls, model, fresnel, shadow)
    n = _unit(N0 + rng.normal(size=N0.shape) * 0.1)
    hint = rng.normal(size=n.shape)
    ft.expand_specular(terms, ls, n, hint, lobe, chunk_pairs=100, threads=2, kernel=kernel)
    assert terms.stats["specular_kernel"] == kernel
    t1, t2 = terms.t1, terms.t2
    l = terms.light_l[ot].astype(np.float64)  # (O, J, 3)
    v = terms.to_view[:, None, :]
    nn = n[ot][:, None, :]
    ci, co = np.sum(l * nn, -1), np.sum(v * nn, -1)
    h = _unit(l + v)
    P_, dh, di, do = lobe.projected(np.sum(h * nn, -1), ci, np.broadcast_to(co, ci.shape))
    W = terms.light_e[ot] * (ci > 0) * terms.spec_gain * (co > 1e-6)
    K = ls.member[:, None, :, None] * ls.lights.intensity.T[None, :, :, None]  # (F, 3, J, 1)
    S0 = np.einsum("fcj,oj->ofc", K[..., 0], W * P_)
    # float32 terms: ~1e-5 of the largest value (a sharp lobe amplifies the rounding of h.n)
    np.testing.assert_allclose(terms.S0, S0, rtol=0, atol=1e-4 * np.abs(S0).max())
    for k, t in enumerate((t1, t2)):
        tt = t[ot][:, None, :]
        d = dh * np.sum((l + v) * tt, -1) / np.linalg.norm(l + v, axis=-1) + di * np.sum(l * tt, -1) \
            + do * np.sum(v * tt, -1)
        SG = np.einsum("fcj,oj->ofc", K[..., 0], W * d)
        np.testing.assert_allclose(terms.SG[..., k], SG, rtol=0, atol=1e-4 * np.abs(SG).max())


@pytest.mark.parametrize("lobe", [rf.make_lobe("ggx", 0.45), rf.make_lobe("beckmann", 0.3),
                                  rf.make_lobe("beckmann", 0.5, 0.35, 0.3)])
def test_compiled_specular_equals_numpy_path(lobe):
    """The compiled kernel (float64 arithmetic) and the numpy passes (float32) agree to the
    latter's rounding, with gains per group, back-facing views, texels without lit lights and
    threads."""
    rng, P, N0, ot, ov, views, ls, model, fresnel, shadow = _problem(3, True)
    shadow[:, :5] = 0.0  # five texels with no light at all
    terms = ft.build_terms(P, N0, ot, ov, views, ls, model, fresnel, shadow)
    first = np.r_[0, np.flatnonzero(np.diff(ls.group)) + 1]
    out = {}
    for gains in ("light", "group"):
        if gains == "group":
            terms.spec_gain = np.ascontiguousarray(terms.spec_gain[:, first])
        n = _unit(N0 + rng.normal(size=N0.shape) * 0.6)  # far moves: some views fall behind
        hint = rng.normal(size=n.shape)
        for kernel, threads in (("numpy", 1), ("compiled", 1), ("compiled", 3)):
            ft.expand_specular(terms, ls, n, hint, lobe, threads=threads, kernel=kernel)
            out[kernel, threads] = terms.S0.copy(), terms.SG.copy()
        back = np.sum(terms.to_view * n[ot], -1) <= 1e-6
        assert back.any() and (~back).any()
        S0, SG = out["numpy", 1]
        assert np.all(S0[back] == 0) and np.abs(S0).max() > 0
        for key in (("compiled", 1), ("compiled", 3)):
            np.testing.assert_allclose(out[key][0], S0, rtol=0, atol=2e-5 * np.abs(S0).max())
            np.testing.assert_allclose(out[key][1], SG, rtol=0, atol=2e-5 * np.abs(SG).max())
        np.testing.assert_array_equal(out["compiled", 1][0], out["compiled", 3][0])


def test_specular_kernel_choice():
    rng, P, N0, ot, ov, views, ls, model, fresnel, shadow = _problem(4, True)
    terms = ft.build_terms(P, N0, ot, ov, views, ls, model, fresnel, shadow)
    ft.expand_specular(terms, ls, N0, rng.normal(size=N0.shape), rf.make_lobe("ggx", 0.5))
    assert terms.stats["specular_kernel"] == "compiled"  # numba is a requirement of the fit
    with pytest.raises(ft.FaceLightError, match="unknown specular kernel"):
        ft.expand_specular(terms, ls, N0, N0, rf.make_lobe("ggx", 0.5), kernel="fast")


def test_kernel_self_check_runs_compiled():
    """What the real-Blender smoke test runs: the compiled kernel against its own plain-Python run."""
    from facelight_addon.appearance import specular_kernel as sk

    assert sk.self_check(1) < 1e-6


@pytest.mark.slow
def test_kernel_survives_a_disk_cache_written_under_another_package_name(tmp_path):
    """The same specular_kernel.py imported as another package (the Blender extension tests load
    the repository as `facelight_under_test`) writes numba cache entries the plain package cannot
    unpickle (ModuleNotFoundError, seen in a bench fit after a test run): the kernel then compiles
    afresh and gives the same numbers. Both processes run on a private copy of the core package."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("numba")
    core = Path(ft.__file__).parents[1]
    shutil.copytree(core, tmp_path / "pkg_a", ignore=shutil.ignore_patterns("__pycache__"))
    (tmp_path / "pkg_b").symlink_to(tmp_path / "pkg_a", target_is_directory=True)  # one folder, two names
    run = "import sys; from {p}.appearance import specular_kernel as k; print(k.self_check(), k.available())"
    first = subprocess.run([sys.executable, "-c", run.format(p="pkg_b")], cwd=tmp_path, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    cache = tmp_path / "pkg_a" / "appearance" / "__pycache__"
    assert list(cache.glob("*.nbi")), "numba wrote no cache beside the module"
    (tmp_path / "pkg_b").unlink()  # the other name is gone, its cache entries stay
    second = subprocess.run([sys.executable, "-c", run.format(p="pkg_a")], cwd=tmp_path, capture_output=True,
                            text=True)
    assert second.returncode == 0, second.stderr
    assert float(second.stdout.split()[0]) < 1e-9


@pytest.mark.slow
def test_kernel_cache_goes_to_the_folder_the_extension_names(tmp_path):
    """FACELIGHT_NUMBA_CACHE_DIR (the extension sets it to its user folder): the kernel's disk cache
    is written there and not beside the module (an installed extension's folder may be read-only),
    numba's own CACHE_DIR is left as it was, and a second process loads the cache instead of
    compiling. On a private copy of the core package."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("numba")
    core = Path(ft.__file__).parents[1]
    shutil.copytree(core, tmp_path / "pkg", ignore=shutil.ignore_patterns("__pycache__"))
    cache = tmp_path / "user" / "numba"
    env = {k: v for k, v in __import__("os").environ.items() if k != "NUMBA_CACHE_DIR"}
    env["FACELIGHT_NUMBA_CACHE_DIR"] = str(cache)
    run = ("import time; from numba.core import config; from pkg.appearance import specular_kernel as k; "
           "t = time.monotonic(); d = k.self_check(); "
           "print(d, k.cache_dir(), repr(config.CACHE_DIR), len(k._compiled().stats.cache_hits), time.monotonic() - t)")
    outs = []
    for _ in range(2):
        r = subprocess.run([sys.executable, "-c", run], cwd=tmp_path, env=env, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        outs.append(r.stdout.split())
    assert float(outs[0][0]) < 1e-6 and outs[0][1] == str(cache)
    assert outs[0][2] == "''", "numba's global CACHE_DIR was left changed"
    assert list(cache.rglob("*_expand_range*.nbi")), "no kernel cache in FACELIGHT_NUMBA_CACHE_DIR"
    assert not list((tmp_path / "pkg").rglob("*.nbi")), "numba wrote a cache beside the module"
    assert int(outs[1][3]) > 0, f"the second process compiled afresh: {outs}"
