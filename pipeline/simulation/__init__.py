"""Simulated closed-loop runs and what is built on them: one run, its plot, the fault table."""
