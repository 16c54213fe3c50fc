"""Perception on images: table plane and proposals, optical flow, motion masks, frame selection."""
