"""Evaluation: the offline validation metric, LIBERO rollouts, results and robustness."""
