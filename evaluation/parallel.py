"""Worker processes for evaluation: signatures, dissimilarity matrices and per-scan jobs split over a spawn pool.

Workers are started with 'spawn', so what a worker runs is a module-level function and what it
is given must pickle: a matcher travels with its options, while its per-signature caches stay
home (`Matcher.__getstate__`).
"""

from __future__ import annotations

from multiprocessing import get_context

import numpy as np

from facescan.recognition.matchers import dissimilarity_matrix

# Below these sizes starting workers costs more than it saves.
MIN_PARALLEL_FORMS = 8      # forms per signature batch
MIN_PARALLEL_PAIRS = 200    # probe x gallery pairs per matrix
CHUNKS_PER_PROCESS = 4      # work items per worker, so an unlucky slow chunk does not idle the others


def map_jobs(function, jobs: list, *, processes: int = 1, bar=None) -> list:
    """`function` over `jobs` in a spawn pool of `processes` (in order of completion), ticking `bar`."""
    outcomes = []
    if processes > 1 and len(jobs) > 1:
        with get_context("spawn").Pool(processes) as pool:
            for outcome in pool.imap_unordered(function, jobs):
                outcomes.append(outcome)
                if bar:
                    bar.update()
    else:
        for job in jobs:
            outcomes.append(function(job))
            if bar:
                bar.update()
    return outcomes


def _chunks(n: int, processes: int) -> list[list[int]]:
    """Indices 0..n-1 in consecutive, non-empty chunks, `CHUNKS_PER_PROCESS` per process."""
    return [list(c) for c in np.array_split(np.arange(n), processes * CHUNKS_PER_PROCESS) if len(c)]


def _signature_chunk(matcher, forms: list) -> list:
    """Worker: the signatures of some forms."""
    return [matcher.signature(f) for f in forms]


def parallel_signatures(matcher, forms: list, *, processes: int = 2) -> list:
    """Signatures of `forms`, split over `processes` workers when the matcher says its signature is costly.

    (A re-embedded geodesic disc costs ~1 s per form; moments and ICP subsamples cost milliseconds,
    less than starting workers.) The matcher object itself is sent to the workers, options included.
    """
    if processes <= 1 or not getattr(matcher, "costly_signature", False) or len(forms) < MIN_PARALLEL_FORMS:
        return [matcher.signature(f) for f in forms]
    with get_context("spawn").Pool(processes) as pool:
        parts = pool.starmap(_signature_chunk, [(matcher, [forms[i] for i in c]) for c in _chunks(len(forms), processes)])
    return [s for part in parts for s in part]


def _matrix_chunk(matcher, probes: list, gallery: list) -> np.ndarray:
    """Worker: the dissimilarity rows of some probes against the whole gallery."""
    return dissimilarity_matrix(matcher, probes, gallery)


def parallel_dissimilarity_matrix(matcher, probes: list, gallery: list, *, processes: int = 2) -> np.ndarray:
    """(P, G) dissimilarities, probe rows split over `processes` workers for pairwise (ICP-style) matchers.

    The workers get `matcher` itself, so a matcher made with options (``get_matcher(name, trim=0.6)``)
    scores with those options there too.

    Vectorized matchers (those with a ``matrix`` method) and small matrices run in this process, except
    matchers marked ``parallel_rows`` (a costly matrix whose rows are independent, e.g. a cohort fusion of ICPs).
    """
    vectorized = hasattr(matcher, "matrix") and not getattr(matcher, "parallel_rows", False)
    if processes <= 1 or vectorized or len(probes) * len(gallery) < MIN_PARALLEL_PAIRS or len(probes) < 2:
        return dissimilarity_matrix(matcher, probes, gallery)
    with get_context("spawn").Pool(processes) as pool:
        parts = pool.starmap(_matrix_chunk, [(matcher, [probes[i] for i in c], gallery)
                                             for c in _chunks(len(probes), processes)])
    return np.vstack(parts)
