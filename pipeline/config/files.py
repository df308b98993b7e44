"""Telling machine files from scenario files, and checking either."""

from __future__ import annotations

from pathlib import Path

from pipeline.config.loader import ConfigError, ConfigProblem, compose_file, mapping_get

__all__ = ["ConfigProblem", "check_file", "is_scenario"]


def is_scenario(path: Path) -> bool:
    """A scenario names its machine; a machine file describes a vehicle."""
    try:
        node = compose_file(path)
    except ConfigError:
        return False
    return mapping_get(node, "machine") is not None


def check_file(path: Path) -> list[ConfigProblem]:
    """Every problem of a machine or scenario file (empty when it is good)."""
    try:
        if is_scenario(path):
            from pipeline.config.scenario import load_scenario

            load_scenario(path)
        else:
            from pipeline.config.machine import load_machine

            load_machine(path)
    except ConfigError as exc:
        return exc.problems
    return []
