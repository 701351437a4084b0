"""Figures (PNG, headless): offline energy curves; online COM, staircase and ramp plots; sweep comparisons."""

from __future__ import annotations

import csv
import pathlib
import warnings
from typing import Callable

import numpy as np

from mjx_biped.engine import sa
from mjx_biped.robot import kinematics, model


def _pyplot():
    """matplotlib's pyplot on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def median_band(ax, x: np.ndarray, y: np.ndarray, label: str, **line) -> None:
    """The median of ``y [len(x), chains]`` over chains as a line, its interquartile range as a band."""
    q25, q50, q75 = np.percentile(y, [25, 50, 75], axis=1)
    (drawn,) = ax.plot(x, q50, label=label, **line)
    ax.fill_between(x, q25, q75, alpha=0.25, color=drawn.get_color(), lw=0)


def read_metrics(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """``metrics.csv`` as arrays ``[epochs, chains]`` per column (and ``epoch`` as ``[epochs]``)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, data = rows[0], np.array(rows[1:], dtype=float).reshape(-1, len(rows[0]))
    chains = int(data[:, header.index("chain")].max()) + 1 if len(data) else 0
    cols = {name: data[:, i].reshape(-1, chains) for i, name in enumerate(header)} if chains else {}
    if cols:
        cols["epoch"] = cols["epoch"][:, 0]
    return cols


def training_curves(metrics_csv: str | pathlib.Path, out_png: str | pathlib.Path, title: str = "") -> None:
    """Best energy (median, interquartile band, best chain), current energy, T and worse-move acceptance by epoch."""
    plt = _pyplot()
    m = read_metrics(metrics_csv)
    if not m:
        return
    epoch, best = m["epoch"], m["best_energy"]
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an epoch with no worse proposal: NaN
        worse_rate = np.nanmean(sa.acceptance_rate(m["worse_accepted"], m["worse"]), axis=1)
    fig, ax = plt.subplots(3, 1, figsize=(7, 7.5), sharex=True, constrained_layout=True)
    median_band(ax[0], epoch, best, "median chain, interquartile band")
    ax[0].plot(epoch, best.min(axis=1), label="best chain", lw=1)
    ax[0].plot(epoch, np.median(m["energy"], axis=1), "--", lw=1, label="current energy, median chain")
    ax[0].set_ylabel("energy (Eq. 3)")
    ax[0].legend(loc="best", fontsize="small")
    ax[1].plot(epoch, m["temperature"][:, 0])
    ax[1].set_ylabel("temperature T")
    if np.all(m["temperature"][:, 0] > 0):
        ax[1].set_yscale("log")
    ax[2].plot(epoch, worse_rate)
    ax[2].set_ylim(-0.02, 1.02)
    ax[2].set_ylabel("worse moves accepted")
    ax[2].set_xlabel("epoch")
    fig.suptitle(title or f"{best.shape[1]} chains")
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def _by_group(names: list[str]) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        groups.setdefault(n, []).append(i)
    return groups


def online_figures(records: dict[str, np.ndarray], names: list[str], out_dir: str | pathlib.Path,
                   delta_c: float, dt: float = 0.004) -> None:
    """The paper's online figures from a run's trajectory samples (``[T, R, ...]``).

    ``com.png``: the ground COM in the left sole frame with the support square
    (Figs. 7, 10, 13, 15), one panel per perturbation group; ``staircase.png``:
    the moving joint's network output against its staircase target (Fig. 8);
    ``ramp.png``: that output against the joint's set-point and position,
    whose lag is the Δc ramp (Fig. 11).  The first robot of each group is drawn
    in the last two.
    """
    from mjx_biped.tasks.online.task import NET_JOINTS

    plt = _pyplot()
    out_dir = pathlib.Path(out_dir)
    groups = _by_group(names)
    t = records["cycle"] * dt  # [T, R]
    target = records["target"]  # [T, R, 8]
    j = int(np.argmax(np.ptp(target[:, 0], axis=0)))  # the net joint the motion moves
    joint = model.JOINT_NAMES.index(NET_JOINTS[j])
    square = np.vstack([kinematics.support_polygon(), kinematics.support_polygon()[:1]])

    # Fixed margins: a layout engine (constrained_layout) measures every text twice, ~half of the figures' time.
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 4.2), squeeze=False,
                             gridspec_kw=dict(left=0.35 / len(groups), right=0.98, bottom=0.12, top=0.86, wspace=0.25))
    for ax, (name, idx) in zip(axes[0], groups.items()):
        ax.plot(square[:, 1], square[:, 0], "k--", lw=1, label="support limit ±0.085 m")
        for i in idx:
            ax.plot(records["com"][:, i, 1], records["com"][:, i, 0], lw=0.8, alpha=0.8)
        ax.set_title(name)
        ax.set_xlabel("COM y (m), left sole frame")
        ax.set_aspect("equal", adjustable="datalim")
    axes[0, 0].set_ylabel("COM x (m)")
    axes[0, 0].legend(loc="lower left", fontsize="small")
    fig.suptitle("COM in the ground plane (each line a robot)")
    fig.savefig(out_dir / "com.png", dpi=110)
    plt.close(fig)

    for fname, title, series in (
            ("staircase.png", "network output and its staircase target",
             lambda i: [("target", target[:, i, j], "k-"), ("network output (accepted)", records["output"][:, i, j], "C0-")]),
            ("ramp.png", f"output, set-point (ramp of Δc = {delta_c:g} rad/cycle) and joint",
             lambda i: [("network output (accepted)", records["output"][:, i, j], "C0-"),
                        ("set-point", records["command"][:, i, joint], "C1--"),
                        ("joint position", records["joints"][:, i, joint], "C2-")])):
        fig, axes = plt.subplots(len(groups), 1, figsize=(7, 2.6 * len(groups)), squeeze=False, sharex=True,
                                 gridspec_kw=dict(left=0.1, right=0.98, bottom=0.25 / len(groups),
                                                  top=1 - 0.3 / len(groups), hspace=0.3))
        for ax, (name, idx) in zip(axes[:, 0], groups.items()):
            for label, y, style in series(idx[0]):
                ax.plot(t[:, idx[0]], y, style, lw=1.2, label=label)
            ax.set_title(f"{name}: {NET_JOINTS[j]}, robot {idx[0]}", fontsize="medium")
            ax.set_ylabel("rad")
        axes[0, 0].legend(loc="best", fontsize="small")
        axes[-1, 0].set_xlabel("simulated time (s)")
        fig.suptitle(title)
        fig.savefig(out_dir / fname, dpi=110)
        plt.close(fig)


def energy_by_epoch(curves: dict[str, tuple[np.ndarray, np.ndarray]], out_png: str | pathlib.Path,
                    title: str = "") -> None:
    """The paper's Figure 1 over many seeds: energy by epoch per setting, median ± interquartile band.

    Args:
      curves: label → (best-so-far energy ``[E, C]``, current energy ``[E, C]``).
      out_png: where to write.
      title: the figure title.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True, constrained_layout=True)
    for label, (best, current) in curves.items():
        epoch = np.arange(1, best.shape[0] + 1)
        median_band(ax[0], epoch, best, label)
        median_band(ax[1], epoch, current, label, lw=1)
    for a, what in zip(ax, ("best energy so far", "current energy")):
        a.set_xlabel("epoch")
        a.set_title(what + " (median, interquartile band over seeds)", fontsize="medium")
        a.set_yscale("log")
    ax[0].set_ylabel("energy (Eq. 3)")
    ax[0].legend(loc="best", fontsize="small")
    fig.suptitle(title)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def converge_epochs(labels: list[str], median: np.ndarray, low: np.ndarray, high: np.ndarray,
                    share: np.ndarray, censor: np.ndarray, out_png: str | pathlib.Path, title: str = "") -> None:
    """Median epochs to converge per setting with its bootstrap 95 % interval (chains that never
    converged count as ``censor``, i.e. epochs + 1), annotated with the share of seeds that converged."""
    plt = _pyplot()
    n = len(labels)
    fig, ax = plt.subplots(figsize=(8, 1.2 + 0.32 * n), constrained_layout=True)
    y = np.arange(n)[::-1]
    ax.errorbar(median, y, xerr=[median - low, high - median], fmt="o", capsize=3)
    for yi, m, s in zip(y, median, share):
        ax.annotate(f"{s:.0%} converged", (m, yi), xytext=(6, 4), textcoords="offset points", fontsize="x-small")
    ax.axvline(float(np.max(censor)), color="grey", ls=":", label="never converged (censored at epochs + 1)")
    ax.set_yticks(y, labels, fontsize="small")
    ax.set_xlabel("epochs to converge (median, bootstrap 95 % interval)")
    ax.legend(loc="lower right", fontsize="x-small")
    ax.set_title(title, fontsize="medium")
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def heatmaps(panels: list[tuple[str, np.ndarray, Callable[[float], str]]], x: tuple[str, list], y: tuple[str, list],
             out_png: str | pathlib.Path, title: str = "") -> None:
    """One heat map per panel over two hyperparameters, each cell annotated with its value.

    Args:
      panels: (what the cells hold, values ``[len(y values), len(x values)]`` (NaN: no setting),
        how to print a cell's value).
      x, y: (hyperparameter name, its values) of the columns and rows.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 1.6 + 0.5 * len(y[1])),
                             constrained_layout=True, squeeze=False)
    for ax, (what, values, text) in zip(axes[0], panels):
        image = ax.imshow(values, aspect="auto", cmap="viridis_r")
        for (i, j), v in np.ndenumerate(values):
            if np.isfinite(v):
                dark = image.norm(v) > 0.5  # viridis_r: high values are dark
                ax.text(j, i, text(v), ha="center", va="center", fontsize="x-small", color="w" if dark else "k")
        ax.set_xticks(range(len(x[1])), [f"{v:g}" if isinstance(v, float) else str(v) for v in x[1]])
        ax.set_yticks(range(len(y[1])), [f"{v:g}" if isinstance(v, float) else str(v) for v in y[1]])
        ax.set_xlabel(x[0])
        ax.set_ylabel(y[0])
        ax.set_title(what, fontsize="medium")
        fig.colorbar(image, ax=ax)
    fig.suptitle(title)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def envelope(panels: list[tuple[str, np.ndarray]], tilts: list[float], masses: list[float],
             out_png: str | pathlib.Path, level: float = 0.9, title: str = "") -> None:
    """The robustness envelope: completed share over floor tilt × added mass, one heat map per panel.

    Args:
      panels: (what the panel is: a motion and its other settings, completed
        shares ``[len(masses), len(tilts)]``, NaN where no setting ran).
      tilts, masses: the columns' tilts (degrees) and the rows' added masses (kg).
      level: the share whose contour is drawn (the envelope's edge).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(1.4 + 0.55 * max(len(tilts), 4) * len(panels), 1.8 + 0.45 *
                                                      max(len(masses), 4)), squeeze=False, constrained_layout=True)
    for ax, (what, share) in zip(axes[0], panels):
        image = ax.imshow(share, origin="lower", aspect="auto", cmap="RdYlGn", vmin=0.0, vmax=1.0)
        for (i, j), v in np.ndenumerate(share):
            if np.isfinite(v):
                ax.text(j, i, f"{100 * v:.0f}", ha="center", va="center", fontsize="x-small")
        if min(share.shape) > 1 and np.isfinite(share).sum() > 3:
            with warnings.catch_warnings():  # a grid that never crosses the level draws no contour
                warnings.simplefilter("ignore")
                ax.contour(np.ma.masked_invalid(share), levels=[level], colors="k", linewidths=2)
        ax.set_xticks(range(len(tilts)), [f"{v:g}" for v in tilts])
        ax.set_yticks(range(len(masses)), [f"{v:g}" for v in masses])
        ax.set_xlabel("floor tilt (deg)")
        ax.set_ylabel("added mass on the right forearm (kg)")
        ax.set_title(what, fontsize="medium")
    fig.colorbar(image, ax=axes[0, -1], label=f"completed share (black contour: {100 * level:.0f} %)")
    fig.suptitle(title)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def com_bands(cells: list[tuple[str, np.ndarray, np.ndarray]], out_png: str | pathlib.Path, dt: float = 0.004,
              title: str = "") -> None:
    """The paper's COM figures (7, 10, 13, 15) over many robots: per cell, the COM's x and y in the left sole
    frame against time, the median over the robots still running and their 10-90 % band, with the ±0.085 m limit.

    Args:
      cells: (label, sample cycles ``[T]``, COM ``[robots, T, 2]``; NaN after a robot's verdict).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(len(cells), 2, figsize=(10, 0.6 + 2.0 * len(cells)), squeeze=False, sharex=True,
                             constrained_layout=True)
    for row, (label, cycles, com) in zip(axes, cells):
        t = cycles * dt
        for ax, k, name in zip(row, (1, 0), ("COM y (m), frontal", "COM x (m), sagittal")):
            with warnings.catch_warnings():  # samples where every robot has stopped are NaN
                warnings.simplefilter("ignore")
                q10, q50, q90 = np.nanpercentile(com[:, :, k], [10, 50, 90], axis=0)
            ax.plot(t, q50, "C0-", lw=1.2, label="median")
            ax.fill_between(t, q10, q90, color="C0", alpha=0.25, lw=0, label="10-90 %")
            for limit in (-model.SUPPORT_HALF_SIZE, model.SUPPORT_HALF_SIZE):
                ax.axhline(limit, color="k", ls="--", lw=0.8)
            ax.set_ylabel(name, fontsize="small")
            ax.set_title(f"{label} ({len(com)} robots)", fontsize="small")
    axes[0, 0].legend(loc="best", fontsize="x-small")
    for ax in axes[-1]:
        ax.set_xlabel("simulated time (s)")
    fig.suptitle(title)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
