"""Evaluation and what runs on it: rollouts of a checkpoint, the held-out evaluator and its report,
DAgger, the results-table experiments, the one-task pipeline and contact sheets."""
