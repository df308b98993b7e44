"""Perception: crop rows (seed 001) and the cut/uncut edge (seed 000) from stereo.

Pure functions of (frame, calibration, mount, parameters); see
``../shared/spec/ALGORITHMS.md`` sections 1-3.
"""
