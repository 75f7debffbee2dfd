"""Metrics and histograms against independent computations (statistics module, analytic areas)."""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest

from pipeline.report.errormap import vertex_areas
from pipeline.report.stats import coverage_metrics, distance_metrics, histogram, path_length
from tests.report.conftest import make_tube


def test_distance_metrics_match_statistics_module():
    rng = np.random.default_rng(5)
    d = rng.normal(0.3, 1.2, size=2001)
    m = distance_metrics(d, inlier_threshold_mm=1.0)
    a = [abs(x) for x in d.tolist()]
    assert m["n_points"] == 2001
    assert m["mean_mm"] == pytest.approx(statistics.fmean(a), rel=1e-12)
    assert m["median_mm"] == pytest.approx(statistics.median(a), rel=1e-12)
    assert m["rms_mm"] == pytest.approx(math.sqrt(statistics.fmean(x * x for x in d.tolist())), rel=1e-12)
    assert m["p95_mm"] == pytest.approx(statistics.quantiles(a, n=20, method="inclusive")[-1], rel=1e-12)
    assert m["max_mm"] == max(a)
    assert m["mean_signed_mm"] == pytest.approx(statistics.fmean(d.tolist()), rel=1e-12)
    assert m["std_signed_mm"] == pytest.approx(statistics.pstdev(d.tolist()), rel=1e-9)
    assert m["inlier_fraction"] == sum(x <= 1.0 for x in a) / 2001


def test_distance_metrics_of_nothing_are_nan_not_errors():
    m = distance_metrics(np.zeros(0), 1.0)
    assert m["n_points"] == 0 and math.isnan(m["rms_mm"]) and m["inlier_fraction"] == 0.0


def test_histogram_counts_sum_and_bins_match_a_loop():
    rng = np.random.default_rng(6)
    v = np.concatenate([rng.normal(0, 2.0, 5000), [-5.0, 5.0, -5.0000001, 5.0000001, 0.0]])
    h = histogram(v, -5.0, 5.0, 0.25)
    assert h.counts.sum() == len(v)
    assert len(h.counts) == 40 + 2
    assert h.counts[0] == np.sum(v < -5) and h.counts[-1] == np.sum(v > 5)
    ref = np.zeros(40, int)
    for x in v:
        if -5 <= x <= 5:
            ref[min(int(math.floor((x + 5) / 0.25)), 39)] += 1
    assert np.array_equal(h.counts[1:-1], ref)
    assert h.fractions.sum() == pytest.approx(1.0)
    assert np.isneginf(h.lo[0]) and np.isposinf(h.hi[-1])


def test_coverage_percent_of_half_covered_tube_is_analytic():
    t = make_tube()  # 25 rings 2.5 mm apart from z = -30 to 30
    cov = np.minimum(np.maximum(t.vertices[:, 2], 0.0), 5.0)
    m = coverage_metrics(cov, vertex_areas(t.vertices, t.faces), threshold_mm=2.0)
    # covered rings: z <= 0 (13 rings); the end ring carries half a band: (12 + 0.5) / 24 bands
    assert m["coverage_percent"] == pytest.approx(100 * 12.5 / 24, rel=1e-9)
    assert m["coverage_vertex_percent"] == pytest.approx(100 * 13 / 25)
    perimeter = 48 * 2 * 10 * math.sin(math.pi / 48)
    assert m["ct_area_mm2"] == pytest.approx(perimeter * 60.0, rel=1e-9)


def test_path_length():
    c = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 12]], float)
    assert path_length(c) == pytest.approx(17.0)
    assert path_length(c[:1]) == 0.0


def test_history_series_runs_across_restarting_stages():
    from pipeline.report.stats import history_series

    h = [{"iteration": 0, "stage": "a", "rms_mm": 3.0, "ok": True}, {"iteration": 1, "stage": "a", "rms_mm": 2.0},
         {"iteration": 0, "stage": "b", "rms_mm": 1.0, "scale": 2.0}]
    step, series, stages = history_series(h)
    assert list(step) == [0, 1, 2]
    assert list(series) == ["rms_mm", "scale"]  # bools and the iteration counter are not series
    assert np.isnan(series["scale"][:2]).all() and series["scale"][2] == 2.0
    assert stages == [(0, "a"), (2, "b")]
