"""Triangle meshes with one UV set (read and written by io.obj).

Positions are float64 world coordinates (Z up, metres). Face UV indices may differ from vertex
indices (UV seams), so `uvs`/`face_uvs` are kept apart from `vertices`/`faces`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64, indices into vertices
    uvs: np.ndarray  # (T, 2) float64, v up (OBJ convention)
    face_uvs: np.ndarray  # (F, 3) int64, indices into uvs

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def face_normals(self) -> np.ndarray:
        """Unit geometric normals (F, 3), counter-clockwise winding; degenerate faces give 0."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)

    def vertex_normals(self) -> np.ndarray:
        """Area-weighted vertex normals (V, 3)."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        out = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(out, self.faces[:, k], n)
        length = np.linalg.norm(out, axis=1, keepdims=True)
        return np.divide(out, length, out=np.zeros_like(out), where=length > 0)

    def validate(self, where: str = "mesh") -> list[str]:
        """Problems with the geometry as short strings (empty when fine)."""
        problems = []
        if self.n_vertices == 0 or self.n_faces == 0:
            problems.append("has no triangles")
            return problems
        if not np.all(np.isfinite(self.vertices)):
            problems.append(f"{int((~np.isfinite(self.vertices)).any(axis=1).sum())} vertices are NaN/inf")
        if self.faces.min() < 0 or self.faces.max() >= self.n_vertices:
            problems.append("face vertex index out of range")
        if self.uvs.shape[0] == 0:
            problems.append("has no UV coordinates (one UV set is required)")
        elif self.face_uvs.shape != self.faces.shape or self.face_uvs.min() < 0 or self.face_uvs.max() >= len(self.uvs):
            problems.append("some faces have no UV indices, or UV index out of range")
        elif not np.all(np.isfinite(self.uvs)):
            problems.append("UV coordinates are NaN/inf")
        return problems
