"""Judging tracks: the evaluator of logged tracks and the camera-based track measurement."""
