"""From a trained SDF to a clean coloured mesh."""
