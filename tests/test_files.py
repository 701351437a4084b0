"""Damaged files the project reads give one ``ConfigError``/``VideoError`` line, never a traceback:
the Algorithm 4 buffer (``retrain``), ``trajectory.npz`` (``video``), ``config.json`` (tests/test_runs.py)."""

import numpy as np
import pytest

from mjx_biped.runs.fields import ConfigError
from mjx_biped.tasks.online import retrain
from mjx_biped.viz import video


def _buffer(path):
    np.savez(path, x=np.ones((2, 3, 44), np.float32), y=np.ones((2, 3, 8), np.float32), kept=np.array([2, 1]))


def _trajectory(path):
    t, r = 3, 2
    np.savez(path, cycle=np.zeros((t, r), np.int32), root=np.zeros((t, r, 7)), joints=np.zeros((t, r, len(video.model.JOINT_NAMES))),
             status=np.zeros((t, r), np.int32), group=np.array(["a", "b"]), dt=0.004)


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
