"""Evaluation against the simulator's ground truth, with metrics as in the paper's official code:
pose errors, mesh quality, masks; the ``evaluate`` stage's scoring, tables and figure."""
