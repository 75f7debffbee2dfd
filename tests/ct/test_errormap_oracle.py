"""The report's error map against MeshLab's own distance filters (an independent oracle).

The CT is what the product registers against: the phantom airway's CT volume segmented by the
ct stage into ``ct_mesh.ply`` (marching cubes, cleaned, normals into the lumen). The cloud is
what an endoscope reconstruction gives: endoscope views of the true airway wall ray-cast from
camera paths inside the lumen, deformed along the normals, with noise and 15 % outliers
(``tests/fixtures/endoscope_views.py``). :func:`pipeline.report.errormap.errormap` (the function
the report stage calls, on our closest-point engine) must agree with MeshLab (pymeshlab) point
by point:

* unsigned distance to the CT: MeshLab's Hausdorff sampling, every cloud point a sample;
* signed distance: MeshLab's per-vertex distance from another mesh with ``signeddist``;
* CT coverage (CT vertex to the nearest cloud point, capped): Hausdorff from the CT vertices to
  the cloud as a point set.
"""

from __future__ import annotations

import numpy as np
import pytest

pymeshlab = pytest.importorskip("pymeshlab", reason="pymeshlab (the test extra) is the oracle")

MAX_COVERAGE_MM = 5.0


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pipeline.ct.config import CtConfig
    from pipeline.ct.stage import run as ct_stage
    from pipeline.io.ply import read_ply
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import AirwayConfig, CtVolumeConfig
    from pipeline.phantom.ct_volume import make_ct
    from tests.fixtures.endoscope_views import ViewMaker, apply

    tmp = tmp_path_factory.mktemp("oracle")
    airway = make_airway(AirwayConfig(target_triangles=20_000), 0)
    make_ct(airway, CtVolumeConfig(voxel_mm=1.0), 0).save(tmp / "ct.nii.gz")
    ct = read_ply(ct_stage(CtConfig(), source=tmp / "ct.nii.gz", out_dir=tmp / "ct").mesh)
    maker = ViewMaker(airway.vertices_mm, airway.faces)
    rng = np.random.default_rng(7)
    views = [maker.make(rng) for _ in range(3)]
    # the clouds in CT millimetres, as the report sees them after a perfect registration
    points = np.concatenate([apply(v.T_ct_from_cloud, v.points) for v in views])
    return ct, points


def _meshset(*meshes):
    ms = pymeshlab.MeshSet()
    for vertices, faces in meshes:
        if faces is None:
            ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices))
        else:
            ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=np.asarray(faces, np.int32)))
    return ms


def _hausdorff_per_vertex(sampled, target):
    """MeshLab's distance of every vertex of ``sampled`` to ``target`` (mesh or point set), in
    vertex order, and its summary (max, mean, RMS)."""
    ms = _meshset(sampled, target)
    summary = ms.get_hausdorff_distance(
        sampledmesh=0, targetmesh=1, savesample=True, samplevert=True, sampleedge=False, samplefauxedge=False,
        sampleface=False, samplenum=len(sampled[0]), maxdist=pymeshlab.PercentageValue(100))
    # savesample adds the closest points (mesh 2) and the samples with their distance (mesh 3)
    samples = ms.mesh(3)
    assert samples.vertex_number() == len(sampled[0]) == summary["n_samples"]
    np.testing.assert_array_equal(samples.vertex_matrix(), sampled[0])  # every vertex, in order
    return samples.vertex_scalar_array(), ms.mesh(2).vertex_matrix(), summary


def test_distances_and_closest_points_match_meshlab_hausdorff(scene):
    from pipeline.report.errormap import errormap

    ct, points = scene
    em = errormap(points, ct.vertices, ct.faces, ct.normals, max_distance_mm=MAX_COVERAGE_MM)
    d_meshlab, closest_meshlab, summary = _hausdorff_per_vertex((points, None), (ct.vertices, ct.faces))
    assert len(points) > 3000 and em.distance_mm.max() > 2.0  # outliers far off the wall are in the test
    np.testing.assert_allclose(em.distance_mm, d_meshlab, rtol=0, atol=1e-9)
    # the closest points too (a point equidistant from two places may get either: none here)
    np.testing.assert_allclose(em.closest_points_mm, closest_meshlab, rtol=0, atol=1e-6)
    # MeshLab's summary is single precision
    for key, ours in (("max", em.distance_mm.max()), ("mean", em.distance_mm.mean()),
                      ("RMS", np.sqrt(np.mean(em.distance_mm ** 2)))):
        assert ours == pytest.approx(summary[key], rel=1e-6), key


def test_signed_distances_match_meshlab(scene):
    """MeshLab signs by the closest face's normal, the error map by the interpolated vertex
    normals (both into the lumen here): same sign for every point off the wall by > 1 um."""
    from pipeline.report.errormap import errormap

    ct, points = scene
    em = errormap(points, ct.vertices, ct.faces, ct.normals, max_distance_mm=MAX_COVERAGE_MM)
    ms = _meshset((points, None), (ct.vertices, ct.faces))
    ms.compute_scalar_by_distance_from_another_mesh_per_vertex(
        measuremesh=0, refmesh=1, signeddist=True, maxdist=pymeshlab.PercentageValue(100))
    signed_meshlab = ms.mesh(0).vertex_scalar_array()
    # this filter works in single precision internally
    np.testing.assert_allclose(np.abs(em.signed_distance_mm), np.abs(signed_meshlab), rtol=0, atol=1e-5)
    off_wall = np.abs(em.signed_distance_mm) > 1e-3
    assert off_wall.mean() > 0.95
    assert (em.signed_distance_mm < 0).any() and (em.signed_distance_mm > 0).any()  # both sides occur
    np.testing.assert_array_equal(np.sign(em.signed_distance_mm[off_wall]), np.sign(signed_meshlab[off_wall]))


def test_coverage_matches_meshlab(scene):
    from pipeline.report.errormap import errormap

    ct, points = scene
    em = errormap(points, ct.vertices, ct.faces, ct.normals, max_distance_mm=MAX_COVERAGE_MM)
    d_meshlab, _, _ = _hausdorff_per_vertex((ct.vertices, None), (points, None))
    assert 0.05 < np.mean(em.coverage_distance_mm < MAX_COVERAGE_MM) < 0.95  # partly seen, partly not
    np.testing.assert_allclose(em.coverage_distance_mm, np.minimum(d_meshlab, MAX_COVERAGE_MM), rtol=0, atol=1e-9)
