"""Online sweeps: the kind from the keys, traced fields in one program, a cell = an online run alone, resume, bad input."""

import csv
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_biped import sweep
from mjx_biped.cli import sweep as sweep_cli
from mjx_biped.sweep import grouping, online_report
from mjx_biped.sweep import online as sweep_online
from mjx_biped.sweep.cache import load_group
from mjx_biped.sweep.report import Setting, gather
from mjx_biped.sweep.stats import wilson
from mjx_biped.tasks.online import physics, training
from mjx_biped.tasks.online.config import OnlineConfig

# Two cells of 2 robots, 200 cycles (native physics): with group_chains = 2 one cell per group, with 4 one group.
TINY = """
task = "online"
out = "{out}"
physics = "native"
chains = 2
max_cycles = 200
chunk_cycles = 100
record_every = 25
group_chains = {group_chains}
watchdog_minutes = 10.0

[grid]
tilt_deg = [0.0, 2.0]
added_mass = [{mass}]
"""
PER_ROBOT = ("status", "finished", "sa_epochs", "worst_excursion", "targets", "longest_wait", "com")


def tiny_file(tmp_path, name, group_chains=2, mass="0.0", extra=""):
    path = tmp_path / f"{name}.toml"
    path.write_text(extra + TINY.format(out=tmp_path / name, group_chains=group_chains, mass=mass))
    return path


def cells(sw):
    groups = sweep.plan(sw)
    return gather(sw, groups, {g.id: load_group(sw, g) for g in groups})


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """The tiny sweep stopped after its first group, then resumed, through the CLI."""
    path = tiny_file(tmp_path_factory.mktemp("resumed"), "tiny")
    assert sweep_cli.main([str(path), "--no-progress", "--max-groups", "1"]) == 0
    sw = sweep.load(path)
    assert len(list((sw.out / "groups").iterdir())) == 1 and not (sw.out / "summary.csv").exists()
    first = next((sw.out / "groups").iterdir()).read_bytes()
    assert sweep_cli.main([str(path), "--no-progress"]) == 0
    assert next(p for p in (sw.out / "groups").iterdir() if p.read_bytes() == first)  # kept, not recomputed
    return sw


def test_online_kind_traced_fields_share_one_program():
    data = {"physics": "native", "chains": 2, "group_chains": 64,
            "grid": {"tilt_deg": [0.0, 0.5], "added_mass": [0.0, 1.0], "delta_c": [7e-5, 1.4e-4], "t0": [1e-3, 1e-2],
                     "ankle_gain": [0.0, 0.1], "max_epochs": [2, 4]}}
    sw = sweep.parse(data)
    assert sw.task == "online" and all(isinstance(c, OnlineConfig) for c in sw.configs) and len(sw.configs) == 64
    groups = sweep.plan(sw)
    assert len(groups) == 2 and len({g.static for g in groups}) == 1  # 32 cells × 2 robots per group
    motions = sweep.plan(sweep.parse({**data, "grid": {"motion": ["frontal", "sagittal"], "tilt_deg": [0.0, 1.0]}}))
    assert len({g.static for g in motions}) == 2  # the motion is a shape: one program each
    offline = sweep.parse({"chains": 4, "epochs": 10, "grid": {"t0": [1.0, 2.0]}})
    assert offline.task == "offline" and len(sweep.plan(offline)) == 1


def test_auto_physics_is_resolved_before_a_group_is_named():
    """A group's run configurations (and so its id and file) name the backend ``auto`` runs on here, so a file
    computed natively is not read back for an MJX run on an accelerator."""
    sw = sweep.parse({"physics": "auto", "chains": 2, "grid": {"tilt_deg": [0.0, 0.5]}})
    (group,) = sweep.plan(sw)
    assert [c.physics for c in grouping.run_configs(sw, group.members)] == [physics.resolve("auto")] * 2


@pytest.mark.timeout(400)
def test_outputs_and_resume(resumed):
    out = resumed.out
    for name in (*online_report.OUTPUTS, "envelope.png", "done.json", "sweep.toml"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [r["label"] for r in rows] == list(resumed.labels) and all(r["robots"] == "2" for r in rows)
    for r, c in zip(rows, cells(resumed)):
        shares = [float(r[f"{v}_share"]) for v in ("completed", "fell", "diverged", "stalled", "timeout")]
        assert math.isclose(sum(shares), 1.0)
        k = int(np.sum(c.data["status"] == 1))
        assert (float(r["completed_ci_low"]), float(r["completed_ci_high"])) == pytest.approx(wilson(k, 2))
        assert float(r["sa_epochs_median"]) == np.median(c.data["sa_epochs"]) > 0
        assert r["targets"] == "51" and 0 <= float(r["targets_learned_median"]) <= 51
        assert c.data["com"].shape == (2, 8, 2) and list(c.data["record_cycle"]) == list(range(25, 201, 25))
    report = (out / "REPORT.md").read_text()
    assert "## The paper's claims" in report and "## The envelope" in report and "robot-steps/s" in report
    assert "The frontal leg raise on a flat floor" in report  # the tilt 0, mass 0 cell is the paper's first
    again = sweep.run(resumed, progress=False)
    assert (again.computed, again.up_to_date) == (0, True)


@pytest.mark.timeout(400)
def test_a_cell_is_an_online_run_alone_and_does_not_depend_on_its_group_or_lane(resumed, tmp_path):
    packed = sweep.load(tiny_file(tmp_path, "packed", group_chains=4))
    # The same 4 robots through 2 lanes: robots 2 and 3 start at cycle 0 once 0 and 1 time out at 200; the two
    # anneal side by side, vmapped (sa_group = 2, not of a setting's identity: the same robots).
    laned = sweep.load(tiny_file(tmp_path, "laned", group_chains=4, extra="lanes = 2\nsa_group = 2\n"))
    assert len(sweep.plan(packed)) == 1 and len(sweep.plan(resumed)) == 2
    sweep.run(packed, progress=False)
    sweep.run(laned, progress=False)
    for a, b, c in zip(cells(resumed), cells(packed), cells(laned)):
        for k in PER_ROBOT:
            np.testing.assert_array_equal(a.data[k], b.data[k], err_msg=f"{a.label} {k}")
            np.testing.assert_array_equal(a.data[k], c.data[k], err_msg=f"{a.label} {k} (lanes)")
    group = sweep.plan(laned)[0].id
    assert load_group(laned, sweep.plan(laned)[0])["robot_steps"] == 2 * 400, group  # 2 lanes x 2 x 200 cycles
    clean = cells(resumed)[0]
    config = dataclasses.replace(resumed.configs[0], seed=sweep.run_seed(resumed.configs[0]))
    alone = training.run(config, tmp_path / "alone", progress=False)
    assert [g[0] for g in config.groups()] == ["clean"]
    np.testing.assert_array_equal(np.asarray(alone.robots.status), clean.data["status"])
    np.testing.assert_array_equal(np.asarray(alone.robots.chain.epoch), clean.data["sa_epochs"])
    np.testing.assert_array_equal(np.asarray(alone.robots.worst_excursion), clean.data["worst_excursion"])


def test_wilson_interval():
    assert wilson(0, 0) == (0.0, 1.0)
    lo, hi = wilson(0, 16)
    assert lo == 0.0 and hi == pytest.approx(0.1936, abs=1e-4)
    lo, hi = wilson(16, 16)
    assert hi == 1.0 and lo == pytest.approx(0.8064, abs=1e-4)
    lo, hi = wilson(58, 64)  # 90.6 %
    assert lo == pytest.approx(0.8104, abs=1e-3) and hi == pytest.approx(0.9563, abs=1e-3)


HEAD = 'out = "{out}"\nphysics = "native"\n'


@pytest.mark.parametrize("text,needle", [
    ('task = "online"\nfoo = 1\n[grid]\ntilt_deg = [0.0]', "foo: unknown key"),
    ("[grid]\ntilt_degs = [0.0, 1.0]", "grid.tilt_degs: unknown key"),
    ("epochs = 10\n[grid]\ntilt_deg = [0.0, 1.0]", "physics: an online field in a sweep that also sets the offline field epochs"),
    ('[grid]\nadded_mass = [0.0]\n[[setting]]\ngreedy = true', "setting[1].greedy"),
    ('task = "online"\nepochs = 10\n[grid]\ntilt_deg = [0.0]', "epochs: a field of offline sweeps"),
    ('task = "hybrid"\n[grid]\ntilt_deg = [0.0]', "task: unknown task"),
    ("[grid]\ntilt_deg = [0.0, 50.0]", "grid.tilt_deg = 50: --tilt-deg must be in [-45, 45]"),
    ("[grid]\nadded_mass = [-1.0]", "--added-mass must be >= 0"),
    ('motion = "walk"\n[grid]\ntilt_deg = [0.0]', "--motion must be one of"),
    ('[grid]\nphysics = ["native", "warp"]', "--physics must be one of"),
    ("record_every = 25\nchunk_cycles = 110\n[grid]\ntilt_deg = [0.0]", "--chunk-cycles must be a multiple"),
    ("[grid]\ndelta_c = [0.0]", "--delta-c (Δc) must be > 0"),
    ("[grid]\nmax_epochs = [2000]", "--max-epochs must be in [0, 1000]"),
])
def test_bad_online_sweep_files_exit_2_with_one_line_naming_the_key(capsys, tmp_path, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(HEAD.format(out=tmp_path / "out") + text + "\n")
    assert sweep_cli.main([str(path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and err.startswith(sweep_cli.PROG), err
    assert not (tmp_path / "out").exists()


def test_shipped_online_sweep_files():
    envelope, paper = sweep.load("sweeps/envelope.toml"), sweep.load("sweeps/paper_online.toml")
    assert envelope.task == paper.task == "online"
    assert all(c.physics == "native" for c in (*envelope.configs, *paper.configs))
    # Per raise, tilt 0 to its first failing angle in 0.5 deg steps x mass 0-4 kg in 1 kg steps; the flat-floor
    # mass axis on to its first failing mass in 1 kg steps.
    for raise_, last_tilt, last_mass in (("frontal", 3.5, 28.0), ("sagittal", 2.0, 20.0)):
        cfgs = [c for c in envelope.configs if c.motion == raise_]
        tilts = sorted({c.tilt_deg for c in cfgs})
        assert tilts[0] == 0 and max(np.diff(tilts)) <= 0.5 and tilts[-1] == last_tilt, raise_
        for t in tilts:
            masses = sorted(c.added_mass for c in cfgs if c.tilt_deg == t and c.added_mass <= 4)
            assert masses == [0.0, 1.0, 2.0, 3.0, 4.0], (raise_, t)
        flat = sorted(c.added_mass for c in cfgs if c.tilt_deg == 0)
        assert flat[-1] == last_mass and max(np.diff(flat)) <= 1, raise_
    assert all(c.stall_cycles == 1000 for c in envelope.configs) and envelope.lanes
    assert {c.motion for c in envelope.configs} == {c.motion for c in paper.configs} == {"frontal", "sagittal"}
    assert min(c.chains for c in envelope.configs) >= 16 and min(c.chains for c in paper.configs) >= 64
    conditions = {(c.motion, c.tilt_deg, c.added_mass) for c in paper.configs}
    assert conditions == {(m, *p) for m in ("frontal", "sagittal") for p in online_report.PAPER_CONDITIONS}
    assert len({g.static for g in sweep.plan(paper)}) == 2  # one program per motion


def test_report_verdicts_and_envelope_edges_from_given_verdicts():
    """REPORT.md's rules on given robot verdicts: a claim holds / fails by the Wilson interval against 90 %;
    the envelope's edge is the last tilt up to which >= 90 % complete and the first where < 50 % do."""
    sw = sweep.parse({"physics": "native", "chains": 64, "grid": {"tilt_deg": [0.0, 0.5, 1.0], "added_mass": [0.0]}})
    completed = {0.0: 64, 0.5: 61, 1.0: 20}  # 100 %, 95 % (CI 87-98 %), 31 %
    status = lambda k: np.array([1] * k + [2] * (64 - k), np.int8)
    cells = [Setting(index=i, label=label, config=c, run_seed=sweep.run_seed(c),
                     data={"status": status(completed[c.tilt_deg]), "finished": np.full(64, 25000, np.int32),
                           "sa_epochs": np.full(64, 3000, np.int32), "worst_excursion": np.full(64, -0.05, np.float32),
                           "targets": np.full(64, 51, np.int16), "n_targets": np.int16(51),
                           "longest_wait": np.full(64, 40, np.int32), "cycles_run": np.int32(26000)})
             for i, (label, c) in enumerate(zip(sw.labels, sw.configs))]
    rows = [online_report.summary_row(c) for c in cells]
    report = online_report.report_md(sw, cells, rows, (1000, 1.0))
    flat, tilted = (line for line in report.splitlines() if line.startswith("- The frontal"))
    assert "on a flat floor" in flat and "the claim holds" in flat and "100 % (64/64; 95 % CI 94–100 %)" in flat
    assert "tilted 1°" in tilted and "the claim fails" in tilted and "31 % (20/64" in tilted
    assert "≥ 90% complete up to 0.5°; fewer than 50% complete from 1°" in report
    assert rows[1]["fell_share"] == 3 / 64 and rows[1]["cycles_to_complete_median"] == 25000
    assert rows[1]["targets_learned_median"] == rows[1]["targets"] == 51


def test_report_names_the_variant_that_widens_the_envelope():
    sw = sweep.parse({"physics": "native", "chains": 20, "grid": {"ankle_gain": [0.1, 0.0], "tilt_deg": [0.0, 1.0]}})
    completed = {(0.1, 0.0): 20, (0.1, 1.0): 19, (0.0, 0.0): 20, (0.0, 1.0): 5}
    cells = [Setting(index=i, label=label, config=c, run_seed=0,
                     data={"status": np.array([1] * (k := completed[c.ankle_gain, c.tilt_deg]) + [2] * (20 - k)),
                           "finished": np.full(20, 100), "sa_epochs": np.full(20, 10),
                           "worst_excursion": np.full(20, -0.05), "cycles_run": np.int32(200)})
             for i, (label, c) in enumerate(zip(sw.labels, sw.configs))]
    lines = online_report.comparison_lines(online_report.panels(sw, cells))
    assert "the widest envelope is **ankle_gain=0.1**" in lines[-1]
    assert "2 of 2 cells" in lines[0] and "1 of 2 cells" in lines[1] and "Fisher p = 0.00" in lines[1]


def test_a_batch_that_all_falls_ends_at_once_with_its_table(tmp_path):
    """An absurd load: every robot of the batch falls within its first chunk, and the run ends there (at the
    first chunk boundary after the last verdict), not at max_cycles, with its summary written."""
    path = tmp_path / "falls.toml"
    path.write_text(TINY.replace("max_cycles = 200", "max_cycles = 40000").format(
        out=tmp_path / "falls", group_chains=4, mass="1e9"))
    assert sweep_cli.main([str(path), "--no-progress"]) == 0
    with open(tmp_path / "falls" / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and all(float(r["fell_share"]) == 1.0 for r in rows)
    assert all(int(r["cycles_run"]) <= 300 for r in rows), [r["cycles_run"] for r in rows]


def test_into_lanes_writes_the_fresh_rows_and_nothing_else():
    """Three fresh robots (a batch padded to 4, the padding dropped) into lanes 5, 0 and 2 of 6: those lanes hold
    the pool's rows, typed keys included, and the other lanes are unchanged; no fresh robot leaves them as they are."""
    lanes_tree = {"x": jnp.arange(12.0).reshape(6, 2), "key": jax.random.split(jax.random.key(0), 6)}
    pool = {"x": -np.arange(16.0, dtype=np.float32).reshape(8, 2), "key": jax.random.split(jax.random.key(1), 8)}
    keep = {k: np.asarray(jax.random.key_data(v) if k == "key" else v) for k, v in lanes_tree.items()}
    raw = sweep_online._raw_keys(pool)
    out = sweep_online.into_lanes(lanes_tree, raw, np.array([7, 1, 3]), np.array([5, 0, 2]))
    want = {k: v.copy() for k, v in keep.items()}
    for k in want:
        want[k][[5, 0, 2]] = raw[k][[7, 1, 3]]
    np.testing.assert_array_equal(np.asarray(out["x"]), want["x"])
    np.testing.assert_array_equal(np.asarray(jax.random.key_data(out["key"])), want["key"])
    assert jax.random.key_impl(out["key"]) == jax.random.key_impl(pool["key"])
    assert sweep_online.into_lanes(out, raw, np.array([], int), np.array([], int)) is out  # no fresh robot


def test_stalled_robots_end_at_stall_cycles_and_their_lanes_take_the_next(tmp_path):
    """An error no SA reaches (Δe = 1e-9) with stall_cycles = 60: every robot stalls at its cycle 60, then
    its lane takes the next robot; the group ends after two chunks of 100 cycles."""
    path = tiny_file(tmp_path, "stalls", group_chains=4, extra="lanes = 2\ndelta_e = 1e-9\nstall_cycles = 60\n")
    path.write_text(path.read_text().replace("max_cycles = 200", "max_cycles = 40000"))
    assert sweep_cli.main([str(path), "--no-progress"]) == 0
    sw = sweep.load(path)
    for c in cells(sw):
        assert list(c.data["status"]) == [4, 4] and list(c.data["finished"]) == [60, 60]
        assert list(c.data["longest_wait"]) == [60, 60] and c.data["sa_epochs"].min() == 60 * 4
    assert load_group(sw, sweep.plan(sw)[0])["robot_steps"] == 2 * 200
    rows = list(csv.DictReader((sw.out / "summary.csv").open()))
    assert all(float(r["stalled_share"]) == 1.0 and r["longest_wait_max"] == "60" for r in rows)
    assert "| 100 % | 0 % |" in (sw.out / "REPORT.md").read_text()  # stalled, timed out


def test_lanes_is_an_online_sweep_key(capsys, tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(f'out = "{tmp_path / "out"}"\nlanes = 4\nchains = 4\nepochs = 10\n[grid]\nt0 = [1.0]\n')
    assert sweep_cli.main([str(path), "--no-progress"]) == 2
    assert "lanes: only online sweeps" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_report_gives_the_tilt_edge_at_each_added_mass():
    sw = sweep.parse({"physics": "native", "chains": 10, "grid": {"added_mass": [0.0, 2.0], "tilt_deg": [0.0, 1.0, 2.0]}})
    completed = {(0.0, 0.0): 10, (0.0, 1.0): 10, (0.0, 2.0): 9, (2.0, 0.0): 10, (2.0, 1.0): 10, (2.0, 2.0): 2}
    cells = [Setting(index=i, label=label, config=c, run_seed=0,
                     data={"status": np.array([1] * (k := completed[c.added_mass, c.tilt_deg]) + [4] * (10 - k))})
             for i, (label, c) in enumerate(zip(sw.labels, sw.configs))]
    lines = online_report.envelope_lines(online_report.panels(sw, cells)[0], [0.0, 1.0, 2.0], [0.0, 2.0])
    assert "tilt (no added mass): ≥ 90% complete up to 2°; the grid (to 2°) never reaches" in lines[0]
    assert "tilt with the added mass (≥ 90% complete): 2 kg: to 1°, < 50% from 2°." in lines[2]
