"""The C++ core's persistent thread pool: answers never depend on the thread count or on other
calls running at the same time, the pool keeps its workers instead of starting threads per call,
and a forked child (multiprocessing's default on Linux) still gets answers."""

from __future__ import annotations

import os
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from pipeline.spatial import STRATEGIES, CovarianceTree, KDTree, closest_points_bruteforce
from pipeline.spatial import _core

from .conftest import queries_around, small_tube
from .helpers import assert_valid_closest

FIELDS = ("points", "distances", "faces", "barycentric")


def assert_identical(a, b):
    """Bit for bit, NaN included (results of different thread counts)."""
    for k in FIELDS:
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert x.tobytes() == y.tobytes(), f"{k} differ"


@pytest.mark.parametrize("mode", ["mesh", "points"])
@pytest.mark.parametrize("name", ["KDTree", "CovarianceTree", "Octree"])
def test_results_identical_for_thread_counts(name, mode):
    """threads=1, 2, 4 (and all cores) give the same bits, cold, hinted and with a maximum
    distance, on a batch of many chunks (the work split is by 1024-query chunks, whatever the
    thread count); a tree built on 1 or 4 threads answers the same too."""
    rng = np.random.default_rng(11)
    v, f = small_tube(4000)
    q = queries_around(rng, v, f, n=3500)  # 7000 queries: 7 chunks
    cls = STRATEGIES[name]

    def build(threads):
        return cls(v, f, threads=threads) if mode == "mesh" else cls.from_points(v, threads=threads)

    trees = [build(1), build(4)]
    assert trees[0].n_nodes == trees[1].n_nodes and trees[0].depth == trees[1].depth
    ref = trees[0].closest_points(q, threads=1)
    ref_hint = trees[0].closest_points(q + 0.05, hint_faces=ref.faces, threads=1)
    ref_max = trees[0].closest_points(q, max_distance=0.3, threads=1)
    assert 0 < ref_max.found.sum() < len(q)  # the maximum distance cuts some queries
    for tree in trees:
        for threads in (1, 2, 4, None):
            assert_identical(ref, tree.closest_points(q, threads=threads))
            assert_identical(ref_hint, tree.closest_points(q + 0.05, hint_faces=ref.faces, threads=threads))
            assert_identical(ref_max, tree.closest_points(q, max_distance=0.3, threads=threads))


def test_pool_and_per_call_threads_agree():
    """The benchmark's peer (new threads per call, the behaviour before the pool) gives the
    same bits as the pool."""
    rng = np.random.default_rng(12)
    v, f = small_tube(3000)
    q = queries_around(rng, v, f, n=2500)
    tree = CovarianceTree(v, f)
    for threads in (2, 4):
        a = tree._core.query(q, None, np.inf, threads, pool=True)
        b = tree._core.query(q, None, np.inf, threads, pool=False)
        for x, y in zip(a, b):
            assert x.tobytes() == y.tobytes()


def test_concurrent_calls_from_python_threads():
    """Four Python threads (as Dask workers run) query one tree at once, threads=2 each, several
    rounds: every answer equals the brute-force oracle and the serial answer, bit for bit."""
    rng = np.random.default_rng(13)
    v, f = small_tube(1200)
    batches = [queries_around(rng, v, f, n=700) for _ in range(4)]  # 1400 queries: 2 chunks
    oracle = [closest_points_bruteforce(v, f, q) for q in batches]
    tree = CovarianceTree(v, f, threads=2)
    serial = [tree.closest_points(q, threads=1) for q in batches]
    results: dict[tuple[int, int], object] = {}
    errors: list[BaseException] = []
    start = threading.Barrier(4)

    def work(k):
        try:
            start.wait()
            for r in range(6):
                results[(k, r)] = tree.closest_points(batches[k], threads=2)
        except BaseException as e:  # noqa: BLE001 (reported by the main thread)
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in threads), "a concurrent query did not return"
    assert not errors, errors
    assert len(results) == 24
    for (k, _), res in results.items():
        assert_valid_closest(res, v, f, batches[k], oracle[k].distances)
        assert_identical(serial[k], res)


def _task_count() -> int:
    return len(os.listdir("/proc/self/task"))


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc to count threads")
def test_pool_keeps_its_workers():
    """After the first threaded call the pool's workers persist; further calls of the same
    width start no thread (the process's thread count and the pool's size stay put)."""
    rng = np.random.default_rng(14)
    v, f = small_tube(2000)
    q = queries_around(rng, v, f, n=2500)
    tree = KDTree(v, f)
    tree.closest_points(q, threads=3)
    workers = _core.pool_workers()
    assert workers >= 2  # two helpers for threads=3 (the caller is the third)
    tasks = _task_count()
    for _ in range(20):
        tree.closest_points(q, threads=3)
    assert _core.pool_workers() == workers
    assert _task_count() == tasks


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_forked_child_gets_answers():
    """A child forked after the pool started has none of its threads: its threaded queries
    must still finish (with a pool of its own) and give the parent's answers."""
    rng = np.random.default_rng(15)
    v, f = small_tube(2000)
    q = queries_around(rng, v, f, n=2500)
    tree = CovarianceTree(v, f)
    ref = tree.closest_points(q, threads=2)  # the parent's pool has workers now
    assert _core.pool_workers() >= 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # Python >= 3.12: fork with threads
        pid = os.fork()
    if pid == 0:  # the child: exit code 0 only for the parent's answer
        code = 1
        try:
            res = tree.closest_points(q, threads=2)
            code = 0 if all(getattr(res, k).tobytes() == getattr(ref, k).tobytes() for k in FIELDS) else 3
        finally:
            os._exit(code)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        time.sleep(0.02)
    else:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        pytest.fail("the forked child's query did not return (deadlock)")
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0, f"child status {status}"
