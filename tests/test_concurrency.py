"""Stages run in pipeline threads at the same time: their GIL-free numba kernels must give the same answers."""

import threading

import numpy as np

from facescan.geometry.surface import RangeGrid
from facescan.recognition.geodesics import all_pairs
from facescan.recognition.smacof import embed_euclidean


def sheet(n=24, curl=0.0):
    rows, cols = np.mgrid[0:n, 0:n].astype(float)
    z = 500.0 + curl * (cols - n / 2) ** 2
    grid = RangeGrid(np.stack([cols * 2.0, rows * 2.0, z], 2), np.ones((n, n), bool))
    return grid.to_surface()


def test_parallel_kernels_from_two_threads_agree_with_one_thread():
    surfaces = [sheet(curl=0.0), sheet(curl=0.05)]
    expected = [all_pairs(s) for s in surfaces]
    embeddings = [embed_euclidean(d, iterations=10).points for d in expected]
    results = [None, None]

    def work(k):
        for _ in range(3):
            distances = all_pairs(surfaces[k])
            results[k] = (distances, embed_euclidean(distances, iterations=10).points)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for k in range(2):
        np.testing.assert_allclose(results[k][0], expected[k], rtol=1e-12)
        np.testing.assert_allclose(results[k][1], embeddings[k], rtol=1e-9, atol=1e-9)


def test_threading_layer_is_thread_safe():
    import numba
    import facescan  # noqa: F401  (sets the layer)
    all_pairs(sheet(n=6))  # a parallel kernel has run, so the layer is chosen
    assert numba.threading_layer() in ("tbb", "omp")
