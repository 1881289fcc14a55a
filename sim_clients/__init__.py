"""Simulated arms (Meta-world Sawyer, robosuite Panda) that stand in for hardware. Built by the simulated-arms issue."""
