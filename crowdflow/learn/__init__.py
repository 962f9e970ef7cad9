"""Learning: training, prediction, baselines, metrics."""
