"""OBJ reading: the last-file cache returns independent copies and notices a changed file."""

import os

import numpy as np

from facelight_addon.geometry.mesh import Mesh
from facelight_addon.io.obj import load_obj, write_obj


def _quad(z=0.0):
    return Mesh(np.array([[0, 0, z], [1, 0, z], [1, 1, z], [0, 1, z]], float), np.array([[0, 1, 2], [0, 2, 3]]),
                np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float), np.array([[0, 1, 2], [0, 2, 3]]))


def test_cached_copy_is_independent_and_a_changed_file_is_read_again(tmp_path):
    p = write_obj(tmp_path / "m.obj", _quad(0.0))
    a = load_obj(p)
    a.vertices[:] = 99.0  # a caller's edit must not reach the next load
    b = load_obj(p)
    np.testing.assert_array_equal(b.vertices, _quad(0.0).vertices)
    write_obj(p, _quad(0.5))
    st = os.stat(p)
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a distinct mtime even on coarse clocks
    c = load_obj(p)
    np.testing.assert_array_equal(c.vertices[:, 2], 0.5)
