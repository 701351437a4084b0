"""Damaged files the project reads give one ``ConfigError``/``VideoError`` line, never a traceback:
the Algorithm 4 buffer (``retrain``), ``trajectory.npz`` (``video``), ``config.json``, the online
``records/`` chunks and ``metrics.csv`` (more in tests/test_runs.py); files of another format version or
kind are named as such; random damage (hypothesis) never gets past the readers as another exception."""

import json
import pathlib
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mjx_biped.cli import retrain as retrain_cli
from mjx_biped.cli import video as video_cli
from mjx_biped.runs import formats, rundir
from mjx_biped.runs.fields import ConfigError
from mjx_biped.tasks.offline.config import RunConfig
from mjx_biped.tasks.online import retrain
from mjx_biped.tasks.online.config import OnlineConfig
from mjx_biped.viz import video


def _buffer(path, tag=formats.tag("buffer")):
    extra = {} if tag is None else {"format": tag}
    np.savez(path, x=np.ones((2, 3, 44), np.float32), y=np.ones((2, 3, 8), np.float32), kept=np.array([2, 1]),
             **extra)


def _trajectory(path, tag=formats.tag("trajectory")):
    t, r = 3, 2
    extra = {} if tag is None else {"format": tag}
    np.savez_compressed(path, cycle=np.zeros((t, r), np.int32), root=np.zeros((t, r, 7)),
                        joints=np.zeros((t, r, len(video.model.JOINT_NAMES))), status=np.zeros((t, r), np.int32),
                        group=np.array(["a", "b"]), dt=0.004, **extra)


DAMAGE = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]),
    "empty": lambda p: p.write_bytes(b""),
    "not a zip": lambda p: p.write_text("hello"),
    "a byte flipped in the header": lambda p: p.write_bytes(b"\x00" + p.read_bytes()[1:]),
    "wrong keys": lambda p: np.savez(p, other=np.zeros(3)),
}


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_buffer_is_one_line(tmp_path, damage):
    path = tmp_path / "buffer.npz"
    _buffer(path)
    assert [len(a) for a in retrain.load_pairs(tmp_path)] == [3, 3]
    DAMAGE[damage](path)
    with pytest.raises(ConfigError, match="buffer.npz") as err:
        retrain.load_pairs(tmp_path)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_trajectory_is_one_line(tmp_path, damage):
    path = tmp_path / "trajectory.npz"
    _trajectory(path)
    assert video.load_trajectory(tmp_path)["root"].shape == (3, 2, 7)
    DAMAGE[damage](path)
    with pytest.raises(video.VideoError, match="trajectory.npz") as err:
        video.load_trajectory(tmp_path)
    assert "\n" not in str(err.value)


# ---------------------------------------------------------------- format versions

def _config(path, tag=formats.tag("OnlineConfig", OnlineConfig.VERSION)):
    d = json.loads(OnlineConfig().to_json())
    d.pop("format") if tag is None else d.update(format=tag)
    path.write_text(json.dumps(d))


VERSIONED = {  # file -> (writer(path, tag), reader(dir), kind)
    "buffer.npz": (_buffer, retrain.load_pairs, "buffer"),
    "trajectory.npz": (_trajectory, video.load_trajectory, "trajectory"),
    "config.json": (_config, lambda d: rundir.load_config(d, OnlineConfig), "OnlineConfig"),
}


@pytest.mark.parametrize("name", VERSIONED)
@pytest.mark.parametrize("tag, message", [
    (None, "has no format version: it was written by an older version of mjx_biped"),
    ("{kind}/99", "has format {kind}/99; this version of mjx_biped reads {kind}/1 \\(a newer version wrote it\\)"),
    ("{kind}/0", "\\(an older version wrote it\\)"),
    ("RunConfig/1", "is a RunConfig file \\(format RunConfig/1\\), not a {kind} file"),
])
def test_a_file_of_another_version_or_kind_is_named_as_such(tmp_path, name, tag, message):
    write, read, kind = VERSIONED[name]
    write(tmp_path / name)
    read(tmp_path)  # this version's file reads
    write(tmp_path / name, None if tag is None else tag.format(kind=kind))
    with pytest.raises((ConfigError, video.VideoError), match=f"{name}.*{message.format(kind=kind)}") as err:
        read(tmp_path)
    assert "\n" not in str(err.value)


def test_an_anneal_config_is_not_an_online_one(tmp_path):
    (tmp_path / "config.json").write_text(RunConfig().to_json())
    assert rundir.load_config(tmp_path, RunConfig) == RunConfig()
    with pytest.raises(ConfigError, match="is a RunConfig file .*not a OnlineConfig file"):
        rundir.load_config(tmp_path, OnlineConfig)


# ---------------------------------------------------------------- random damage (hypothesis)

def _records(path):
    rundir.NpzLog(path.parent).write(0, {"cycle": np.arange(6).reshape(3, 2), "com": np.zeros((3, 2, 2))})


def _metrics(path):
    log = rundir.CsvLog(path, ("epoch", "energy"))
    log.create()
    log.append([[e, 0.5 / e] for e in range(1, 6)])


def _anneal_config(path):
    path.write_text(RunConfig().to_json())


FORMATS = {  # file -> (writer(path), reader(dir), the one error type a damaged file may raise)
    "buffer.npz": (_buffer, retrain.load_pairs, ConfigError),
    "trajectory.npz": (_trajectory, video.load_trajectory, video.VideoError),
    "config.json": (_anneal_config, lambda d: rundir.load_config(d, RunConfig), ConfigError),
    "records/000000000.npz": (_records, lambda d: rundir.NpzLog(d / "records").read(), ConfigError),
    "metrics.csv": (_metrics, lambda d: rundir.CsvLog(d / "metrics.csv", ("epoch", "energy")).rewind(3),
                    ConfigError),
}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(sorted(FORMATS)), cut=st.one_of(st.none(), st.floats(0.0, 1.0)),
       flips=st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(1, 255)), max_size=4))
def test_random_damage_to_any_file_is_one_line_or_a_clean_read(name, cut, flips):
    """Truncation at any point and byte flips anywhere: the reader either reads the file (a flip may leave
    valid data) or raises its one error type with a one-line message; never anything else."""
    write, read, error = FORMATS[name]
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / name
        path.parent.mkdir(exist_ok=True)
        write(path)
        data = bytearray(path.read_bytes())
        for where, xor in flips:
            data[int(where * len(data))] ^= xor
        path.write_bytes(bytes(data[: int(cut * len(data))] if cut is not None else data))
        try:
            read(pathlib.Path(tmp))
        except error as err:
            assert "\n" not in str(err) and name.split("/")[-1] in str(err) + name


def test_the_clis_give_exit_2_and_one_line_for_a_damaged_file(tmp_path, capsys):
    _config(tmp_path / "config.json")
    _buffer(tmp_path / "buffer.npz")
    DAMAGE["truncated"](tmp_path / "buffer.npz")
    assert retrain_cli.main([str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m mjx_biped.retrain: error: ") and "buffer.npz" in err and "\n" not in err
    _trajectory(tmp_path / "trajectory.npz", tag="trajectory/99")
    assert video_cli.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m mjx_biped.video: error: ") and "trajectory/99" in err and "\n" not in err
