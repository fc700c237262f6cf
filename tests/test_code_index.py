"""The code index: exact top-k against a brute-force sort, growth, ids, errors; optional FAISS/usearch backends."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition.code_index import BLOCK, CodeIndex, top_k_exact


def unit_codes(rng, n, d):
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.mark.parametrize("n", [7, 5 * BLOCK + 13, 50 * BLOCK + 5])
def test_top_k_exact_matches_a_full_sort(n):
    rng = np.random.default_rng(n)
    scores = rng.normal(size=(3, n)).astype(np.float32)
    for k in (1, 10, 40):
        expected = np.argsort(-scores, axis=1, kind="stable")[:, :k]
        got = top_k_exact(scores, k)
        assert got.shape == (3, min(k, n))
        np.testing.assert_array_equal(np.take_along_axis(scores, got, 1), np.take_along_axis(scores, expected, 1))


def test_top_k_exact_finds_winners_packed_in_one_block():
    # every winner in one block: a selection that kept one candidate per block would miss them
    scores = np.zeros((1, 20 * BLOCK), dtype=np.float32)
    scores[0, 3 * BLOCK: 3 * BLOCK + 10] = np.arange(10, 20)
    assert sorted(top_k_exact(scores, 10)[0].tolist()) == list(range(3 * BLOCK, 3 * BLOCK + 10))


def test_index_returns_the_enrolled_ids_nearest_first_across_growth():
    rng = np.random.default_rng(0)
    codes = unit_codes(rng, 5000, 16)
    index = CodeIndex(16)
    for start in range(0, 5000, 700):  # several additions: the matrix grows past its first capacity
        index.add(np.arange(start, min(start + 700, 5000)) + 100_000, codes[start:start + 700])
    assert len(index) == 5000 and index.nbytes == 5000 * (16 * 4 + 8)
    probe = codes[[42, 4321]] + 0.01 * rng.normal(size=(2, 16)).astype(np.float32)
    ids, distances = index.search(probe, 5)
    assert ids[:, 0].tolist() == [100_042, 104_321]
    brute = 1 - probe @ codes.T
    np.testing.assert_allclose(distances, np.sort(brute, axis=1)[:, :5], atol=1e-5)
    assert (np.diff(distances, axis=1) >= 0).all()


def test_index_errors_say_what_to_do():
    index = CodeIndex(8)
    with pytest.raises(FacescanError, match="empty"):
        index.search(np.ones(8), 3)
    with pytest.raises(FacescanError, match=r"\(2, 8\) codes"):
        index.add([1, 2], np.ones((2, 7)))
    with pytest.raises(FacescanError, match="non-finite"):
        index.add([1], np.full((1, 8), np.nan))
    index.add([1], np.ones((1, 8)) / np.sqrt(8))
    with pytest.raises(FacescanError, match="8-dimensional"):
        index.search(np.ones(9), 1)
    with pytest.raises(FacescanError, match="unknown code index backend"):
        CodeIndex(8, backend="annoy")
    ids, _ = index.search(np.ones(8), 10)   # k beyond the enrolled count gives what there is
    assert ids.tolist() == [[1]]


@pytest.mark.parametrize("backend", ["faiss-flat", "faiss-hnsw", "usearch"])
def test_optional_backends_agree_with_numpy(backend):
    pytest.importorskip("faiss" if backend.startswith("faiss") else "usearch")
    rng = np.random.default_rng(1)
    codes = unit_codes(rng, 3000, 24)
    exact, other = CodeIndex(24), CodeIndex(24, backend=backend)
    for index in (exact, other):
        index.add(np.arange(3000) * 3, codes)
    probes = codes[:20] + 0.02 * rng.normal(size=(20, 24)).astype(np.float32)
    e_ids, e_dist = exact.search(probes, 10)
    o_ids, o_dist = other.search(probes, 10)
    assert (o_ids[:, 0] == e_ids[:, 0]).all()
    overlap = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(e_ids, o_ids)])
    assert overlap >= (1.0 if backend == "faiss-flat" else 0.9)
    np.testing.assert_allclose(o_dist[:, 0], e_dist[:, 0], atol=1e-4)
