"""Per-frame object pose tracks: on-disk format, rest re-registration, smoothing."""
