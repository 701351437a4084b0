"""Shared fixtures: compiled engines are built once per session (compiles dominate)."""

import os

import pytest

from mjx_biped.engine import compilation, devices
from mjx_biped.robot import model
from mjx_biped.tasks.offline import objective


def pytest_configure(config):
    """As the CLI does: one single-threaded XLA device per core, so every test of the engine also runs its chain
    sharding (on 2 cores: 2 devices).  Under pytest-xdist (``make test``) each worker sets itself up so; the
    controller, which runs no test, leaves ``XLA_FLAGS`` to them (a worker that inherited its flags would run
    one device)."""
    if getattr(config.option, "numprocesses", None) and not hasattr(config, "workerinput"):
        return
    devices.use_cpu_cores()


# Every test compiles afresh (the CLIs it calls, and their subprocesses, too): no test reads a program an earlier
# run left in the user's cache; test_compilation checks the cache itself.
os.environ[compilation.OFF] = "0"


@pytest.fixture(scope="session")
def mj_model():
    return model.load()


@pytest.fixture(scope="session")
def task_fns():
    """``(task, energy, report)`` of the default offline task."""
    task = objective.Task()
    problem = objective.make(task)
    return task, problem.energy, problem.report
