"""The vector index over enrolled face codes, and the matchers built on it: 'code' and 'shortlist'.

Codes are unit float32 vectors (`facescan.recognition.face_code`), compared by cosine, so the
nearest codes are those of largest dot product. `CodeIndex` keeps them in one contiguous (n, d)
float32 matrix beside their integer ids and searches exactly: one BLAS product of the probes
against the matrix, then a top-k selection that looks only at the blocks that can hold a winner
(each block of `BLOCK` rows contributes its maximum; the k largest block maxima bound the k
largest scores, so only those k blocks are searched: exact, and cheaper than a partition of all n).

Other backends (`BACKENDS`) wrap FAISS and usearch when they are installed (neither is a
dependency): 'faiss-flat' (exact), 'faiss-hnsw' and 'usearch' (HNSW graphs: approximate).
`benchmarks/bench_identify.py --backend NAME` measures them.

Memory: 4 d + 8 bytes per enrolled code (its id); d = 20 (`face_code.LDA_DIMS`): 88 bytes, 88 MB at 10^6
(`python3 benchmarks/bench_identify.py --enrolled 1000000 --json`).

Matchers (registered into `facescan.recognition.matchers.MATCHERS` by `register_code_matchers`):

============  =====  ====================================================================================
'code'        rigid  the face code alone: 1 - cosine (`CodeMatcher`)
'shortlist'   rigid  the code's k = 10 nearest gallery entries, then 'rerank-rigid' on those only:
                     'rigid-upper' on the k, its best 3 re-ordered by 'rigid-lts' + 'rigid-upper'
                     (`ShortlistMatcher`); scores on the calibrated verification scale
============  =====  ====================================================================================
"""

from __future__ import annotations

import numpy as np

from facescan.errors import FacescanError

BLOCK = 1024  # rows per block of the exact top-k selection
BACKENDS = ("numpy", "faiss-flat", "faiss-hnsw", "usearch")


def top_k_exact(scores: np.ndarray, k: int) -> np.ndarray:
    """(P, k) int64 columns of each row's k largest scores, largest first (exact; ties by column).

    Rows of more than a few blocks are cut into `BLOCK`-column blocks: the k blocks with the
    largest maxima hold every one of the k largest scores, so only they are searched.
    """
    scores = np.atleast_2d(np.asarray(scores))
    p, n = scores.shape
    k = min(int(k), n)
    if k < 1:
        raise FacescanError(f"a shortlist needs k >= 1 and a non-empty index, got k={k} over {n} codes")
    out = np.empty((p, k), dtype=np.int64)
    blocks = n // BLOCK
    for row in range(p):
        s = scores[row]
        if blocks <= 4 * k:
            candidates = np.argpartition(-s, k - 1)[:k] if k < n else np.arange(n)
        else:
            full = s[: blocks * BLOCK].reshape(blocks, BLOCK)
            maxima = full.max(1)
            chosen = np.argpartition(-maxima, k - 1)[:k]
            columns = (chosen[:, None] * BLOCK + np.arange(BLOCK)[None, :]).ravel()
            tail = np.arange(blocks * BLOCK, n)
            columns = np.concatenate([columns, tail])
            local = np.argpartition(-s[columns], k - 1)[:k]
            candidates = columns[local]
        order = np.lexsort((candidates, -s[candidates]))
        out[row] = candidates[order]
    return out


class CodeIndex:
    """Enrolled codes (float32, unit length) and their ids; `search` gives the k nearest by cosine.

    Parameters
    ----------
    dim : int, code length
    backend : one of `BACKENDS` ('numpy', exact, by default)
    """

    def __init__(self, dim: int, *, backend: str = "numpy", hnsw_neighbours: int = 32, ef_search: int = 64):
        if backend not in BACKENDS:
            raise FacescanError(f"unknown code index backend {backend!r}; expected one of {', '.join(BACKENDS)}")
        if int(dim) < 1:
            raise FacescanError(f"a code index needs codes of >= 1 dimension, got {dim}")
        self.dim, self.backend = int(dim), backend
        self._codes = np.empty((0, self.dim), dtype=np.float32)
        self._ids = np.empty(0, dtype=np.int64)
        self._capacity = 0
        self._size = 0
        self._engine = None
        if backend != "numpy":
            self._engine = _make_engine(backend, self.dim, hnsw_neighbours, ef_search)

    def __len__(self) -> int:
        return self._size

    @property
    def ids(self) -> np.ndarray:
        return self._ids[: self._size]

    @property
    def codes(self) -> np.ndarray:
        return self._codes[: self._size]

    @property
    def nbytes(self) -> int:
        """Bytes held for the enrolled codes and ids (numpy backend; the others hold a copy of their own)."""
        return int(self._size * (4 * self.dim + 8))

    def add(self, ids, codes) -> None:
        """Enroll codes (n, dim) under integer ids (n,); the matrix grows by doubling (amortized O(1) per code)."""
        ids = np.atleast_1d(np.asarray(ids, dtype=np.int64))
        codes = np.ascontiguousarray(np.atleast_2d(codes), dtype=np.float32)
        if codes.shape != (len(ids), self.dim):
            raise FacescanError(f"adding {len(ids)} ids needs ({len(ids)}, {self.dim}) codes, got {codes.shape}")
        if not np.isfinite(codes).all():
            raise FacescanError("a face code to enroll has non-finite values: its scan did not register; re-scan")
        need = self._size + len(ids)
        if need > self._capacity:
            capacity = max(need, 2 * self._capacity, 1024)
            grown = np.empty((capacity, self.dim), dtype=np.float32)
            grown[: self._size] = self._codes[: self._size]
            grown_ids = np.empty(capacity, dtype=np.int64)
            grown_ids[: self._size] = self._ids[: self._size]
            self._codes, self._ids, self._capacity = grown, grown_ids, capacity
        self._codes[self._size: need] = codes
        self._ids[self._size: need] = ids
        if self._engine is not None:
            self._engine.add(np.arange(self._size, need), codes)
        self._size = need

    def search(self, queries, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(ids (P, k') int64, distances (P, k') float64 = 1 - cosine), nearest first; k' = min(k, len)."""
        queries = np.ascontiguousarray(np.atleast_2d(queries), dtype=np.float32)
        if queries.shape[1] != self.dim:
            raise FacescanError(f"this index holds {self.dim}-dimensional codes; the probe code has {queries.shape[1]}")
        if self._size == 0:
            raise FacescanError("the code index is empty: enroll someone first")
        k = min(int(k), self._size)
        if self._engine is None:
            scores = queries @ self.codes.T
            rows = top_k_exact(scores, k)
            similarity = np.take_along_axis(scores, rows, axis=1)
        else:
            rows, similarity = self._engine.search(queries, k)
        return self.ids[rows], 1.0 - similarity.astype(np.float64)


# ------------------------------------------------------------------------------------------ optional engines
class _FaissEngine:
    def __init__(self, kind: str, dim: int, neighbours: int, ef_search: int):
        import faiss
        if kind == "faiss-flat":
            self.index = faiss.IndexFlatIP(dim)
        else:
            self.index = faiss.IndexHNSWFlat(dim, neighbours, faiss.METRIC_INNER_PRODUCT)
            self.index.hnsw.efSearch = ef_search

    def add(self, rows, codes):
        self.index.add(codes)

    def search(self, queries, k):
        similarity, rows = self.index.search(queries, k)
        return rows.astype(np.int64), similarity


class _UsearchEngine:
    def __init__(self, dim: int, neighbours: int, ef_search: int):
        from usearch.index import Index
        self.index = Index(ndim=dim, metric="ip", dtype="f32", connectivity=neighbours, expansion_search=ef_search)

    def add(self, rows, codes):
        self.index.add(np.asarray(rows, dtype=np.uint64), codes)

    def search(self, queries, k):
        matches = self.index.search(queries, k)
        keys = np.atleast_2d(matches.keys).astype(np.int64)
        return keys, 1.0 - np.atleast_2d(matches.distances)


def _make_engine(backend: str, dim: int, neighbours: int, ef_search: int):
    try:
        if backend.startswith("faiss"):
            return _FaissEngine(backend, dim, neighbours, ef_search)
        return _UsearchEngine(dim, neighbours, ef_search)
    except ImportError:
        package = "faiss-cpu" if backend.startswith("faiss") else "usearch"
        raise FacescanError(f"the code index backend {backend!r} needs the package {package} "
                            f"(pip install {package}), or use backend 'numpy'") from None


# ------------------------------------------------------------------------------------------ matchers
class CodeMatcher:
    """'code': the face code alone; dissimilarity 1 - cosine of the unit codes (`face_code.code_distances`).

    Duck-typed like `facescan.recognition.matchers.Matcher`. The model is read on first use from
    `model` (a path) or `face_code.default_model_path()`, so the registry can list the matcher
    before a model is trained.
    """

    space = "rigid"
    trainable = False

    def __init__(self, name: str = "code", *, model=None):
        self.name = name
        self._model_source = model
        self._model = None

    @property
    def model(self):
        from facescan.recognition import face_code
        if self._model is None:
            source = self._model_source
            self._model = source if isinstance(source, face_code.FaceCodeModel) else face_code.load_model(source)
        return self._model

    def fit(self, signatures, labels) -> None:
        """Nothing to learn here: the code is learned once on training subjects (`face_code.train_code`)."""

    def _options(self) -> dict:
        return dict(dim=self.model.dim, region=self.model.region, model=self.model.meta.get("dataset"),
                    model_subjects=self.model.meta.get("training_subjects"))

    def signature(self, form):
        from facescan.recognition.canonical import Signature
        return Signature(self.name, self.model.code(form), meta=dict(options=self._options()))

    def _check(self, signatures) -> np.ndarray:
        for s in signatures:
            if s.matcher != self.name:
                raise FacescanError(f"signature made by matcher '{s.matcher}' given to matcher '{self.name}'")
            if s.meta.get("options") != signatures[0].meta.get("options"):
                raise FacescanError(f"'{self.name}' signatures made by different face-code models: "
                                    f"{s.meta.get('options')} vs {signatures[0].meta.get('options')}; re-enroll")
        return np.stack([s.values for s in signatures]).astype(np.float32)

    def dissimilarity(self, a, b) -> float:
        return float(self.matrix([a], [b])[0, 0])

    def matrix(self, probes, gallery) -> np.ndarray:
        from facescan.recognition.face_code import code_distances
        codes = self._check(list(probes) + list(gallery))
        return code_distances(codes[: len(probes)], codes[len(probes):])

    def __getstate__(self):
        return dict(self.__dict__)


class ShortlistMatcher:
    """'shortlist': the face code's `k` nearest gallery entries, then the re-ranking ICP on those only.

    The ICP stage is 'rerank-rigid' restricted to the shortlist: 'first' ('rigid-upper') on the k
    candidates, its best `top` re-ordered by 'finer' ('rigid-lts') + 'first' (raw mm). Cost per
    probe: one code, one index search, k + top ICP pairs, whatever the gallery size.

    Scores are dissimilarities on the scale of the calibrated verification score
    (`facescan.recognition.verification`: minus the cohort-normalized code score, with the
    model's verifier, else 1 - cosine): the shortlist's values are handed
    out in the ICP's order (`scores.rerank`), so the row's best is the ICP's choice and a
    threshold on that scale means the same on any gallery.
    """

    space = "rigid"
    trainable = False
    cohort_normalized = False
    parallel_rows = True  # each probe row is scored alone: evaluation may split rows over processes

    def __init__(self, name: str, code: CodeMatcher, first, finer, *, k: int = 10, top: int = 3, verifier=None):
        if int(k) < 1 or int(top) < 1:
            raise FacescanError(f"a shortlist needs k >= 1 and top >= 1 candidates, got k={k}, top={top}")
        self.name, self.code, self.first, self.finer = name, code, first, finer
        self.k, self.top = int(k), int(top)
        self.verifier = verifier

    def fit(self, signatures, labels) -> None:
        """Nothing to learn."""

    def signature(self, form):
        from facescan.recognition.canonical import Signature
        parts = [m.signature(form) for m in (self.code, self.first, self.finer)]
        return Signature(self.name, np.concatenate([p.values for p in parts]),
                         meta=dict(options=[p.meta.get("options") for p in parts], lengths=[len(p.values) for p in parts],
                                   parts=[dict(matcher=p.matcher, meta=p.meta) for p in parts]))

    def split(self, s):
        """(code, first, finer) signatures inside a shortlist signature."""
        from facescan.recognition.canonical import Signature
        if s.matcher != self.name:
            raise FacescanError(f"signature made by matcher '{s.matcher}' given to matcher '{self.name}'")
        bounds = np.cumsum([0] + s.meta["lengths"])
        return [Signature(p["matcher"], s.values[lo:hi], meta=p["meta"])
                for p, lo, hi in zip(s.meta["parts"], bounds[:-1], bounds[1:])]

    def dissimilarity(self, a, b) -> float:
        return float(self.matrix([a], [b])[0, 0])

    def _verifier(self):
        """The verifier given, or the one saved beside the model file ('auto'), or None (then cosines)."""
        if isinstance(self.verifier, str) and self.verifier == "auto":
            from facescan.recognition import face_code
            from facescan.recognition.verification import load_verifier, verifier_path
            source = self.code._model_source
            path = verifier_path(source if source is not None and not isinstance(source, face_code.FaceCodeModel)
                                 else face_code.default_model_path())
            self.verifier = load_verifier(path) if path.is_file() else None
        return self.verifier

    def code_scores(self, probe_codes: np.ndarray, gallery_codes: np.ndarray) -> np.ndarray:
        """(P, G) dissimilarities of the code stage: minus the calibrated score, or 1 - cosine without a verifier."""
        verifier = self._verifier()
        if verifier is None:
            from facescan.recognition.face_code import code_distances
            return code_distances(probe_codes, gallery_codes)
        return -verifier.scores(probe_codes, gallery_codes)

    def candidates(self, probe_codes: np.ndarray, gallery_codes: np.ndarray) -> np.ndarray:
        """(P, min(k, G)) gallery columns of each probe's k nearest codes, nearest first."""
        return top_k_exact(probe_codes @ gallery_codes.T, self.k)

    def matrix(self, probes, gallery) -> np.ndarray:
        ps, gs = [self.split(s) for s in probes], [self.split(s) for s in gallery]
        pc = self.code._check([p[0] for p in ps])
        gc = self.code._check([g[0] for g in gs] + [ps[0][0]])[:-1]
        shortlist = self.candidates(pc, gc)
        orders = [decision_order(row, lambda j, i=i: self.first.dissimilarity(ps[i][1], gs[j][1]),
                                 lambda j, i=i: self.finer.dissimilarity(ps[i][2], gs[j][2]), self.top)
                  for i, row in enumerate(shortlist)]
        return scores_in_order(self.code_scores(pc, gc), shortlist, orders)

    def __getstate__(self):
        return dict(self.__dict__)


def decision_order(candidates: np.ndarray, first_pair, finer_pair, top: int) -> np.ndarray:
    """A probe's shortlisted gallery columns in the re-ranking ICP's order, best first ('rerank-rigid' on the list).

    `first_pair(j)` and `finer_pair(j)` are the 'rigid-upper' and 'rigid-lts' dissimilarities (mm) of
    the probe to gallery column j. All candidates are ordered by `first_pair`; its best `top` are
    re-ordered by `finer_pair + first_pair`.
    """
    candidates = np.asarray(candidates)
    coarse = np.array([first_pair(int(j)) for j in candidates])
    by_first = np.argsort(coarse, kind="stable")
    best = by_first[:top]
    refined = np.array([finer_pair(int(candidates[j])) + coarse[j] for j in best])
    return candidates[np.concatenate([best[np.argsort(refined, kind="stable")], by_first[top:]])]


def scores_in_order(scores: np.ndarray, shortlist: np.ndarray, orders: list) -> np.ndarray:
    """(P, G) scores whose shortlisted entries are re-dealt so each row's order on its list is `orders[i]`.

    The shortlist's own values, sorted, are handed out in the given order (`scores.rerank`): the row's
    best is the ICP's choice, and every value stays on the code stage's (calibrated) scale.
    """
    from facescan.recognition.scores import rerank
    keys = np.empty(shortlist.shape)
    for i, (row, order) in enumerate(zip(shortlist, orders)):
        position = {int(j): r for r, j in enumerate(order)}
        keys[i] = [position[int(j)] for j in row]
    return rerank(scores, keys, shortlist)


def register_code_matchers(registry: dict) -> None:
    """Add 'code' and 'shortlist' to a matcher registry (name -> factory of keyword options).

    'shortlist' takes the registry's 'rigid-upper' and 'rigid-lts' (made with the remaining keyword
    options) for its ICP stage; `model` (a path or a `FaceCodeModel`) defaults to the trained model in
    `face_code.default_model_path()`, `verifier` ('auto') to the verifier saved beside the model file when
    there is one (None: cosines).
    """
    def code(model=None):
        return CodeMatcher("code", model=model)

    def shortlist(k: int = 10, top: int = 3, model=None, verifier="auto", **options):
        return ShortlistMatcher("shortlist", CodeMatcher("code", model=model), registry["rigid-upper"](**options),
                                registry["rigid-lts"](**options), k=k, top=top, verifier=verifier)
    registry.setdefault("code", code)
    registry.setdefault("shortlist", shortlist)
