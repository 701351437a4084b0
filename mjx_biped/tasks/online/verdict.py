"""A robot's verdict in the online task (JAX-free, so the video can read it)."""

from __future__ import annotations

import enum


class Verdict(enum.IntEnum):
    """A robot's status; the values are stored in run directories (``summary.csv``, checkpoints)."""

    RUNNING = 0
    COMPLETED = 1
    FELL = 2
    DIVERGED = 3

    @property
    def label(self) -> str:
        """As tables write it: ``running``, ``completed``, ``fell``, ``diverged``."""
        return self.name.lower()
