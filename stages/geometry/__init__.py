"""Geometry: rigid transforms, the pinhole camera, rigid registration."""
