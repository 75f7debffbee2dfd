import numpy as np
import pytest

from pipeline.ct.clean import clean_mesh
from pipeline.mesh_utils import vertex_normals
from pipeline.errors import InputError

from .conftest import open_cylinder


def _radial_sign(V, F):
    """Mean sign of the vertex normals against the direction to the z axis (+1 = into the lumen)."""
    N = vertex_normals(V, F)
    to_axis = -np.column_stack([V[:, 0], V[:, 1], np.zeros(len(V))])
    return np.mean(np.sign(np.sum(N * to_axis, axis=1)))


def test_open_tube_gets_normals_into_lumen_even_when_scrambled():
    V, F = open_cylinder()
    rng = np.random.default_rng(0)
    flip = rng.random(len(F)) < 0.4
    F2 = F.copy()
    F2[flip] = F2[flip][:, ::-1]
    # duplicated vertices (triangle soup, as in STL) and a degenerate and a duplicate face
    soup_V = V[F2].reshape(-1, 3)
    soup_F = np.arange(len(soup_V)).reshape(-1, 3)
    soup_F = np.vstack([soup_F, [[0, 0, 1]], soup_F[:1]])
    Vc, Fc, info = clean_mesh(soup_V, soup_F)
    assert len(Vc) == len(V) and len(Fc) == len(F)
    assert info["merged_vertices"] == len(soup_V) - len(V)
    assert info["dropped_faces"] == 2
    assert _radial_sign(Vc, Fc) == 1.0


def test_closed_sphere_normals_point_inward():
    import trimesh

    s = trimesh.creation.icosphere(3, radius=10.0)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    Vc, Fc, info = clean_mesh(V, F)
    N = vertex_normals(Vc, Fc)
    assert np.all(np.sum(N * -Vc, axis=1) > 0)
    assert info["watertight"] and info["components"] == 1


def test_two_components_oriented_separately():
    V1, F1 = open_cylinder(radius=5)
    V2, F2 = open_cylinder(radius=5)
    V2 = V2 + [30, 0, 0]
    V = np.vstack([V1, V2])
    F = np.vstack([F1, F2[:, ::-1] + len(V1)])
    Vc, Fc, info = clean_mesh(V, F)
    assert info["components"] == 2
    N = vertex_normals(Vc, Fc)
    centre = np.where(Vc[:, :1] > 15, 30.0, 0.0)
    to_axis = -np.column_stack([Vc[:, 0] - centre[:, 0], Vc[:, 1], np.zeros(len(Vc))])
    assert np.all(np.sum(N * to_axis, axis=1) > 0)


def test_unrepairable_meshes():
    with pytest.raises(InputError, match="coincide"):
        clean_mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    V = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    with pytest.raises(InputError, match="non-degenerate"):
        clean_mesh(V, np.array([[0, 1, 2]]))
    # a fan of 6 triangles on one edge: non-manifold
    V = np.array([[0, 0, 0], [0, 0, 1]] + [[np.cos(a), np.sin(a), 0.5] for a in np.linspace(0, 3, 6)], float)
    F = np.array([[0, 1, k] for k in range(2, 8)])
    with pytest.raises(InputError, match="non-manifold"):
        clean_mesh(V, F)
