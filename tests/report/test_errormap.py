"""Signed distances and coverage of the error map against exact constructions and a brute-force oracle."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.report import errormap
from pipeline.report.errormap import vertex_normals
from tests.report.conftest import brute_closest, make_tube


def test_signed_distance_exact_offsets_along_face_normals(tube):
    rng = np.random.default_rng(1)
    faces = rng.choice(len(tube.faces), size=400)
    d = rng.uniform(-2.0, 2.0, size=400)
    pts = tube.centroids[faces] + d[:, None] * tube.face_normals_in[faces]
    em = errormap(pts, tube.vertices, tube.faces, tube.normals, max_distance_mm=5.0)
    np.testing.assert_allclose(em.signed_distance_mm, d, atol=1e-5)
    np.testing.assert_allclose(em.closest_points_mm, tube.centroids[faces], atol=1e-5)
    # coplanar neighbour triangles tie at the same distance: the face must hold the closest point
    assert np.all(em.closest_faces >= 0)
    np.testing.assert_allclose(em.distance_mm, np.abs(d), atol=1e-5)


def test_unsigned_distance_matches_brute_force_and_sign_matches_inside_test(tube):
    rng = np.random.default_rng(2)
    r = rng.uniform(4.0, 16.0, 250)
    th = rng.uniform(0, 2 * np.pi, 250)
    z = rng.uniform(-28.0, 28.0, 250)
    pts = np.stack([r * np.cos(th), r * np.sin(th), z], axis=1)
    em = errormap(pts, tube.vertices, tube.faces, tube.normals, max_distance_mm=5.0)
    d_ref, c_ref = brute_closest(pts, tube.vertices[tube.faces])
    np.testing.assert_allclose(em.distance_mm, d_ref, atol=1e-5)
    np.testing.assert_allclose(em.closest_points_mm, c_ref, atol=1e-4)
    # inside the convex faceted tube <=> on the inner side of every face plane
    side = np.einsum("pfd,fd->pf", pts[:, None, :] - tube.centroids[None], tube.face_normals_in)
    inside = np.all(side > 0, axis=1)
    clear = d_ref > 1e-3
    assert np.array_equal(em.signed_distance_mm[clear] > 0, inside[clear])
    assert inside.any() and (~inside).any()


def test_sign_follows_the_given_normals_and_winding_fallback(tube):
    pts = tube.centroids[:50] + 0.5 * tube.face_normals_in[:50]
    em_in = errormap(pts, tube.vertices, tube.faces, tube.normals, 5.0)
    em_out = errormap(pts, tube.vertices, tube.faces, -tube.normals, 5.0)
    np.testing.assert_allclose(em_out.signed_distance_mm, -em_in.signed_distance_mm)
    # without normals the winding decides; reversing the winding flips every sign
    wn = vertex_normals(tube.vertices, tube.faces)
    expect = 1.0 if np.mean(np.einsum("nd,nd->n", wn, tube.normals)) > 0 else -1.0
    em_w = errormap(pts, tube.vertices, tube.faces, None, 5.0)
    em_r = errormap(pts, tube.vertices, tube.faces[:, ::-1], None, 5.0)
    np.testing.assert_allclose(em_w.signed_distance_mm, expect * 0.5, atol=1e-5)
    np.testing.assert_allclose(em_r.signed_distance_mm, -expect * 0.5, atol=1e-5)


def test_coverage_of_half_covered_tube_is_the_axial_gap_capped(tube):
    covered = tube.vertices[:, 2] <= 0
    em = errormap(tube.vertices[covered], tube.vertices, tube.faces, tube.normals, max_distance_mm=5.0)
    # the nearest covered vertex of a vertex at height z > 0 is the one below it on the ring z = 0
    expect = np.minimum(np.maximum(tube.vertices[:, 2], 0.0), 5.0)
    np.testing.assert_allclose(em.coverage_distance_mm, expect, atol=1e-9)
    assert em.coverage_distance_mm.max() == 5.0
    np.testing.assert_allclose(em.signed_distance_mm, 0.0, atol=1e-5)


def test_empty_cloud_gives_uncovered_mesh(tube):
    em = errormap(np.zeros((0, 3)), tube.vertices, tube.faces, tube.normals, max_distance_mm=3.0)
    assert em.signed_distance_mm.shape == (0,)
    assert np.all(em.coverage_distance_mm == 3.0)


def test_single_triangle_vertex_and_edge_regions():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]])
    N = np.tile([0.0, 0, 1], (3, 1))
    pts = np.array([[-1.0, -1, 1], [0.5, -2, -2], [0.25, 0.25, -3], [2, 2, 0]])
    em = errormap(pts, V, F, N, 10.0)
    d_ref, c_ref = brute_closest(pts, V[F])
    np.testing.assert_allclose(em.distance_mm, d_ref, atol=1e-6)
    np.testing.assert_allclose(em.closest_points_mm, c_ref, atol=1e-6)
    s = em.signed_distance_mm
    assert s[0] > 0 and s[1] < 0 and s[2] == pytest.approx(-3)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(points_ct_mm=np.zeros((3, 2))),
        dict(points_ct_mm=np.array([[np.nan, 0, 0]])),
        dict(ct_faces=np.array([[0, 1, 99999]])),
        dict(ct_normals=np.zeros((5, 3))),
        dict(max_distance_mm=0.0),
    ],
)
def test_bad_inputs_raise_input_error(kwargs):
    t = make_tube(n_theta=8, n_z=3)
    args = dict(points_ct_mm=np.zeros((3, 3)), ct_vertices_mm=t.vertices, ct_faces=t.faces, ct_normals=t.normals,
                max_distance_mm=5.0)
    args.update(kwargs)
    with pytest.raises(InputError):
        errormap(**args)
