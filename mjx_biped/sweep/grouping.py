"""The plan of a sweep: its settings packed into groups by static shape.

Settings that share their static shapes (offline: network, K, proposal kind,
chains, epochs, chunk length; online: motion, network, K, physics backend,
robots, cycles) are packed along a settings axis S and run as one compiled
program, in groups of at most ``group_chains`` chains (online: robots), one
group after another (the offline engine is fastest at ~32 chains per device);
with several processes ``deal`` says which process computes which group.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

from mjx_biped.sweep.spec import Sweep, digest, kind_of, run_seed


def static_config(config):
    """``config`` with its traced fields at their defaults: what fixes the compiled program."""
    kind = kind_of(config)
    return dataclasses.replace(config, **{k: getattr(kind.default, k) for k in kind.dynamic})


class Group(NamedTuple):
    """Settings packed along S into one call of one compiled program.

    Attributes:
      id: a hash of the group's configurations (the name of its result file).
      static: the shared static configuration.
      members: indices of its settings in ``Sweep.configs``.
      slots: its settings axis S; a last, smaller group is padded with copies
        of its last member (results dropped) so that it reuses the program.
    """

    id: str
    static: Any
    members: tuple[int, ...]
    slots: int


def run_configs(sweep: Sweep, members) -> list:
    """The configurations the members actually run: their seed replaced by ``run_seed`` and, online, ``physics =
    "auto"`` resolved to the backend it runs on here, so that a group's id and file name their engine (a group
    computed natively is not taken for an MJX one on an accelerator)."""
    seeded = [dataclasses.replace(sweep.configs[i], seed=run_seed(sweep.configs[i])) for i in members]
    return [c.resolved() for c in seeded] if sweep.task == "online" else seeded


def plan(sweep: Sweep) -> tuple[Group, ...]:
    """Groups the settings: same static shapes together, in file order, at most ``group_chains`` chains each.

    Settings of one static shape are split into groups of one size S (the last
    one padded up to it), so that they all share one compiled program.
    """
    by_shape: dict[Any, list[int]] = {}
    for i, config in enumerate(sweep.configs):
        by_shape.setdefault(static_config(config), []).append(i)
    groups = []
    for static, members in by_shape.items():
        size = min(len(members), max(1, sweep.group_chains // static.chains))
        for start in range(0, len(members), size):
            chunk = tuple(members[start:start + size])
            ident = {"slots": size, "members": [dataclasses.asdict(c) for c in run_configs(sweep, chunk)]}
            groups.append(Group(id=digest(ident), static=static, members=chunk, slots=size))
    return tuple(groups)


def proposals(sweep: Sweep, group: Group) -> int:
    """Proposals a group evaluates: settings (with padding) × chains × epochs × K."""
    return group.slots * group.static.chains * group.static.epochs * group.static.k


def robot_cycles(sweep: Sweep, group: Group) -> int:
    """Robot-cycles an online group runs at most: settings (with padding) × robots × max cycles."""
    return group.slots * group.static.chains * group.static.max_cycles


UNITS = {"offline": ("prop", proposals), "online": ("robot-cycle", robot_cycles)}


def work(sweep: Sweep, group: Group) -> int:
    """What a group computes, in the sweep kind's unit (``UNITS``: proposals or robot-cycles)."""
    return UNITS[sweep.task][1](sweep, group)


def deal(sweep: Sweep, groups, processes: int) -> tuple[tuple[tuple[Group, ...], ...], tuple[Group, ...]]:
    """Which of ``processes`` processes computes which of ``groups``: ``(own, shared)``.

    ``own[p]`` are the groups process p computes alone, ``shared`` those every
    process computes together (each sharded over all of them).  Whole rounds of
    ``processes`` groups are dealt, the most ``work`` first, each to the process
    with the least work so far; the rest, fewer than ``processes`` and the least
    work, are shared (dealt, they would leave a process idle).  Each keeps the plan's order.
    """
    order = sorted(range(len(groups)), key=lambda i: -work(sweep, groups[i]))  # ties in the plan's order
    dealt = len(groups) - len(groups) % processes
    own, load = [[] for _ in range(processes)], [0] * processes
    for i in order[:dealt]:
        p = load.index(min(load))
        own[p].append(i)
        load[p] += work(sweep, groups[i])
    return tuple(tuple(groups[i] for i in sorted(o)) for o in own), tuple(groups[i] for i in sorted(order[dealt:]))
