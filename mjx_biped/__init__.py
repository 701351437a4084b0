"""mjx_biped: simulated-annealing balance controllers for a biped on MuJoCo MJX.

Reproduces Angeles-García, Calvo, Sossa, Anzueto-Ríos, *Dynamic balance of a
bipedal robot using neural network training with simulated annealing*,
Frontiers in Neurorobotics 2022 (doi 10.3389/fnbot.2022.934109).

The public API is importable from here, whatever the modules are called
inside (README, "Architecture")::

    from mjx_biped import RunConfig, train, load_controllers      # offline runs (Algorithms 1-2)
    from mjx_biped import make_kernel, make_runner, Settings        # the SA engine, for any energy
    from mjx_biped import OnlineConfig, run_online                  # online runs (Algorithms 3-5)

Names are imported on first use, so ``import mjx_biped`` (and the JAX-free
video CLI) does not pull in JAX.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> (module, attribute; None: the module itself)
_API = {
    # engine: the SA kernel and its batching (Algorithm 2's loop for any energy(params, task))
    "sa": ("mjx_biped.engine.sa", None),
    "EngineConfig": ("mjx_biped.engine.sa", "Config"),
    "Settings": ("mjx_biped.engine.sa", "Settings"),
    "ChainState": ("mjx_biped.engine.sa", "ChainState"),
    "EpochInfo": ("mjx_biped.engine.sa", "EpochInfo"),
    "make_kernel": ("mjx_biped.engine.sa", "make_kernel"),
    "make_runner": ("mjx_biped.engine.sa", "make_runner"),
    "chain_keys": ("mjx_biped.engine.sa", "chain_keys"),
    "temperature_for_acceptance": ("mjx_biped.engine.sa", "temperature_for_acceptance"),
    "make_schedule": ("mjx_biped.engine.schedule", "make_schedule"),
    "temperature": ("mjx_biped.engine.schedule", "temperature"),
    "make_batch": ("mjx_biped.engine.runner", "make_batch"),
    "MLP": ("mjx_biped.engine.mlp", "MLP"),
    "exchange": ("mjx_biped.engine.exchange", None),
    "baselines": ("mjx_biped.engine.baselines", None),
    "use_cpu_cores": ("mjx_biped.engine.devices", "use_cpu_cores"),
    # robot: the model, its kinematics, motions and perturbations
    "model": ("mjx_biped.robot.model", None),
    "kinematics": ("mjx_biped.robot.kinematics", None),
    "motion": ("mjx_biped.robot.motion", None),
    "perturbation": ("mjx_biped.robot.perturbation", None),
    # the offline task (Section 4.1; Algorithms 1-2) and its runs
    "objective": ("mjx_biped.tasks.offline.objective", None),
    "OfflineTask": ("mjx_biped.tasks.offline.objective", "Task"),
    "RunConfig": ("mjx_biped.tasks.offline.config", "RunConfig"),
    "train": ("mjx_biped.tasks.offline.training", "train"),
    "load_controllers": ("mjx_biped.tasks.offline.training", "load_controllers"),
    "Controllers": ("mjx_biped.tasks.offline.training", "Controllers"),
    # the online task (Algorithms 3-5), its runs and Algorithm 4
    "OnlineConfig": ("mjx_biped.tasks.online.config", "OnlineConfig"),
    "Controller": ("mjx_biped.tasks.online.task", "Controller"),
    "Verdict": ("mjx_biped.tasks.online.verdict", "Verdict"),
    "make_online": ("mjx_biped.tasks.online.env", "make"),
    "run_online": ("mjx_biped.tasks.online.training", "run"),
    "load_online_config": ("mjx_biped.tasks.online.training", "load_config"),
    "read_records": ("mjx_biped.tasks.online.training", "read_records"),
    "load_pairs": ("mjx_biped.tasks.online.retrain", "load_pairs"),
    "retrain_networks": ("mjx_biped.tasks.online.retrain", "fit"),
    # runs and sweeps
    "ConfigError": ("mjx_biped.runs.fields", "ConfigError"),
    "CheckpointError": ("mjx_biped.runs.checkpoint", "CheckpointError"),
    "load_sweep": ("mjx_biped.sweep", "load"),
    "run_sweep": ("mjx_biped.sweep", "run"),
}

__all__ = sorted(_API)


def __getattr__(name: str):
    if name not in _API:
        raise AttributeError(f"module 'mjx_biped' has no attribute {name!r}")
    module, attr = _API[name]
    value = importlib.import_module(module)
    value = value if attr is None else getattr(value, attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_API))
