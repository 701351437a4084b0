"""Hyperparameter sweeps of offline SA training (Algorithm 2 on the Section 4.1 task).

One module per job:

- ``spec``: the TOML sweep file, parsed and validated into a ``Sweep``; ``run_seed``;
- ``grouping``: settings packed into ``Group``s by static shape (``plan``);
- ``cache``: the sweep directory (atomic writes, the ``groups/`` cache, ``done.json``);
- ``execute``: running a group, and ``run``, the resumable sweep;
- ``stats``: censored epochs to converge, bootstrap intervals, Mann–Whitney U;
- ``report``: ``summary.csv``, ``curves.npz``, ``REPORT.md`` and the figures.

``python -m mjx_biped.sweep FILE`` runs a sweep file (``mjx_biped.cli.sweep``).
"""

from mjx_biped.sweep.execute import run
from mjx_biped.sweep.grouping import plan
from mjx_biped.sweep.spec import Sweep, SweepError, load, parse, run_seed

__all__ = ["Sweep", "SweepError", "load", "parse", "plan", "run", "run_seed"]
