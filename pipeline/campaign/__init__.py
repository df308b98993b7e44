"""Validation campaigns: randomised closed-loop runs on local processes or a Ray
cluster, every failure kept as a replayable recording, and their report."""
