"""Wavefront OBJ: triangle meshes with one UV set.

The capture's OBJ holds world coordinates as they are (Z up, metres): no axis conversion here.
Polygons are fan-triangulated; positions are float64; normals, groups and materials are ignored.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..base.atomic import atomic_path
from ..base.errors import FaceLightError
from ..geometry.mesh import Mesh


def _index(token: str, count: int, path: Path, lineno: int) -> int:
    i = int(token)
    if i < 0:
        i = count + i  # OBJ relative index
    else:
        i -= 1
    if not 0 <= i < count:
        raise FaceLightError(f"line {lineno}: index {token} out of range (have {count})", str(path))
    return i


_LAST_OBJ: dict = {}  # (path, mtime, size) -> Mesh of the last file parsed (validate, then fit, read it twice)


def load_obj(path: str | Path) -> Mesh:
    """Read positions, one UV set and faces; normals, groups and materials are ignored. The last
    file parsed is remembered (keyed by path, modification time and size) and returned as a copy."""
    path = Path(path)
    try:
        st = path.stat()
        key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    except OSError:
        key = None
    if key is None:
        return _parse_obj(path)
    if key not in _LAST_OBJ:
        mesh = _parse_obj(path)
        _LAST_OBJ.clear()
        _LAST_OBJ[key] = mesh
    m = _LAST_OBJ[key]
    return Mesh(m.vertices.copy(), m.faces.copy(), m.uvs.copy(), m.face_uvs.copy())


def _parse_obj(path: Path) -> Mesh:
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise FaceLightError("mesh file not found", str(path)) from None
    except (OSError, UnicodeDecodeError) as err:
        raise FaceLightError(f"cannot read mesh: {err}", str(path)) from None
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    faces: list[int] = []
    face_uvs: list[int] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line or line[0] == "#":
            continue
        parts = line.split()
        if not parts:
            continue
        tag = parts[0]
        try:
            if tag == "v":
                verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
            elif tag == "vt":
                uvs.append([float(parts[1]), float(parts[2])])
            elif tag == "f":
                corners = parts[1:]
                if len(corners) < 3:
                    raise FaceLightError(f"line {lineno}: face with fewer than 3 corners", str(path))
                vi, ti = [], []
                for c in corners:
                    fields = c.split("/")
                    vi.append(_index(fields[0], len(verts), path, lineno))
                    ti.append(_index(fields[1], len(uvs), path, lineno) if len(fields) > 1 and fields[1] else -1)
                for k in range(1, len(vi) - 1):
                    faces.extend((vi[0], vi[k], vi[k + 1]))
                    face_uvs.extend((ti[0], ti[k], ti[k + 1]))
        except (ValueError, IndexError):
            raise FaceLightError(f"line {lineno}: malformed {tag!r} record: {line.strip()[:60]!r}", str(path)) from None
    mesh = Mesh(
        vertices=np.asarray(verts, dtype=np.float64).reshape(-1, 3),
        faces=np.asarray(faces, dtype=np.int64).reshape(-1, 3),
        uvs=np.asarray(uvs, dtype=np.float64).reshape(-1, 2),
        face_uvs=np.asarray(face_uvs, dtype=np.int64).reshape(-1, 3),
    )
    return mesh


def write_obj(path: str | Path, mesh: Mesh, header: str = "FaceLight mesh") -> Path:
    """Atomic OBJ with 'v', 'vt' and 'f v/vt' records; repr-exact float formatting."""
    path = Path(path)
    lines = [f"# {header}", f"# {mesh.n_vertices} vertices, {mesh.n_faces} triangles, one UV set"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist()]
    lines += [f"vt {u!r} {v!r}" for u, v in mesh.uvs.tolist()]
    f = mesh.faces + 1
    t = mesh.face_uvs + 1
    lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(f.tolist(), t.tolist())]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8", newline="\n")
    return path
