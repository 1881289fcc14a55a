"""Meta-world: the Sawyer arm with Meta-world's own scripted policies as experts."""
