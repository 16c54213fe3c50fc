"""Decomposed neural fields (paper Sec. III-B): encodings, fields, samplers, renderers, losses, training."""
