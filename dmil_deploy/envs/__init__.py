"""Environments: the synthetic task family (no simulator) and, with the `sim` extra, Meta-world and robosuite."""
