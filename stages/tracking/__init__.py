"""Per-frame object pose tracks: the initial tracks (scene flow and ICP, chained), their on-disk
format, rest re-registration, smoothing."""
