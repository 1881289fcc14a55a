"""Meta-training: the trainer, resumable checkpoints, and checkpoint -> bundle."""
