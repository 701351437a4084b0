"""A robot's verdict in the online task (JAX-free, so the video can read it)."""

from __future__ import annotations

import enum


class Verdict(enum.IntEnum):
    """A robot's status; the values are stored in run directories (``summary.csv``, checkpoints)."""

    RUNNING = 0
    COMPLETED = 1
    FELL = 2
    DIVERGED = 3
    STALLED = 4  # a target stayed unlearned for ``stall_cycles`` (``OnlineConfig``)

    @property
    def label(self) -> str:
        """As tables write it: ``running``, ``completed``, ``fell``, ``diverged``, ``stalled``."""
        return self.name.lower()
