"""Evaluation: recognition metrics and plots, dataset caches, radius sweeps and the isometric-model check."""
