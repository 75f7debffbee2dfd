"""The 3-D view of a report without CT frames the bulk of the cloud, not its stray points."""

from __future__ import annotations

import numpy as np

from pipeline.report.html import figure_3d
from pipeline.report.stats import robust_frame


def test_robust_frame_ignores_stray_points_and_keeps_the_path():
    rng = np.random.default_rng(0)
    bulk = rng.uniform(-1.0, 1.0, (10_000, 3))
    stray = np.array([[0.0, 0.0, 50.0], [-40.0, 0.0, 0.0], [0.0, 30.0, 0.0]])
    path = np.array([[0.0, -3.0, 0.0], [0.0, -2.0, 0.0]])
    lo, hi, outside = robust_frame(np.concatenate([bulk, stray]), path)
    assert np.all(hi[[0, 2]] < 1.2) and np.all(lo[[0, 2]] > -1.2)   # the bulk, a little padded
    assert hi[1] < 1.2 and lo[1] <= -3.0                            # the whole camera path
    assert np.all(hi > 0.9) and np.all(lo < -0.9)                   # nothing of the bulk cut off
    n_cut = int(np.sum(np.any((bulk < lo) | (bulk > hi), axis=1)))
    assert outside == n_cut + 3 and n_cut < 100


def test_figure_uses_the_frame():
    pts = np.random.default_rng(1).normal(size=(500, 3))
    fig = figure_3d(cloud=dict(points=pts, colors=np.full((500, 3), 200)), frame=(np.array([-1, -2, -3]), np.array([1, 2, 3])))
    sc = fig.layout.scene
    assert tuple(sc.zaxis.range) == (-3.0, 3.0) and sc.aspectmode == "manual"
    assert sc.aspectratio.z == 1.0 and abs(sc.aspectratio.x - 1 / 3) < 1e-12


def test_png_rendering_frames_the_bulk(tmp_path):
    import matplotlib.image as mpimg

    from pipeline.report.render import render_scene, view_directions

    rng = np.random.default_rng(2)
    pts = np.concatenate([rng.uniform(-1, 1, (3000, 3)), [[40.0, 0, 0], [0, -40.0, 30.0]]])
    rgb = np.full((len(pts), 3), 0.3)
    view = view_directions(pts[:3000], 1)[0]
    inked = []
    for q in (0.0, 0.005):
        png = render_scene(tmp_path / f"v{q}.png", view=view, points=(pts, rgb), size_px=300, frame_quantile=q)
        img = mpimg.imread(png)[..., :3]
        inked.append(float((img.min(axis=-1) < 0.6).mean()))
    assert inked[1] > 5 * inked[0], inked
