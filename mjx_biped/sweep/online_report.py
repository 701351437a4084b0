"""An online sweep's outputs: ``summary.csv``, ``envelope.png``, the COM traces and ``REPORT.md``.

Each cell (an online setting) is judged from its robots' verdicts
(``Verdict``): the shares that completed, fell, diverged and stalled with Wilson 95 %
intervals (``stats.wilson``), cycles to complete, the worst COM excursion
against the support limit (m beyond ±0.085; negative: always inside) and the
SA epochs spent.  The envelope is read over floor tilt × added mass, one panel
per combination of the other varied fields (the motion, and any setting
compared, such as Δc or the ankle rule's gain).
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np

from mjx_biped.robot import perturbation
from mjx_biped.runs.rundir import atomic_write, write_text
from mjx_biped.sweep.report import Setting, common_fields, gather, summary_csv, varied_fields
from mjx_biped.sweep.spec import Sweep, show
from mjx_biped.sweep.stats import wilson
from mjx_biped.tasks.online.config import DT
from mjx_biped.tasks.online.verdict import Verdict

OUTPUTS = ("summary.csv", "traces.npz", "com_traces.png", "REPORT.md")
LEVEL = 0.9  # the envelope's edge: the share of robots that complete
HALF = 0.5  # the grid should reach the first condition where fewer than half complete
AXES = ("tilt_deg", "added_mass")
PAPER_MASS = round(perturbation.PAPER_ADDED_MASS, 3)
# The paper's three conditions (Section 4.2): (tilt in degrees, added mass in kg).
PAPER_CONDITIONS = {(0.0, 0.0): "on a flat floor", (1.0, 0.0): "on a floor tilted 1°",
                    (0.0, PAPER_MASS): f"with the {PAPER_MASS:g} kg sphere on the right forearm"}


class Share(NamedTuple):
    """``k`` of ``n`` robots, as a share with its Wilson 95 % interval."""

    k: int
    n: int

    @property
    def value(self) -> float:
        return self.k / self.n if self.n else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return wilson(self.k, self.n)

    def text(self) -> str:
        lo, hi = self.interval
        return f"{100 * self.value:.0f} % ({self.k}/{self.n}; 95 % CI {100 * lo:.0f}–{100 * hi:.0f} %)"


def share(cells: list[Setting], verdict: Verdict) -> Share:
    """The robots of ``cells`` (pooled) whose verdict is ``verdict``."""
    status = np.concatenate([c.data["status"] for c in cells])
    return Share(k=int(np.sum(status == verdict)), n=len(status))


SUMMARY_STATS = ("robots", "run_seed", "completed_share", "completed_ci_low", "completed_ci_high", "fell_share",
                 "fell_ci_low", "fell_ci_high", "diverged_share", "diverged_ci_low", "diverged_ci_high",
                 "stalled_share", "stalled_ci_low", "stalled_ci_high", "timeout_share", "cycles_to_complete_median", "cycles_to_complete_q25", "cycles_to_complete_q75",
                 "worst_excursion_max", "worst_excursion_median", "sa_epochs_median", "sa_epochs_mean",
                 "targets_learned_median", "targets", "longest_wait_max", "longest_wait_median", "cycles_run")


def summary_row(c: Setting) -> dict:
    """One row of ``summary.csv``: a cell's verdicts and measures over its robots."""
    d = c.data
    done = d["status"] == Verdict.COMPLETED
    cycles = d["finished"][done]
    q25, q50, q75 = np.percentile(cycles, [25, 50, 75]) if done.any() else (math.nan,) * 3
    row = {"robots": len(done), "run_seed": c.run_seed}
    for v in (Verdict.COMPLETED, Verdict.FELL, Verdict.DIVERGED, Verdict.STALLED):
        s = share([c], v)
        row[f"{v.label}_share"], (row[f"{v.label}_ci_low"], row[f"{v.label}_ci_high"]) = s.value, s.interval
    return {**row, "timeout_share": share([c], Verdict.RUNNING).value, "cycles_to_complete_median": q50,
            "cycles_to_complete_q25": q25, "cycles_to_complete_q75": q75,
            "worst_excursion_max": float(d["worst_excursion"].max()),
            "worst_excursion_median": float(np.median(d["worst_excursion"])),
            "sa_epochs_median": float(np.median(d["sa_epochs"])), "sa_epochs_mean": float(np.mean(d["sa_epochs"])),
            "targets_learned_median": float(np.median(d["targets"])), "targets": int(d["n_targets"]),
            "longest_wait_max": int(d["longest_wait"].max()), "longest_wait_median": float(np.median(d["longest_wait"])),
            "cycles_run": int(d["cycles_run"])}


# ---------------------------------------------------------------- the envelope


class Panel(NamedTuple):
    """The cells of one combination of the varied fields other than tilt and mass (a motion, a variant)."""

    name: str
    cells: list[Setting]

    def at(self, tilt: float, mass: float) -> list[Setting]:
        return [c for c in self.cells if (c.config.tilt_deg, c.config.added_mass) == (tilt, mass)]

    def at_mass(self, mass: float) -> list[Setting]:
        return [c for c in self.cells if c.config.added_mass == mass]

    def completed(self, tilt: float, mass: float) -> float:
        cells = self.at(tilt, mass)
        return share(cells, Verdict.COMPLETED).value if cells else math.nan


def panels(sweep: Sweep, cells: list[Setting]) -> list[Panel]:
    """The cells split by every varied field but tilt, mass and the seed, in file order."""
    others = [f for f in varied_fields(sweep) if f not in (*AXES, "seed")]
    out: dict[str, list[Setting]] = {}
    for c in cells:
        name = ", ".join(f"{f}={show(getattr(c.config, f))}" for f in others) or "all cells"
        out.setdefault(name, []).append(c)
    return [Panel(name=k, cells=v) for k, v in out.items()]


def axis_values(cells: list[Setting]) -> tuple[list[float], list[float]]:
    """The distinct tilts and added masses of the cells, ascending."""
    return (sorted({c.config.tilt_deg for c in cells}), sorted({c.config.added_mass for c in cells}))


def _edge(panel: Panel, values: list[float], along: str, other: float = 0.0) -> tuple[float | None, float | None]:
    """Along one axis (the other at ``other``): the largest value up to which every cell has ≥ LEVEL completed,
    and the first value where fewer than HALF complete (None: none)."""
    point = (lambda v: (v, other)) if along == "tilt_deg" else (lambda v: (other, v))
    shares = [(v, panel.completed(*point(v))) for v in values if panel.at(*point(v))]
    if not shares:
        return None, None
    held = None
    for v, s in shares:
        if s < LEVEL:
            break
        held = v
    return held, next((v for v, s in shares if s < HALF), None)


def envelope_lines(panel: Panel, tilts: list[float], masses: list[float]) -> list[str]:
    """REPORT.md's sentences on one panel's envelope."""
    lines = []
    for along, values, unit, what in (("tilt_deg", tilts, "°", "tilt (no added mass)"),
                                      ("added_mass", masses, " kg", "added mass (flat floor)")):
        if len(values) < 2:
            continue
        held, broke = _edge(panel, values, along)
        if held is None and broke is None:  # no cell of this panel lies on the axis
            continue
        held_text = "not even at 0" if held is None else f"up to {held:g}{unit}"
        broke_text = (f"fewer than {HALF:.0%} complete from {broke:g}{unit}" if broke is not None else
                      f"the grid (to {values[-1]:g}{unit}) never reaches a condition where fewer than {HALF:.0%} "
                      f"complete: extend it")
        lines.append(f"- **{panel.name}**, {what}: ≥ {LEVEL:.0%} complete {held_text}; {broke_text}.")
    rows = [(m, _edge(panel, tilts, "tilt_deg", m)) for m in masses[1:]]
    rows = [f"{m:g} kg: {'none' if held is None else f'to {held:g}°'}, < {HALF:.0%} from "
            f"{'beyond the grid' if broke is None else f'{broke:g}°'}"
            for m, (held, broke) in rows if len(panel.at_mass(m)) > 1]
    if rows:
        lines.append(f"- **{panel.name}**, tilt with the added mass (≥ {LEVEL:.0%} complete): {'; '.join(rows)}.")
    inside = [c for c in panel.cells if share([c], Verdict.COMPLETED).value >= LEVEL]
    if inside:
        widest = max(inside, key=lambda c: (c.config.tilt_deg + c.config.added_mass, c.config.added_mass))
        lines.append(f"- **{panel.name}**: {len(inside)} of {len(panel.cells)} cells have ≥ {LEVEL:.0%} completed; "
                     f"the largest tilt among them {max(c.config.tilt_deg for c in inside):g}°, the largest mass "
                     f"{max(c.config.added_mass for c in inside):g} kg, together at most "
                     f"{widest.config.tilt_deg:g}° with {widest.config.added_mass:g} kg.")
    else:
        lines.append(f"- **{panel.name}**: no cell has ≥ {LEVEL:.0%} completed.")
    return lines


def comparison_lines(all_panels: list[Panel]) -> list[str]:
    """Which variant widens the envelope, per motion: cells with ≥ LEVEL completed and the pooled completed
    share over the whole grid, each variant against the first (Fisher's exact test on the pooled counts)."""
    from scipy import stats

    by_motion: dict[str, list[Panel]] = {}
    for p in all_panels:
        by_motion.setdefault(p.cells[0].config.motion, []).append(p)
    lines = []
    for motion, ps in by_motion.items():
        if len(ps) < 2:
            continue
        first = share(ps[0].cells, Verdict.COMPLETED)
        for p in ps:
            s = share(p.cells, Verdict.COMPLETED)
            inside = sum(share([c], Verdict.COMPLETED).value >= LEVEL for c in p.cells)
            vs = "" if p is ps[0] else (
                f"; against {ps[0].name}: Fisher p = "
                f"{stats.fisher_exact([[s.k, s.n - s.k], [first.k, first.n - first.k]]).pvalue:.3g}")
            lines.append(f"- {motion}: **{p.name}**: {inside} of {len(p.cells)} cells ≥ {LEVEL:.0%} completed; "
                         f"completed over the grid {s.text()}{vs}.")
        width = lambda p: (sum(share([c], Verdict.COMPLETED).value >= LEVEL for c in p.cells),
                           share(p.cells, Verdict.COMPLETED).value)
        widest = [p for p in ps if width(p) == max(map(width, ps))]
        lines.append(f"- {motion}: the widest envelope is **{widest[0].name}**." if len(widest) == 1 else
                     f"- {motion}: no variant is wider: {', '.join(p.name for p in widest)} tie.")
    return lines


# ---------------------------------------------------------------- the paper's claims


def claim_lines(cells: list[Setting]) -> list[str]:
    """The paper's claims (balance kept in both leg raises in each of its three conditions), judged per cell:
    holds where the completed share's 95 % interval lies at or above LEVEL, fails where it lies below."""
    lines = []
    for c in cells:
        condition = PAPER_CONDITIONS.get((c.config.tilt_deg, c.config.added_mass))
        if condition is None:
            continue
        done = share([c], Verdict.COMPLETED)
        lo, hi = done.interval
        verdict = "holds" if lo >= LEVEL else "fails" if hi < LEVEL else "is undecided"
        d = c.data
        outside = int(np.sum(d["worst_excursion"] > 0))
        lines.append(
            f"- The {c.config.motion} leg raise {condition} (**{c.label}**): the claim {verdict} at {LEVEL:.0%}: "
            f"{done.text()} complete, {share([c], Verdict.FELL).text()} fell, "
            f"{share([c], Verdict.DIVERGED).text()} diverged, {share([c], Verdict.STALLED).k} stalled; {outside} of {len(d['status'])} robots' COM left the "
            f"±0.085 m support at some single-support cycle (worst excursion {d['worst_excursion'].max():+.4f} m); "
            f"median SA epochs {np.median(d['sa_epochs']):.0f}"
            + (f"; {share([c], Verdict.RUNNING).k} timed out (raise max_cycles)." if (d["status"] == Verdict.RUNNING).any() else "."))
    return lines or ["- No cell of this sweep is one of the paper's conditions (flat; 1° tilt; "
                     f"{PAPER_MASS:g} kg): see sweeps/paper_online.toml."]


def _table(cells: list[Setting], rows: list[dict]) -> list[str]:
    head = ("| setting | robots | completed (95 % CI) | fell | diverged | stalled | timed out | "
            "median cycles to complete | worst COM excursion (m) | median SA epochs | longest wait (cycles) |")
    out = [head, "|" + "---|" * (head.count("|") - 1)]
    for c, r in zip(cells, rows):
        out.append(f"| {c.label} | {r['robots']} | {100 * r['completed_share']:.0f} % "
                   f"({100 * r['completed_ci_low']:.0f}–{100 * r['completed_ci_high']:.0f}) | "
                   f"{100 * r['fell_share']:.0f} % | {100 * r['diverged_share']:.0f} % | "
                   f"{100 * r['stalled_share']:.0f} % | {100 * r['timeout_share']:.0f} % | "
                   f"{r['cycles_to_complete_median']:.0f} | {r['worst_excursion_max']:+.4f} | "
                   f"{r['sa_epochs_median']:.0f} | {r['longest_wait_max']} |")
    return out


def report_md(sweep: Sweep, cells: list[Setting], rows: list[dict], cost: tuple[int, float]) -> str:
    """``REPORT.md``: the paper's claims, the envelope, the comparison of variants, then every cell."""
    steps, seconds = cost
    robots = sum(r["robots"] for r in rows)
    lines = [f"# Online sweep {sweep.name}", ""]
    if sweep.description:
        lines += [sweep.description.strip(), ""]
    lines += [f"{len(cells)} cells, {robots} robots (one robot = one annealing chain of eight networks, Algorithms "
              f"3–5 in physics); common settings: {common_fields(sweep)}.  Computed: {steps:,} robot-steps in "
              f"{seconds:.0f} s of group wall time (compile included): {steps / max(seconds, 1e-9):,.0f} "
              f"robot-steps/s.  A robot completes when it holds the last posture; it falls when its COM leaves the "
              f"support (or the left foot unloads) for too long; it diverges when the physics goes non-finite; it "
              f"stalls when a target stays unlearned for stall_cycles (where set); it times out at max_cycles.", "", "## The paper's claims", "", *claim_lines(cells), ""]
    ps = panels(sweep, cells)
    tilts, masses = axis_values(cells)
    if len(tilts) > 1 or len(masses) > 1:
        lines += ["## The envelope", "", f"Completed share over floor tilt × added mass (envelope.png; the black "
                  f"contour is {LEVEL:.0%}).", ""]
        for p in ps:
            lines += envelope_lines(p, tilts, masses)
        lines.append("")
    compared = comparison_lines(ps)
    if compared:
        lines += ["## Which settings widen the envelope", "", *compared, ""]
    return "\n".join([*lines, "## All cells", "", *_table(cells, rows), ""])


# ---------------------------------------------------------------- outputs


def _shown(cells: list[Setting], most: int = 8) -> list[Setting]:
    """The cells whose COM traces are drawn: all of up to ``most``; else each panel's corners of tilt × mass."""
    if len(cells) <= most:
        return cells
    tilts, masses = axis_values(cells)
    corners = {(t, m) for t in (tilts[0], tilts[-1]) for m in (masses[0], masses[-1])}
    return [c for c in cells if (c.config.tilt_deg, c.config.added_mass) in corners][:2 * most]


def write_outputs(sweep: Sweep, groups, results: dict[str, dict]) -> list[str]:
    """Writes ``summary.csv``, ``traces.npz``, the figures and ``REPORT.md`` (each atomically); returns their names."""
    from mjx_biped.viz import plots

    out = sweep.out
    cells = gather(sweep, groups, results)
    rows = [summary_row(c) for c in cells]
    write_text(out / "summary.csv", summary_csv(sweep, cells, rows, SUMMARY_STATS))
    bands = {}
    for c in cells:
        with warnings.catch_warnings():  # samples where every robot has stopped are NaN
            warnings.simplefilter("ignore")
            q = np.nanpercentile(c.data["com"], [10, 50, 90], axis=0)  # [3, T, 2]
        bands.update({f"s{c.index}_cycle": c.data["record_cycle"], f"s{c.index}_com_q10": q[0],
                      f"s{c.index}_com_median": q[1], f"s{c.index}_com_q90": q[2]})
    bands["labels"] = np.array(sweep.labels)
    atomic_write(out / "traces.npz", lambda tmp: np.savez_compressed(tmp, **bands))
    shown = _shown(cells)
    atomic_write(out / "com_traces.png", lambda p: plots.com_bands(
        [(c.label, c.data["record_cycle"], c.data["com"]) for c in shown], p, dt=DT,
        title=f"sweep {sweep.name}: COM in the left sole frame (median and 10-90 % of the robots still running)"))
    outputs = list(OUTPUTS)
    tilts, masses = axis_values(cells)
    if len(tilts) > 1 or len(masses) > 1:
        grid = [(p.name, np.array([[p.completed(t, m) for t in tilts] for m in masses])) for p in panels(sweep, cells)]
        atomic_write(out / "envelope.png", lambda p: plots.envelope(grid, tilts, masses, p, level=LEVEL,
                                                                    title=f"sweep {sweep.name}: completed share"))
        outputs.append("envelope.png")
    cost = (sum(int(results[g.id]["robot_steps"]) for g in groups),
            sum(float(results[g.id]["seconds"]) for g in groups))
    write_text(out / "REPORT.md", report_md(sweep, cells, rows, cost))
    return outputs
