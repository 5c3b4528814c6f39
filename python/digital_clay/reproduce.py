"""Reproductions of the thesis' experiments, one module per chapter, each writing a
``report.md`` with its figures and tables and a ``metrics.json``."""

from __future__ import annotations

import importlib
from typing import Callable

#: chapter → module under ``digital_clay.experiments``
CHAPTERS: dict[str, str] = {name: name.replace("-", "_") for name in ("ch3", "ch4", "ch5", "ch6", "ch7", "ch7-surface")}

#: The chapters whose ``run`` takes ``quick=True`` (leave out the longest runs).
QUICK = ("ch7-surface",)


def get(chapter: str) -> Callable:
    """The ``run(out, seed, show_progress)`` of a chapter."""
    if chapter not in CHAPTERS:
        raise ValueError(f"unknown chapter {chapter!r}; known: {', '.join(CHAPTERS)}")
    return importlib.import_module(f"digital_clay.experiments.{CHAPTERS[chapter]}").run
