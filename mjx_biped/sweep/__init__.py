"""Hyperparameter sweeps of offline SA training (Algorithm 2 on the Section 4.1 task) and of online
training in physics (Algorithms 3-5: the paper's online claims and the robustness envelope).

One module per job:

- ``spec``: the TOML sweep file, parsed and validated into a ``Sweep`` of one ``Kind`` (offline or online); ``run_seed``;
- ``grouping``: settings packed into ``Group``s by static shape (``plan``);
- ``cache``: the sweep directory (atomic writes, the ``groups/`` cache, ``done.json``);
- ``execute``: running an offline group, and ``run``, the resumable sweep of either kind;
- ``online``: running an online group (cells of robots in one batch);
- ``stats``: censored epochs to converge, bootstrap intervals, Mann–Whitney U, Wilson intervals;
- ``report``: offline ``summary.csv``, ``curves.npz``, ``REPORT.md`` and the figures;
- ``online_report``: online ``summary.csv``, ``envelope.png``, the COM traces and ``REPORT.md``.

``python -m mjx_biped.sweep FILE`` runs a sweep file (``mjx_biped.cli.sweep``).
"""

from mjx_biped.sweep.execute import run
from mjx_biped.sweep.grouping import plan
from mjx_biped.sweep.spec import Sweep, SweepError, load, parse, run_seed

__all__ = ["Sweep", "SweepError", "load", "parse", "plan", "run", "run_seed"]
