"""Evaluation: the few-shot protocol in simulation, held-out imitation error, result tables and plots."""
