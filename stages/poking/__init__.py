"""Poking: the paper's policy (supplementary Algorithm 1) and the session that runs it."""
