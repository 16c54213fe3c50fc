"""Metrics as in the paper's official code: pose errors, mesh quality, masks."""
