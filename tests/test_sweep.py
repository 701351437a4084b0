"""Sweeps: sweep files, grouping by static shape, packing-independent results, resume, statistics, CLI errors."""

import pathlib
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from mjx_biped import sweep
from mjx_biped.cli import sweep as sweep_cli
from mjx_biped.sweep import cache
from mjx_biped.sweep.cache import load_group
from mjx_biped.sweep.report import OUTPUTS, gather, is_paper_schedule
from mjx_biped.sweep.stats import censored_epochs, first_epoch_at_most, mann_whitney, median_interval

# 7 settings of one static shape (4 chains, K = 10, 10 epochs), 2 per group: 4 groups,
# the last padded, all one compiled program.
TINY = """
out = "{out}"
epochs = 10
chains = 4
k = 10
chunk_epochs = 5
group_chains = 8
baseline = "greedy"
heatmap = ["t0", "delta_epoch"]
thresholds = [0.2]

[grid]
t0 = {t0}
delta_epoch = {delta_epoch}

[[setting]]
label = "greedy"
greedy = true
"""


def tiny_file(tmp_path, name="tiny", t0="[0.001, 1.0, 1000.0]", delta_epoch="[0, 5]"):
    path = tmp_path / f"{name}.toml"
    path.write_text(TINY.format(out=tmp_path / name, t0=t0, delta_epoch=delta_epoch))
    return path


def curves(out):
    with np.load(out / "curves.npz") as f:
        labels = list(f["labels"])
        return {label: {k: f[f"s{i}_{k}"] for k in ("best_energy", "energy", "worse", "worse_accepted", "temperature")}
                for i, label in enumerate(labels)}


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """The tiny sweep run uninterrupted through the CLI."""
    path = tiny_file(tmp_path_factory.mktemp("full"))
    assert sweep_cli.main([str(path), "--no-progress"]) == 0
    return sweep.load(path)


def test_outputs(full):
    out = full.out
    for name in (*OUTPUTS, "heatmap.png", "done.json", "sweep.toml"):
        assert (out / name).is_file(), name
    for name in ("energy_by_epoch.png", "epochs_to_converge.png", "heatmap.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (out / "summary.csv").read_text().splitlines()
    assert rows[0].split(",")[:5] == ["setting", "label", "t0", "delta_epoch", "greedy"]
    assert len(rows) == 1 + 7 and rows[-1].split(",")[1] == "greedy"
    report = (out / "REPORT.md").read_text()
    assert report.count("Mann–Whitney") >= 6 * 3 and "censored at epochs + 1" in report
    assert all(label in report for label in full.labels)
    c = curves(out)
    assert list(c) == list(full.labels)
    assert c["greedy"]["best_energy"].shape == (10, 4) and not c["greedy"]["worse_accepted"].any()
    np.testing.assert_allclose(c["t0=1000 delta_epoch=0"]["temperature"], [1000] * 5 + [850] * 5, rtol=1e-6)
    np.testing.assert_allclose(c["t0=1000 delta_epoch=5"]["temperature"], [1000] * 10)  # reheated at epoch 5


def test_convergence_epochs_from_the_curves_match_the_engine(full):
    """The engine's converged_epoch is the first epoch whose best energy is <= target_energy."""
    groups = sweep.plan(full)
    results = {g.id: load_group(full, g) for g in groups}
    for s in gather(full, groups, results):
        from_curves = first_epoch_at_most(s.data["best_energy"], s.config.target_energy)
        np.testing.assert_array_equal(from_curves, s.data["converged_epoch"])
        loose = first_epoch_at_most(s.data["best_energy"], 1.0)  # every chain starts below 1
        np.testing.assert_array_equal(loose, np.ones(4))


def test_stopped_after_the_first_group_and_resumed_gives_the_same_table(full, tmp_path):
    sw = sweep.load(tiny_file(tmp_path))
    first = sweep.run(sw, progress=False, max_groups=1)
    assert (first.computed, first.complete, first.groups) == (1, False, 4)
    assert not (sw.out / "summary.csv").exists() and len(list((sw.out / "groups").iterdir())) == 1
    done_group = next((sw.out / "groups").iterdir())
    before = done_group.read_bytes()
    second = sweep.run(sw, progress=False)
    assert (second.computed, second.complete) == (3, True)
    assert done_group.read_bytes() == before  # not recomputed
    for name in ("summary.csv", "REPORT.md"):
        assert (sw.out / name).read_text() == (full.out / name).read_text(), name
    stamps = {p.name: p.stat().st_mtime_ns for p in sw.out.iterdir()}
    third = sweep.run(sw, progress=False)
    assert (third.computed, third.up_to_date) == (0, True)
    assert {p.name: p.stat().st_mtime_ns for p in sw.out.iterdir()} == stamps


def test_done_json_covers_every_module_of_the_package_and_the_plots(full, monkeypatch, tmp_path):
    """An edit of any sweep module or of viz/plots.py makes the outputs stale."""
    files = cache._code_files()
    package = {p.name for p in pathlib.Path(cache.__file__).parent.glob("*.py")}
    assert {p.name for p in files} == package | {"plots.py"}
    assert package >= {"__init__.py", "spec.py", "grouping.py", "cache.py", "execute.py", "stats.py", "report.py"}
    groups = sweep.plan(full)
    assert cache.is_current(full, groups)
    edited = tmp_path / "plots.py"
    edited.write_bytes(files[-1].read_bytes() + b"\n")
    monkeypatch.setattr(cache, "_code_files", lambda: [*files[:-1], edited])
    assert not cache.is_current(full, groups)


def test_a_setting_does_not_depend_on_its_group(full, tmp_path):
    """Reordered grids pack the settings into other groups and slots: every setting's chains are unchanged."""
    sw = sweep.load(tiny_file(tmp_path, t0="[1000.0, 1.0, 0.001]", delta_epoch="[5, 0]"))
    assert [g.members for g in sweep.plan(sw)] == [g.members for g in sweep.plan(full)]
    assert sw.labels != full.labels and set(sw.labels) == set(full.labels)
    sweep.run(sw, progress=False)
    mine, theirs = curves(sw.out), curves(full.out)
    for label in full.labels:
        for k, v in theirs[label].items():
            np.testing.assert_array_equal(mine[label][k], v, err_msg=f"{label} {k}")


def plan_of(**grid):
    data = {"chains": 4, "epochs": 10, "group_chains": 8, "grid": grid}
    sw = sweep.parse(data)
    return sw, sweep.plan(sw)


def test_settings_are_grouped_by_static_shape():
    sw, groups = plan_of(k=[10, 20], alpha=[0.5, 0.75, 1.0], limits_v=[[-0.5, 0.5], [-0.1, 0.1]])
    assert len(sw.configs) == 12
    for g in groups:
        assert len({(sw.configs[i].k, sw.configs[i].chains) for i in g.members}) == 1
        assert g.slots == 2 and 1 <= len(g.members) <= 2
    assert sorted(i for g in groups for i in g.members) == list(range(12))
    assert len({g.static for g in groups}) == 2  # two compiled programs: K = 10 and K = 20
    assert len(groups) == 6
    _, groups = plan_of(block=[False, True], hidden=[[20], [10, 10]], t0=[1.0, 2.0, 3.0])
    assert len({g.static for g in groups}) == 4 and len(groups) == 8
    assert [len(g.members) for g in groups] == [2, 1] * 4  # the last of each shape padded to 2 slots


def test_run_seed_depends_on_the_setting_not_its_position():
    a, _ = plan_of(t0=[1.0, 2.0], alpha=[0.5, 0.6])
    b, _ = plan_of(alpha=[0.6, 0.5], t0=[2.0, 1.0])
    seeds_a = {frozenset((k, getattr(c, k)) for k in ("t0", "alpha")): sweep.run_seed(c) for c in a.configs}
    seeds_b = {frozenset((k, getattr(c, k)) for k in ("t0", "alpha")): sweep.run_seed(c) for c in b.configs}
    assert seeds_a == seeds_b and len(set(seeds_a.values())) == 4
    c = a.configs[0]
    import dataclasses
    assert sweep.run_seed(dataclasses.replace(c, chains=64, epochs=5)) == sweep.run_seed(c)
    assert sweep.run_seed(dataclasses.replace(c, seed=1)) != sweep.run_seed(c)


@pytest.mark.parametrize("text,needle", [
    ("foo = 1\n[grid]\nt0 = [1.0]", "foo: unknown key"),
    ("[grid]\ntzero = [1.0]", "grid.tzero: unknown key"),
    ('[grid]\nt0 = ["hot"]', "grid.t0: expected a number"),
    ("epochs = 1.5\n[grid]\nt0 = [1.0]", "epochs: expected an integer"),
    ("greedy = 1\n[grid]\nt0 = [1.0]", "greedy: expected true or false"),
    ("[grid]\nlimits_v = [[0.1]]", "grid.limits_v: expected a list of 2 numbers"),
    ("[grid]\nt0 = []", "grid.t0: empty"),
    ("[grid]", "grid: empty"),
    ("epochs = 10", "grid: missing"),
    ("[grid]\nt0 = 1.0", "grid.t0: expected a list"),
    ("[grid]\nt0 = [1.0, 1.0]", "grid.t0: repeated"),
    ("[grid]\ndelta_t = [0.9, 1.5]", "grid.delta_t = 1.5"),
    ("chains = 0\n[grid]\nt0 = [1.0]", "--chains"),
    ('baseline = "nope"\n[grid]\nt0 = [1.0]', "baseline: no setting"),
    ('heatmap = ["t0", "k"]\n[grid]\nt0 = [1.0]', "heatmap"),
    ('task = "hybrid"\n[grid]\nt0 = [1.0]', "task: unknown task"),
    ("[[setting]]\ntee = 1.0", "setting[1].tee: unknown key"),
    ('[[setting]]\nlabel = "a"\n[[setting]]\nlabel = "a"\nt0 = 2.0', "'a' is used twice"),
    ("[[setting]]\n[[setting]]", "the same configuration"),
    ("grid = 3", "grid: expected a table"),
    ("[grid\nt0 = [1.0]", "not valid TOML"),
])
def test_bad_sweep_files_exit_2_with_one_line_naming_the_key(capsys, tmp_path, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(f'out = "{tmp_path / "out"}"\n{text}\n')
    assert sweep_cli.main([str(path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and err.startswith(sweep_cli.PROG), err
    assert not (tmp_path / "out").exists()


def test_missing_file_and_foreign_directory(capsys, tmp_path):
    assert sweep_cli.main([str(tmp_path / "none.toml")]) == 2
    assert "cannot read" in capsys.readouterr().err
    (tmp_path / "tiny").mkdir()
    (tmp_path / "tiny" / "notes.txt").write_text("precious")
    assert sweep_cli.main([str(tiny_file(tmp_path)), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "not a sweep directory" in err and len(err.splitlines()) == 1
    assert [p.name for p in (tmp_path / "tiny").iterdir()] == ["notes.txt"]


def test_cli_process_exit_code_help_and_plan(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid]\nt0 = []\n")
    p = subprocess.run([sys.executable, "-m", "mjx_biped.sweep", str(bad)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "grid.t0" in p.stderr
    p = subprocess.run([sys.executable, "-m", "mjx_biped.sweep", "--help"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "TOML" in p.stdout and "--max-groups" in p.stdout
    p = subprocess.run([sys.executable, "-m", "mjx_biped.sweep", str(tiny_file(tmp_path)), "--plan"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "7 settings, 4 groups" in p.stdout and not (tmp_path / "tiny").exists()


def test_shipped_sweep_files_parse():
    paper, schedules = sweep.load("sweeps/paper.toml"), sweep.load("sweeps/schedules.toml")
    assert min(c.chains for c in paper.configs) >= 64 and min(c.chains for c in schedules.configs) >= 16
    assert is_paper_schedule(paper.configs[0]) and paper.configs[paper.baseline].greedy
    t0s = {c.t0 for c in schedules.configs if not c.greedy}
    assert max(t0s) == 1000 and min(t0s) < 1e-3 and any(c.greedy for c in schedules.configs)
    assert {c.delta_epoch for c in schedules.configs} >= {0, 100}
    assert len({c.delta_t for c in schedules.configs}) >= 2 and len({c.temp_var for c in schedules.configs}) >= 2
    assert len({g.static for g in sweep.plan(schedules)}) == 1


def test_mann_whitney_and_effect_sizes():
    t = mann_whitney([1, 2, 3, 4], [5, 6, 7, 8])
    assert (t.u, t.less, t.rank_biserial) == (0.0, 1.0, 1.0)
    assert t.p == pytest.approx(stats.mannwhitneyu([1, 2, 3, 4], [5, 6, 7, 8]).pvalue)
    t = mann_whitney([3, 11, 11], [1, 11, 11])  # ties count 1/2
    assert t.less == pytest.approx((2 + 0.5 * 4) / 9)  # a < b in 2 of the 9 pairs, 4 ties
    assert t.rank_biserial == pytest.approx(2 * t.less - 1)
    t = mann_whitney([11, 11], [11, 11])
    assert np.isnan(t.p) and t.less == 0.5


def test_censoring_and_the_bootstrap_interval():
    np.testing.assert_array_equal(censored_epochs(np.array([3, -1, 0]), 10), [3, 11, 0])
    x = np.arange(1, 42, dtype=float)
    lo, hi = median_interval(x)
    assert lo < np.median(x) < hi and (lo, hi) == median_interval(x)
    assert median_interval(np.full(9, 11.0)) == (11.0, 11.0)
