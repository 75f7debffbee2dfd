"""Assertions shared by the closest-point tests."""

from __future__ import annotations

import numpy as np


def assert_valid_closest(res, vertices, faces, queries, ref_distances, *, rtol=1e-9):
    """`res` answers the queries exactly, up to ties.

    The distances equal the oracle's (within rtol, plus an absolute floor from the coordinate
    magnitude), and every returned point lies on its returned face (barycentric weights in
    [0, 1] summing to 1 reproduce it) at the returned distance from the query. A point on the
    mesh at the minimal distance is a closest point, so this accepts exactly the tied answers.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    q = np.asarray(queries, dtype=np.float64)
    scale = max(1.0, float(np.abs(v).max()), float(np.abs(q).max()))
    atol = 1e-13 * scale
    d, ref = res.distances, np.asarray(ref_distances)
    assert d.shape == ref.shape and res.points.shape == q.shape
    np.testing.assert_allclose(d, ref, rtol=rtol, atol=atol, err_msg="distances differ from the oracle")
    assert res.faces.dtype == np.int64
    assert ((res.faces >= 0) & (res.faces < f.shape[0])).all()
    b = res.barycentric
    assert (b >= -1e-12).all() and (b <= 1 + 1e-12).all()
    np.testing.assert_allclose(b.sum(1), 1.0, atol=1e-9)
    corners = v[f[res.faces]]  # (N, 3, 3)
    # A barycentric combination reproduces the point up to the needle conditioning; the
    # point itself is checked against the distance below.
    recon = np.einsum("nk,nkd->nd", b, corners)
    edge = np.linalg.norm(corners - corners[:, [1, 2, 0]], axis=2).max(1)
    assert (np.linalg.norm(recon - res.points, axis=1) <= 1e-7 * edge + atol).all(), "point is not on its face"
    np.testing.assert_allclose(np.linalg.norm(res.points - q, axis=1), d, rtol=rtol, atol=atol)


def assert_same_answer(a, b, vertices, faces, queries):
    """Two results are the same answer up to ties (used for hints and threads)."""
    np.testing.assert_allclose(a.distances, b.distances, rtol=1e-12, atol=0)
    assert_valid_closest(b, vertices, faces, queries, a.distances, rtol=1e-12)
