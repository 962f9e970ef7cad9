"""Evaluation: the predictor protocol, baselines, metrics, noise, reports, variant selection."""
