"""Benchmark: the face code on db30 (test subjects never used to learn it): the code alone, the shortlist, verification.

Prints JSON with
  code          the code alone as a matcher (1 - cosine): rank-1 error, EER, recall at k = 1, 5, 10 (the
                shortlist's recall: the true subject among the k nearest codes), twin errors; and the EER of
                the calibrated verification score (cohort s-norm, `facescan.recognition.verification`)
  shortlist     the station's decision: the code's k = 10 nearest, then the re-ranking ICP on those only
                ('rerank-rigid' on the list: 'rigid-upper' on k pairs, 'rigid-lts' on its best 3); rank-1 error,
                EER (scores on the calibrated scale), twin errors
  rerank_rigid  with --icp full: 'rerank-rigid' over the whole gallery on the same crops, for comparison
  verification  the default threshold (FAR 0.001, calibrated once on the training subjects) applied to
                galleries of 5, 30 and 1000 people: FAR and FRR; twins and each probe's second-best
                match (the hardest impostors) apart. Beyond db30's 30 subjects, enrolled codes are drawn from
                a Gaussian fitted to real enrolled codes (see bench_identify.synthetic_codes), and said so.
  variants      with --variants: code designs side by side, by subject-disjoint 3-fold cross-validation inside
                the TRAINING dataset (how the defaults were chosen; db30 is never used for a choice)

Needs the trained face code (`face_code.TRAIN_COMMAND`) and its verifier. ICP runs on `--processes` workers.

Usage: python3 benchmarks/bench_code.py [--dataset DIR] [--model FILE] [--k 10] [--top 3] [--icp shortlist|full]
       [--processes 2] [--variants] [--training-dataset DIR] > code.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_identify import synthetic_codes  # noqa: E402
from benchmarks.defaults import require_dataset, standard_dataset  # noqa: E402
from facescan.errors import FacescanError  # noqa: E402
from facescan.evaluation.codes import dataset_codes, gallery_split, training_vectors  # noqa: E402
from facescan.evaluation.metrics import recall_at  # noqa: E402
from facescan.evaluation.datasets import cache_code_versions  # noqa: E402
from facescan.evaluation.metrics import summarize  # noqa: E402
from facescan.evaluation.parallel import map_jobs  # noqa: E402
from facescan.recognition import face_code  # noqa: E402
from facescan.recognition.code_index import decision_order, scores_in_order, top_k_exact  # noqa: E402
from facescan.recognition.matchers import get_matcher  # noqa: E402
from facescan.recognition.scores import normalize_rows, rerank, top_candidates  # noqa: E402
from facescan.recognition.verification import DEFAULT_FAR, load_verifier, verifier_path  # noqa: E402

SUMMARY_KEYS = ("rank1_error", "eer", "twin_errors", "rank1_error_without_twins", "n_probes")


def _icp_rows(job: tuple) -> list:
    """Worker: for each probe row, the shortlisted columns in the ICP's order and the first-stage values used."""
    rows, probe_sigs, gallery_sigs, shortlists, top = job
    first, finer = get_matcher("rigid-upper"), get_matcher("rigid-lts")
    out = []
    for row, (upper, lts), shortlist in zip(rows, probe_sigs, shortlists):
        coarse = {}

        def first_pair(j, upper=upper, coarse=coarse):
            coarse[j] = first.dissimilarity(upper, gallery_sigs[j][0])
            return coarse[j]
        order = decision_order(shortlist, first_pair, lambda j, lts=lts: finer.dissimilarity(lts, gallery_sigs[j][1]), top)
        out.append((row, order, coarse))
    return out


def icp_orders(probe_forms, gallery_forms, shortlists, *, top: int, processes: int) -> tuple[list, list]:
    """Per probe: its shortlist in the ICP's decision order, and the 'rigid-upper' values it computed."""
    first, finer = get_matcher("rigid-upper"), get_matcher("rigid-lts")
    gallery_sigs = [(first.signature(f), finer.signature(f)) for f in gallery_forms]
    probe_sigs = [(first.signature(f), finer.signature(f)) for f in probe_forms]
    chunks = [c.tolist() for c in np.array_split(np.arange(len(probe_forms)), max(1, processes * 6)) if len(c)]
    jobs = [(c, [probe_sigs[i] for i in c], gallery_sigs, [shortlists[i] for i in c], top) for c in chunks]
    orders, coarse = [None] * len(probe_forms), [None] * len(probe_forms)
    for part in map_jobs(_icp_rows, jobs, processes=processes):
        for row, order, values in part:
            orders[row], coarse[row] = order, values
    return orders, coarse


def summary_of(scores, probes, gallery) -> dict:
    s = summarize(scores, probes, gallery)
    return {k: s[k] for k in SUMMARY_KEYS} | dict(errors=s["errors"])


def verification_report(verifier, codes, labels, gallery_idx, probe_idx, fitted_codes, sizes, *, seed=0) -> dict:
    """FAR / FRR at the default threshold for galleries of the given sizes (module docstring).

    Impostor claims are by unrelated people; twins' claims are reported apart (`twins`), and so is
    each probe's second-best match: the best-scoring other enrolled person, twins excluded
    (`second_best_far`) and included (`second_best_far_with_twins`).
    """
    threshold = verifier.default_threshold
    rng = np.random.default_rng(seed)
    g_subj = np.array([labels[i].subject for i in gallery_idx])
    p_subj = np.array([labels[i].subject for i in probe_idx])
    twin_of = {lab.subject: lab.twin_of for lab in labels if lab.twin_of is not None}
    twin_of.update({v: k for k, v in list(twin_of.items())})
    real = verifier.scores(codes[probe_idx], codes[gallery_idx])       # (P, G)
    same = p_subj[:, None] == g_subj[None, :]
    twin = np.array([[twin_of.get(int(s)) == int(g) for g in g_subj] for s in p_subj])
    unrelated = ~same & ~twin
    genuine = real[same]
    report = dict(default_far=DEFAULT_FAR, threshold=threshold, normalization=verifier.normalization,
                  calibration=dict(impostor_claims=int(verifier.impostor_scores.size),
                                   genuine_claims=int(verifier.genuine_scores.size),
                                   twin_claims=int(verifier.twin_scores.size),
                                   expected_frr=verifier.expected_frr(threshold),
                                   expected_twin_far=float((verifier.twin_scores >= threshold).mean())
                                   if verifier.twin_scores.size else None, **verifier.meta),
                  frr=float((genuine < threshold).mean()), genuine_claims=int(genuine.size),
                  twins=dict(claims=int(twin.sum()), far=float((real[twin] >= threshold).mean()) if twin.any() else None),
                  galleries={})
    for size in sizes:
        if size <= len(gallery_idx):
            draws = 200 if size < len(gallery_idx) else 1
            counts = np.zeros(6, dtype=np.int64)
            for _ in range(draws):
                chosen = rng.choice(len(gallery_idx), size=size, replace=False)
                rows = np.flatnonzero(np.isin(p_subj, g_subj[chosen]))
                block = real[np.ix_(rows, chosen)]
                imp = unrelated[np.ix_(rows, chosen)]
                other = ~same[np.ix_(rows, chosen)]
                counts += [int((block[imp] >= threshold).sum()), int(imp.sum()),
                           int((np.where(imp, block, -np.inf).max(1) >= threshold).sum()),
                           int((np.where(other, block, -np.inf).max(1) >= threshold).sum()), len(rows),
                           int((block[same[np.ix_(rows, chosen)]] < threshold).sum())]
            report["galleries"][str(size)] = dict(
                enrolled_real=int(size), enrolled_synthetic=0, draws=draws, impostor_claims=int(counts[1]),
                far=counts[0] / max(counts[1], 1), frr=counts[5] / max(counts[4], 1),
                second_best_far=counts[2] / max(counts[4], 1), second_best_far_with_twins=counts[3] / max(counts[4], 1))
        else:
            extra = synthetic_codes(fitted_codes, size - len(gallery_idx), seed=seed + 1)
            synthetic = verifier.scores(codes[probe_idx], extra)
            real_imp = real[unrelated]
            best_unrelated = np.maximum(np.where(unrelated, real, -np.inf).max(1), synthetic.max(1))
            best_other = np.maximum(np.where(~same, real, -np.inf).max(1), synthetic.max(1))
            report["galleries"][str(size)] = dict(
                enrolled_real=len(gallery_idx), enrolled_synthetic=int(size - len(gallery_idx)),
                impostor_claims=int(real_imp.size + synthetic.size),
                far=float(((real_imp >= threshold).sum() + (synthetic >= threshold).sum())
                          / (real_imp.size + synthetic.size)),
                far_real_impostors=float((real_imp >= threshold).mean()),
                far_synthetic_impostors=float((synthetic >= threshold).mean()), frr=report["frr"],
                second_best_far=float((best_unrelated >= threshold).mean()),
                second_best_far_with_twins=float((best_other >= threshold).mean()),
                synthetic="codes drawn from a Gaussian fitted to real enrolled codes, normalized to unit length")
    return report


def variants_report(training_dataset) -> list[dict]:
    """Code designs side by side by subject-disjoint 3-fold cross-validation inside the training dataset."""
    grid = face_code.CodeGrid()
    out = []
    designs = [("upper", "lda", 200, 20), ("upper", "lda", 200, 32), ("upper", "lda", 200, None), ("upper", "lda", 100, 20),
               ("eyes", "lda", 200, 20), ("face", "lda", 200, 20), ("upper", "pca", 59, None), ("upper", "raw", 0, None),
               ("upper, landmark start", "lda", 200, 20)]
    cache = {}
    for region, kind, pca_dims, lda_dims in designs:
        if region not in cache:
            if region == "upper, landmark start":  # registration from the landmark frame only, no other starts
                reference, _, subjects, neutral, forms = cache["upper"]
                mask = grid.region_mask("upper")
                x = np.stack([face_code.residual_vector(face_code.registered_depth(
                    f, face_code.register_to_reference(f, face_code.grid_target(reference, grid), starts=np.eye(3)[None]),
                    grid), reference, mask) for f in forms])
                cache[region] = (reference, x, subjects, neutral, forms)
            else:
                cache[region] = training_vectors(training_dataset, region=region, grid=grid)
        _, x, subjects, neutral, _ = cache[region]
        ids = np.unique(subjects)
        fold = np.array([int(np.searchsorted(ids, s)) % 3 for s in subjects])
        ranks, genuine, impostor = [], [], []
        for f in range(3):
            train, test = fold != f, fold == f
            if kind == "lda":
                mean, projection, _ = face_code.fit_projection(x[train], subjects[train], pca_dims=pca_dims,
                                                               lda_dims=lda_dims)
            elif kind == "pca":
                mean = x[train].mean(0)
                projection = np.linalg.svd(x[train] - mean, full_matrices=False)[2][:pca_dims].T
            else:
                mean, projection = np.zeros(x.shape[1]), np.eye(x.shape[1])
            codes = face_code.project_codes(x, mean, projection)
            g, p = np.flatnonzero(test & neutral), np.flatnonzero(test & ~neutral)
            s = codes[p] @ codes[g].T
            same = subjects[p][:, None] == subjects[g][None, :]
            ranks.append(1 + (s > s[same][:, None]).sum(1))
            genuine.append(-s[same])
            impostor.append(-s[~same])
        from facescan.evaluation.metrics import equal_error_rate
        ranks = np.concatenate(ranks)
        out.append(dict(region=region, projection=kind, pca_dims=pca_dims, lda_dims=lda_dims, dim=int(projection.shape[1]),
                        rank1_error=float((ranks > 1).mean()), recall_at_10=float((ranks <= 10).mean()),
                        eer=equal_error_rate(np.concatenate(genuine), np.concatenate(impostor))[0],
                        probes=int(ranks.size)))
        print(json.dumps(out[-1]), file=sys.stderr)
    return out


def calibration_report(training_dataset) -> list[dict]:
    """The verification scores side by side, calibrated by cross-fitting on the training subjects (twins apart):
    out-of-fold EER and false-reject rate at FAR 0.001, and the threshold each would ship with."""
    from facescan.evaluation.metrics import equal_error_rate
    from facescan.recognition.verification import NORMALIZATIONS, calibrate_verifier
    grid = face_code.CodeGrid()
    _, x, subjects, neutral, _ = training_vectors(training_dataset, region="upper", grid=grid)
    manifest = json.loads((Path(training_dataset) / "manifest.json").read_text())
    twins = {int(s["subject"]): int(s["twin_of"]) for s in manifest["subjects"] if s.get("twin_of") is not None}
    twins.update({b: a for a, b in list(twins.items())})

    def fit(a, labels):
        mean, projection, _ = face_code.fit_projection(a, labels)
        return lambda r: face_code.project_codes(r, mean, projection)
    out = []
    for normalization in NORMALIZATIONS:
        for folds in (3, 6):
            v = calibrate_verifier(x, subjects, neutral, fit, folds=folds, normalization=normalization, twins=twins,
                                   cohort_codes=fit(x, subjects)(x[neutral]))
            threshold = v.threshold_for_far(DEFAULT_FAR)
            out.append(dict(normalization=normalization, folds=folds, threshold=threshold,
                            eer=equal_error_rate(-v.genuine_scores, -v.impostor_scores)[0],
                            frr_at_default_far=v.expected_frr(threshold),
                            twin_far=float((v.twin_scores >= threshold).mean()), impostor_claims=int(v.impostor_scores.size)))
            print(json.dumps(out[-1]), file=sys.stderr)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default=None)
    parser.add_argument("--model", default=None)
    parser.add_argument("--training-dataset", default=None, help="default: the model's training dataset beside --dataset")
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--top", type=int, default=3)
    parser.add_argument("--icp", choices=("shortlist", "full", "none"), default="shortlist",
                        help="ICP pairs: the shortlist's only, or the whole gallery too (adds rerank-rigid)")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--gallery-sizes", default="5,30,1000")
    parser.add_argument("--variants", action="store_true")
    args = parser.parse_args(argv)
    dataset = require_dataset(args.dataset or standard_dataset())
    started = time.time()
    try:
        model_path = Path(args.model) if args.model else face_code.default_model_path()
        model = face_code.load_model(model_path)
        verifier = load_verifier(verifier_path(model_path))
        codes, labels, forms = dataset_codes(model, dataset, processes=args.processes)
    except FacescanError as error:
        raise SystemExit(f"facescan: error: {error}")
    training = Path(args.training_dataset) if args.training_dataset else Path(dataset).parent / model.meta["dataset"]
    test_seeds = {int(s["seed"]) for s in json.loads((Path(dataset) / "manifest.json").read_text())["subjects"]}
    usable = np.isfinite(codes).all(1)
    gallery_idx, probe_idx = gallery_split(labels, usable)
    probes, gallery = [labels[i] for i in probe_idx], [labels[i] for i in gallery_idx]
    p_subj, g_subj = [p.subject for p in probes], [g.subject for g in gallery]
    cosine = face_code.code_distances(codes[probe_idx], codes[gallery_idx])
    calibrated = -verifier.scores(codes[probe_idx], codes[gallery_idx])
    result = dict(
        dataset=Path(dataset).name, model=dict(path_setting=face_code.MODEL_SETTING, dim=model.dim, region=model.region,
                                               **{k: v for k, v in model.meta.items() if k != "subject_seeds"}),
        training_subjects_in_test=len(test_seeds & set(model.meta.get("subject_seeds", []))),
        crop_code_versions=cache_code_versions(forms), unusable_scans=int((~usable).sum()))
    result["code"] = summary_of(cosine, probes, gallery) | dict(
        eer_calibrated=summarize(calibrated, probes, gallery)["eer"],
        **{f"recall_at_{k}": recall_at(cosine, p_subj, g_subj, k) for k in (1, 3, 5, 10)})
    if args.icp != "none":
        probe_forms, gallery_forms = [forms[i] for i in probe_idx], [forms[i] for i in gallery_idx]
        start = time.perf_counter()
        shortlists = top_k_exact(-calibrated, args.k)
        orders, _ = icp_orders(probe_forms, gallery_forms, shortlists, top=args.top, processes=args.processes)
        icp_seconds = time.perf_counter() - start
        final = scores_in_order(calibrated, shortlists, orders)
        result["shortlist"] = summary_of(final, probes, gallery) | dict(
            k=args.k, top=args.top, recall_at_k=recall_at(calibrated, p_subj, g_subj, args.k),
            icp_pairs_per_probe=args.k + args.top, icp_seconds=icp_seconds, processes=args.processes,
            score=f"minus the calibrated verification score ({verifier.normalization}), dealt in the ICP's order")
        print(json.dumps({"shortlist": {k: result["shortlist"][k] for k in SUMMARY_KEYS}}), file=sys.stderr)
        if args.icp == "full":
            # rerank-rigid over the whole gallery: rigid-upper on every pair, normalized per probe, best `top`
            # re-ordered by rigid-lts + rigid-upper (decision_order over all columns gives that order)
            everything = np.tile(np.arange(len(gallery_idx)), (len(probe_idx), 1))
            full_orders, coarse = icp_orders(probe_forms, gallery_forms, everything, top=args.top,
                                             processes=args.processes)
            upper = np.array([[c[j] for j in range(len(gallery_idx))] for c in coarse])
            normalized = normalize_rows(upper)
            candidates = top_candidates(normalized, args.top)
            keys = np.array([[list(o).index(j) for j in row] for o, row in zip(full_orders, candidates)])
            result["rerank_rigid"] = summary_of(rerank(normalized, keys, candidates), probes, gallery)
            result["rigid_upper"] = summary_of(upper, probes, gallery)
    fitted = [codes[gallery_idx]]
    if (training / "manifest.json").is_file():
        train_codes, train_labels, _ = dataset_codes(model, training, processes=args.processes)
        fitted.append(train_codes[[i for i, lab in enumerate(train_labels)
                                   if lab.expression == "neutral" and np.isfinite(train_codes[i]).all()]])
    result["verification"] = verification_report(verifier, codes, labels, gallery_idx, probe_idx,
                                                 np.vstack(fitted).astype(np.float64),
                                                 [int(s) for s in args.gallery_sizes.split(",")])
    if args.variants:
        result["variants"] = variants_report(training)
        result["calibration"] = calibration_report(training)
    result["wall_seconds"] = time.time() - started
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
