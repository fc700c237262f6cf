"""Evaluation: recognition metrics, plots, dataset caches, cross-validation, radius sweeps and the isometric-model check.

One module per job: `metrics` (ROC, EER, ranks, CMC, summary), `plots` (ROC/CMC/MDS pictures),
`datasets` (manifest, scan selection, the canonical-form cache), `parallel` (worker processes),
`cross_validation` (trained matchers, score fusion), `evaluate` (one matcher on a dataset's forms),
`sweep` (embedding error and recognition against the sphere radius), `isometry` (the
isometric-model check), `codes` (face codes over datasets).
"""
