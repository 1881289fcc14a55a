"""The algorithm: DMIL (Algorithm 1 of the paper) and its baselines, the networks, the batch types, a naive reference
implementation for checking, and the configuration of variants and hyper-parameters."""
