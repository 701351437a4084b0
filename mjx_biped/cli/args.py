"""Argument parsing shared by the CLIs: one-line errors (exit 2), the range and width types, and the
flags of a config class from its field declarations (``mjx_biped.runs.fields``)."""

from __future__ import annotations

import argparse
import pathlib

from mjx_biped.runs import fields


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit 2, like every other bad input
        self.exit(2, f"{self.prog}: error: {message}\n")


def pair(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.replace(",", " ").split())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers 'LOW,HIGH', got {text!r}") from None
    return lo, hi


def widths(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(x) for x in text.replace(",", " ").split())
    except ValueError:
        widths = ()
    if not widths:
        raise argparse.ArgumentTypeError(f"expected integers like '20' or '32,32', got {text!r}")
    return widths


KINDS = {"int": dict(type=int), "float": dict(type=float), "str": {}, "bool": dict(action="store_const", const=True),
         "pair": dict(type=pair, metavar="LOW,HIGH"), "widths": dict(type=widths)}


def add_arguments(parser: argparse.ArgumentParser, cls, titles: dict[str, str]) -> dict[str, argparse._ArgumentGroup]:
    """One flag per field of config class ``cls``, in the ``--help`` section of its group; returns the sections.

    ``titles`` maps each group of ``cls``'s declarations to its section title.
    Every flag defaults to None, so that ``rundir.config_from_args`` sees
    which were given; the help adds the paper symbol and the default (none
    for a switch, or where the default is None and the help says it).
    """
    sections = {key: parser.add_argument_group(title) for key, title in titles.items()}
    for name, (p, tp) in fields.declarations(cls).items():
        kind = fields.kind(tp)
        default = cls.__dataclass_fields__[name].default
        shown = "" if kind == "bool" or default is None else f" (default {fields.show(default)})"
        text = f"{p.symbol + ', ' if p.symbol else ''}{p.help}{shown}".replace("%", "%%")
        options = {**KINDS[kind], **({"metavar": p.metavar} if p.metavar else {}),
                   **({"choices": p.choices} if p.choices else {})}
        sections[p.group].add_argument(fields.flag(cls, name), dest=name, default=None, help=text, **options)
    return sections


def add_cluster_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags that make a process one of several (``engine.distributed``): not hyperparameters, so
    neither in ``config.json`` nor in a run's identity.  ``python -m mjx_biped.launch`` passes them."""
    g = parser.add_argument_group("several processes (JAX's distributed runtime; python -m mjx_biped.launch "
                                  "starts them on one machine)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="process 0's address for all processes to meet at, or 'auto' (SLURM, Open MPI, ... "
                        "detected by JAX); default: one process")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="processes in the run")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's index in [0, N)")
    g.add_argument("--join-timeout", type=float, default=60.0, metavar="SECONDS",
                   help="how long to wait for every process to join (default 60)")


def join_cluster(ns: argparse.Namespace, prog: str) -> None:
    """Joins the cluster the flags of ``add_cluster_arguments`` describe (nothing for one process).

    Raises:
      distributed.DistributedError: flags that do not fit together; a process that cannot join exits
        with one line and code 2 (``distributed.initialize``).
    """
    from mjx_biped.engine import distributed

    if ns.join_timeout <= 0:
        raise distributed.DistributedError(f"--join-timeout must be positive, got {ns.join_timeout:g}")
    distributed.initialize(distributed.cluster(ns.coordinator, ns.num_processes, ns.process_id, ns.join_timeout),
                           prog)


def agreed_config(ns: argparse.Namespace, config_of) -> tuple:
    """``config_of(ns)`` -> ``(config, run_dir)``, the same on every process (several processes: an error
    one process sees is every process's; a default run directory is process 0's; configs that differ are
    a ``DistributedError``)."""
    from mjx_biped.engine import distributed

    with distributed.agree(fields.ConfigError):
        config, run_dir = config_of(ns)
    if ns.run_dir is None:
        run_dir = pathlib.Path(distributed.main_text(str(run_dir)))
    distributed.check_same(f"{config.to_json()}\n{run_dir}\n{ns.resume} {ns.overwrite}", "configs")
    return config, run_dir
