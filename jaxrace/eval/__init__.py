"""Evaluation: the one evaluator (episodes, metrics, report) and plots."""
