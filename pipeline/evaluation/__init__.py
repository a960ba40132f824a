"""Scoring: methods (the model and baselines) on packed pairs, real-image sections."""
