"""A sweep's outputs from its groups' results: ``summary.csv``, ``curves.npz``, ``REPORT.md`` and the figures.

``REPORT.md`` states each comparison in one sentence with its numbers
(medians, bootstrap intervals, Mann–Whitney U, p, rank-biserial r; see
``stats``); the figures are drawn by ``mjx_biped.viz.plots``.
"""

from __future__ import annotations

import csv
import io
import math
from typing import NamedTuple

import numpy as np

from mjx_biped.runs.rundir import atomic_write, write_text
from mjx_biped.sweep.spec import KINDS, Sweep, run_seed, show
from mjx_biped.sweep.stats import (
    Test,
    censored_epochs,
    first_epoch_at_most,
    mann_whitney,
    median_interval,
    pooled_rate,
    window,
)
from mjx_biped.tasks.offline import training

OUTPUTS = ("curves.npz", "summary.csv", "energy_by_epoch.png", "epochs_to_converge.png", "REPORT.md")


class Setting(NamedTuple):
    """One setting's results, gathered from its group (arrays ``[E, C]`` or ``[C]``)."""

    index: int
    label: str
    config: training.RunConfig
    run_seed: int
    data: dict[str, np.ndarray]

    @property
    def epochs_to_converge(self) -> np.ndarray:
        return censored_epochs(self.data["converged_epoch"], self.config.epochs)

    def at(self, threshold: float) -> np.ndarray:
        """Censored epochs to reach best energy ≤ ``threshold``."""
        return censored_epochs(first_epoch_at_most(self.data["best_energy"], threshold), self.config.epochs)


def gather(sweep: Sweep, groups, results: dict[str, dict]) -> list[Setting]:
    """Per-setting results in file order (a group's own values, ``[]``-shaped, are left out)."""
    out = [None] * len(sweep.configs)
    for g in groups:
        data = results[g.id]
        for j, i in enumerate(g.members):
            per = {k: v[j] for k, v in data.items() if np.ndim(v) > 0}
            out[i] = Setting(index=i, label=sweep.labels[i], config=sweep.configs[i],
                             run_seed=run_seed(sweep.configs[i]), data=per)
    return out


SUMMARY_STATS = ("chains", "epochs", "run_seed", "best_energy_median", "best_energy_iqr", "best_energy_q25",
                 "best_energy_q75", "stable_share", "all_stable_share", "feasible_share", "all_feasible_share",
                 "converge_epoch_median",
                 "converge_epoch_ci_low", "converge_epoch_ci_high", "converged_share", "worse_acceptance_start",
                 "worse_acceptance_end", "worse_acceptance_all", "temperature_start", "temperature_end")


def summary_row(s: Setting) -> dict:
    """One row of ``summary.csv``: the setting's statistics over its seeds."""
    d, cfg, w = s.data, s.config, window(s.config.epochs)
    best = d["final_energy"]
    q25, q50, q75 = np.percentile(best, [25, 50, 75])
    conv = s.epochs_to_converge
    lo, hi = median_interval(conv)
    return {
        "chains": cfg.chains, "epochs": cfg.epochs, "run_seed": s.run_seed,
        "best_energy_median": q50, "best_energy_iqr": q75 - q25, "best_energy_q25": q25, "best_energy_q75": q75,
        "stable_share": float(np.mean(d["final_stable_share"])),
        "all_stable_share": float(np.mean(d["final_stable_share"] >= 1.0)),
        "feasible_share": float(np.mean(d["final_feasible_share"])),
        "all_feasible_share": float(np.mean(d["final_feasible_share"] >= 1.0)),
        "converge_epoch_median": float(np.median(conv)), "converge_epoch_ci_low": lo, "converge_epoch_ci_high": hi,
        "converged_share": float(np.mean(d["converged_epoch"] >= 0)),
        "worse_acceptance_start": pooled_rate(d["worse_accepted"][:w], d["worse"][:w]),
        "worse_acceptance_end": pooled_rate(d["worse_accepted"][-w:], d["worse"][-w:]),
        "worse_acceptance_all": pooled_rate(d["worse_accepted"], d["worse"]),
        "temperature_start": float(d["temperature"][0]), "temperature_end": float(d["temperature"][-1]),
    }


def varied_fields(sweep: Sweep) -> list[str]:
    """Config fields whose value differs between the settings."""
    return [f for f in sweep.kind.fields if len({getattr(c, f) for c in sweep.configs}) > 1]


def cell_text(x) -> str:
    """A value as a ``summary.csv`` cell."""
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x)).lower()
    if isinstance(x, (float, np.floating)):
        return f"{x:.6g}"
    if isinstance(x, tuple):
        return show(x)
    return str(x)


def summary_csv(sweep: Sweep, settings: list[Setting], rows: list[dict], stats: tuple[str, ...] = SUMMARY_STATS) -> str:
    """One row per setting: its index, label and varied fields, then its ``stats`` (offline: ``SUMMARY_STATS``)."""
    varied = varied_fields(sweep)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["setting", "label", *varied, *stats])
    for s, row in zip(settings, rows):
        w.writerow([s.index, s.label, *(cell_text(getattr(s.config, f)) for f in varied),
                    *(cell_text(row[k]) for k in stats)])
    return buf.getvalue()


# ---------------------------------------------------------------- REPORT.md


def _epochs_text(value: float, epochs: int) -> str:
    """An epoch count; ``>E`` for the censored value E + 1."""
    return f">{epochs}" if value > epochs else f"{value:g}"


def _p_text(p: float) -> str:
    return "n/a (all values tie)" if not math.isfinite(p) else f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


def _conv_text(s: Setting, conv: np.ndarray) -> str:
    lo, hi = median_interval(conv)
    n_conv = int(np.sum(conv <= s.config.epochs))
    return (f"median {_epochs_text(float(np.median(conv)), s.config.epochs)} epochs "
            f"(95 % CI [{_epochs_text(lo, s.config.epochs)}, {_epochs_text(hi, s.config.epochs)}]; "
            f"{n_conv}/{len(conv)} converged)")


def _verdict(t: Test, a: str, b: str, faster: str, slower: str) -> str:
    if not (math.isfinite(t.p) and t.p < 0.05):
        return "no significant difference at the 5 % level"
    return f"{a} {faster if t.less > 0.5 else slower} than {b} (p < 0.05)"


def convergence_sentence(a: Setting, b: Setting, threshold: float | None = None) -> str:
    """One sentence: epochs to converge of ``a`` vs ``b`` with medians, intervals, U, p and effect sizes."""
    ca, cb = (a.epochs_to_converge, b.epochs_to_converge) if threshold is None else (a.at(threshold), b.at(threshold))
    tau = a.config.target_energy if threshold is None else threshold
    t = mann_whitney(ca, cb)
    return (f"Epochs until the best energy is ≤ {tau:g}: **{a.label}** {_conv_text(a, ca)} against "
            f"**{b.label}** {_conv_text(b, cb)}; Mann–Whitney U = {t.u:g}, two-sided p = {_p_text(t.p)}; "
            f"a chain of {a.label} converges first with probability {t.less:.2f} (rank-biserial r = {t.rank_biserial:+.2f}): "
            f"{_verdict(t, a.label, b.label, 'converges faster', 'converges slower')}.")


def claim_verdict(a: Setting, b: Setting) -> str:
    """Whether ``a`` converges faster than ``b`` (the primary threshold), with the test's numbers."""
    ca, cb = a.epochs_to_converge, b.epochs_to_converge
    t = mann_whitney(ca, cb)
    if math.isfinite(t.p) and t.p < 0.05:
        verdict = "**Supported**" if t.less > 0.5 else "**Contradicted**"
    else:
        verdict = "**Not shown** (no significant difference)"
    return (f"{verdict} for **{a.label}** against **{b.label}**: {_conv_text(a, ca)} against {_conv_text(b, cb)} "
            f"(best energy ≤ {a.config.target_energy:g}); Mann–Whitney p = {_p_text(t.p)}, "
            f"P({a.label} converges first) = {t.less:.2f}, rank-biserial r = {t.rank_biserial:+.2f}; "
            f"best energy after {a.config.epochs} epochs {np.median(a.data['final_energy']):.4f} against "
            f"{np.median(b.data['final_energy']):.4f} (medians).")


def energy_sentence(a: Setting, b: Setting) -> str:
    """One sentence: best energy reached by ``a`` vs ``b`` with medians, IQRs, p and effect sizes."""
    ea, eb = a.data["final_energy"], b.data["final_energy"]
    t = mann_whitney(ea, eb)
    iqr = lambda e: "–".join(f"{q:.4f}" for q in np.percentile(e, [25, 75]))
    return (f"Best energy after {a.config.epochs} epochs: **{a.label}** median {np.median(ea):.4f} (IQR {iqr(ea)}) "
            f"against **{b.label}** {np.median(eb):.4f} (IQR {iqr(eb)}); Mann–Whitney p = {_p_text(t.p)}; "
            f"a chain of {a.label} ends lower with probability {t.less:.2f} (rank-biserial r = {t.rank_biserial:+.2f}): "
            f"{_verdict(t, a.label, b.label, 'reaches lower energies', 'ends higher')}.")


def acceptance_sentence(s: Setting, row: dict) -> str:
    """One sentence: the share of worse proposals accepted at the start, at the end and over the run."""
    w, e = window(s.config.epochs), s.config.epochs
    pct = lambda x: "n/a" if not math.isfinite(x) else f"{x:.4%}" if 0.999 < x < 1 else f"{x:.1%}"
    temps = s.data["temperature"]
    return (f"**{s.label}** accepts {pct(row['worse_acceptance_start'])} of worse proposals in epochs 1–{w} "
            f"(T = {temps[0]:.4g} to {temps[w - 1]:.4g}), {pct(row['worse_acceptance_end'])} in epochs {e - w + 1}–{e} "
            f"(T = {temps[-w]:.4g} to {temps[-1]:.4g}) and {pct(row['worse_acceptance_all'])} over the whole run.")


def is_paper_schedule(config: training.RunConfig) -> bool:
    """The paper's annealing: T = 1000, DeltaT = 0.85, TempVar = 5, DeltaEpoch = 100, reheat to T, LimitsV ±0.5, K = 100."""
    keys = ("t0", "delta_t", "temp_var", "delta_epoch", "t_reheat", "limits_v", "k", "block")
    return not config.greedy and all(getattr(config, k) == getattr(KINDS["offline"].default, k) for k in keys)


def fastest(settings: list[Setting]) -> list[Setting]:
    """Settings ordered by median censored epochs to converge, then converged share, mean epochs, best energy."""
    key = lambda s: (np.median(s.epochs_to_converge), -np.mean(s.data["converged_epoch"] >= 0),
                     np.mean(s.epochs_to_converge), np.median(s.data["final_energy"]), s.index)
    return sorted(settings, key=key)


def _preamble(sweep: Sweep, settings: list[Setting], base: Setting | None) -> list[str]:
    """The title, the description and what was run and how it is tested."""
    lines = [f"# Sweep `{sweep.name}`", ""]
    if sweep.description:
        lines += [sweep.description.strip(), ""]
    chains = sorted({s.config.chains for s in settings})
    epochs = sorted({s.config.epochs for s in settings})
    lines += [f"{len(settings)} settings × {'/'.join(map(str, chains))} seeds, {'/'.join(map(str, epochs))} epochs of "
              f"K = {'/'.join(sorted({str(s.config.k) for s in settings}))} proposals, on the offline leg-raise task "
              f"(Section 4.1; energy Eq. 3). Converged = best energy ≤ target_energy "
              f"({'/'.join(sorted({f'{s.config.target_energy:g}' for s in settings}))}); a chain that never converges "
              f"is censored at epochs + 1, so medians and the Mann–Whitney U test rank it after every converged "
              f"chain (as a tie among the censored). Intervals: percentile bootstrap of the median (2000 resamples). "
              f"Effect size: the probability that a chain of the first setting converges first (ties ½), "
              f"and the rank-biserial r = 2·P − 1. Acceptance is of worse proposals (ΔE > 0), pooled over seeds."
              + (f" p-values are per comparison, not corrected for the {len(settings) - 1} comparisons with the "
                 f"baseline (Bonferroni: 0.05/{len(settings) - 1} = {0.05 / (len(settings) - 1):.2g})."
                 if base is not None and len(settings) > 2 else ""), ""]
    return lines


def _comparisons(sweep: Sweep, settings: list[Setting], base: Setting | None) -> list[str]:
    """The claim's verdict for each setting, then each setting against the baseline (where the sweep has them)."""
    lines = []
    if sweep.claim:
        lines += ["## The claim", "", f"> {sweep.claim.strip()}", ""]
        for s in (x for x in settings if x is not base):
            lines.append(f"- {claim_verdict(s, base)}")
        lines.append("")
    if base is not None:
        others = [s for s in settings if s is not base]
        lines += [f"## Against the baseline, {base.label}", ""]
        for s in others:
            lines.append(f"- {convergence_sentence(s, base)}")
            for tau in sweep.thresholds:
                lines.append(f"- {convergence_sentence(s, base, tau)}")
            lines.append(f"- {energy_sentence(s, base)}")
        lines.append("")
    return lines


def _fastest_and_acceptance(settings: list[Setting], rows: list[dict], base: Setting | None) -> list[str]:
    """The fastest setting against the runner-up; acceptance of the paper's schedule, the fastest and the baseline."""
    order = fastest(settings)
    lines = ["## Fastest to converge", ""]
    top = order[0]
    sentence = f"- Fastest: **{top.label}**, {_conv_text(top, top.epochs_to_converge)}"
    if len(order) > 1:
        t = mann_whitney(top.epochs_to_converge, order[1].epochs_to_converge)
        sentence += (f"; runner-up **{order[1].label}**, {_conv_text(order[1], order[1].epochs_to_converge)}; "
                     f"between the two, Mann–Whitney p = {_p_text(t.p)} (rank-biserial r = {t.rank_biserial:+.2f})")
    lines += [sentence + ".", ""]
    lines += ["## Acceptance of worse moves", ""]
    picked = [*(x.index for x in settings if is_paper_schedule(x.config)), top.index,
              *([base.index] if base is not None else [])]
    for s in (settings[i] for i in dict.fromkeys(picked)):
        note = " (the paper's schedule)" if is_paper_schedule(s.config) else ""
        lines.append(f"- {acceptance_sentence(s, rows[s.index])[:-1]}{note}.")
    return lines


def _table(sweep: Sweep, settings: list[Setting], rows: list[dict]) -> list[str]:
    """The table of all settings and the fields common to them."""
    lines = ["", "## All settings", "",
             "| setting | converged | epochs to converge, median [95 % CI] | best energy, median (IQR) | stable postures "
             "| feasible postures | worse accepted, start → end |", "|---|---|---|---|---|---|---|"]
    for s in settings:
        r = rows[s.index]
        e = s.config.epochs
        lines.append(f"| {s.label} | {r['converged_share']:.0%} | {_epochs_text(r['converge_epoch_median'], e)} "
                     f"[{_epochs_text(r['converge_epoch_ci_low'], e)}, {_epochs_text(r['converge_epoch_ci_high'], e)}] "
                     f"| {r['best_energy_median']:.4f} ({r['best_energy_iqr']:.4f}) | {r['stable_share']:.0%} "
                     f"| {r['feasible_share']:.0%} | {r['worse_acceptance_start']:.1%} → {r['worse_acceptance_end']:.1%} |")
    lines += ["", f"Common to all settings: {common_fields(sweep)}. Each row can be rerun alone with "
              "`python -m mjx_biped.anneal --paper --seed <run_seed>` and its fields (run_seed is in summary.csv).", ""]
    return lines


def report_md(sweep: Sweep, settings: list[Setting], rows: list[dict]) -> str:
    """``REPORT.md``: each comparison in one sentence with its numbers, then the table of all settings."""
    base = settings[sweep.baseline] if sweep.baseline is not None else None
    return "\n".join([*_preamble(sweep, settings, base), *_comparisons(sweep, settings, base),
                      *_fastest_and_acceptance(settings, rows, base), *_table(sweep, settings, rows)])


def common_fields(sweep: Sweep) -> str:
    """The fields every setting shares (``f=v, ...``), those that change no trajectory left out."""
    varied = set(varied_fields(sweep))
    c = sweep.configs[0]
    return ", ".join(f"{f}={show(getattr(c, f))}" for f in sweep.kind.fields
                     if f not in varied and f not in sweep.kind.not_identity)


# ---------------------------------------------------------------- outputs


def _heatmap_panels(sweep: Sweep, settings: list[Setting]):
    """Pooled median epochs to converge and median best energy over the grid settings of each (x, y) cell."""
    (kx, xs), (ky, ys) = (next(g for g in sweep.grid if g[0] == k) for k in sweep.heatmap)
    conv = np.full((len(ys), len(xs)), np.nan)
    energy = np.full_like(conv, np.nan)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            cell = [s for s in settings[:sweep.n_grid] if getattr(s.config, kx) == x and getattr(s.config, ky) == y]
            conv[i, j] = np.median(np.concatenate([s.epochs_to_converge for s in cell]))
            energy[i, j] = np.median(np.concatenate([s.data["final_energy"] for s in cell]))
    epochs = max(s.config.epochs for s in settings)
    return [("epochs to converge (median over seeds and other keys)", conv, lambda v: _epochs_text(v, epochs)),
            ("best energy (median)", energy, lambda v: f"{v:.3g}")], (kx, list(xs)), (ky, list(ys))


def write_outputs(sweep: Sweep, groups, results: dict[str, dict]) -> list[str]:
    """Writes ``curves.npz``, ``summary.csv``, the figures and ``REPORT.md`` (each atomically); returns their names."""
    from mjx_biped.viz import plots

    out = sweep.out
    settings = gather(sweep, groups, results)
    rows = [summary_row(s) for s in settings]
    curves = {f"s{s.index}_{k}": s.data[k] for s in settings
              for k in ("best_energy", "energy", "worse", "worse_accepted", "temperature")}
    curves["labels"] = np.array(sweep.labels)
    atomic_write(out / "curves.npz", lambda tmp: np.savez_compressed(tmp, **curves))
    write_text(out / "summary.csv", summary_csv(sweep, settings, rows))
    picked = [*([sweep.baseline] if sweep.baseline is not None else []), *(s.index for s in fastest(settings)[:5])]
    shown = settings if len(settings) <= 6 else [settings[i] for i in dict.fromkeys(picked)]
    atomic_write(out / "energy_by_epoch.png", lambda p: plots.energy_by_epoch(
        {s.label: (s.data["best_energy"], s.data["energy"]) for s in shown}, p,
        title=f"sweep {sweep.name}: energy by epoch" + ("" if len(shown) == len(settings) else " (baseline and 5 fastest)")))
    atomic_write(out / "epochs_to_converge.png", lambda p: plots.converge_epochs(
        [s.label for s in settings], np.array([r["converge_epoch_median"] for r in rows]),
        np.array([r["converge_epoch_ci_low"] for r in rows]), np.array([r["converge_epoch_ci_high"] for r in rows]),
        np.array([r["converged_share"] for r in rows]), np.array([s.config.epochs + 1 for s in settings]), p,
        title=f"sweep {sweep.name}: epochs until the best energy is ≤ "
              f"{'/'.join(sorted({f'{s.config.target_energy:g}' for s in settings}))}"))
    outputs = list(OUTPUTS)
    if sweep.heatmap is not None:
        panels, x, y = _heatmap_panels(sweep, settings)
        atomic_write(out / "heatmap.png", lambda p: plots.heatmaps(panels, x, y, p, title=f"sweep {sweep.name}"))
        outputs.append("heatmap.png")
    write_text(out / "REPORT.md", report_md(sweep, settings, rows))
    return outputs
