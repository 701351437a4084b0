"""``OnlineConfig``: everything that defines an online run, each field declared once (``runs.fields``).

Its SA fields reuse the offline ``RunConfig``'s declarations (``fields.like``:
the same bounds, symbols and flags, defaults of their own).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mjx_biped.robot import motion, perturbation
from mjx_biped.runs.fields import ConfigError, check, like, param
from mjx_biped.runs.rundir import JsonConfig
from mjx_biped.tasks.offline.config import RunConfig, sa_settings
from mjx_biped.tasks.online import physics, task

DT = 0.004  # s per control cycle: one physics step of assets/biped.xml
DELTA_C = motion.DELTA_C  # Δc of the paper, rad per cycle


@dataclasses.dataclass(frozen=True)
class OnlineConfig(JsonConfig):
    """Everything that defines an online run (attributes: see each field's ``help``).

    ``max_epochs`` of 0 drives with fixed networks; ``chunk_cycles`` must be a
    multiple of ``record_every``; a ``tilt_deg`` or ``added_mass`` of 0 leaves
    that perturbation group out.
    """

    motion: str = param("frontal", help="frontal (right hip roll to 90 deg), sagittal (right hip pitch to 90 deg) "
                                        "or an .npy file of postures [N, 20]")
    chains: int = like(RunConfig, "chains", 8, help="robots per perturbation group")
    tilt_deg: float = param(1.0, help="floor tilt about X of the tilted group, degrees; 0 = no tilted group",
                            low=-45.0, high=45.0, traced=True)
    added_mass: float = param(round(perturbation.PAPER_ADDED_MASS, 3), low=0.0, traced=True,
                              help="kg of the 0.1 m sphere on the right forearm of the loaded group; "
                                   "0 = no loaded group")
    seed: int = like(RunConfig, "seed", 0)
    physics: str = param("auto", choices=physics.BACKENDS,
                         help="physics backend: native MuJoCo (C, called from the compiled loop), mjx, or auto "
                              "(native where JAX runs on the CPU, mjx on an accelerator); config.json keeps "
                              "the one chosen")
    delta_c: float = param(DELTA_C, symbol="Δc", group="controller", low=0.0, low_open=True, traced=True,
                           help=f"most a set-point moves per cycle in rad (paper: {DELTA_C:g} = "
                                f"{DELTA_C / DT:g} rad/s)")
    delta_e: float = param(0.01, symbol="Δe", group="controller", low=0.0, low_open=True, traced=True,
                           help="error under which a target is learned")
    ankle_gain: float = param(0.1, group="controller", low=0.0, traced=True, help="Algorithm 5's nudge per cycle as a share of Δc")
    ankle_deadband: float = param(0.1, group="controller", low=0.0, traced=True,
                                  help="Algorithm 5 acts on sensor imbalances above this share of the foot's load")
    stall_cycles: int = param(0, group="controller", low=0, traced=True,
                              help="cycles a target may stay unlearned (set-points held while Algorithm 3 "
                                   "anneals) before the robot is judged stalled; 0 = never, the paper's rule")
    sa_group: int = param(1, group="controller", low=1, high=4096, identity=False,
                          help="Algorithm 3 anneals the robots whose target is pending in full vmapped groups of "
                               "this many, the rest one by one (faster where many anneal at once; the same bits as 1 "
                               "wherever measured, for groups of up to 16 under the online CLIs)")
    t0: float = like(RunConfig, "t0", 1e-3)
    delta_t: float = like(RunConfig, "delta_t", 0.85, help="cooling factor in (0, 1]")
    temp_var: int = like(RunConfig, "temp_var", 5, help="SA epochs between coolings")
    delta_epoch: int = like(RunConfig, "delta_epoch", 100, help="SA epochs between reheats; 0 = never reheat")
    limits_w: tuple[float, float] = like(RunConfig, "limits_w", (-0.1, 0.1), help="initial weights")
    limits_v: tuple[float, float] = like(RunConfig, "limits_v", (-0.05, 0.05), help="proposal step")
    k: int = like(RunConfig, "k", 50, help="proposals per SA epoch")
    max_epochs: int = param(4, group="controller", low=0, high=1000, traced=True,
                            help="SA epochs allowed per control cycle (0: drive with fixed networks)")
    alpha: float = like(RunConfig, "alpha", 0.75, group="controller", help="weight of mean |target - output|")
    beta: float = like(RunConfig, "beta", 0.25, group="controller",
                       help="weight of the commanded posture's COM distance")
    hidden: tuple[int, ...] = like(RunConfig, "hidden", (20,), group="controller",
                                   help="hidden widths of each joint network")
    max_cycles: int = param(40000, low=1, resumable=True,
                            help="control cycles (4 ms) at most; on --resume, how far to continue")
    record_every: int = param(25, low=1, help="cycles between trajectory samples")
    chunk_cycles: int = param(1000, low=1, resumable=True,
                              help="cycles per compiled chunk (progress granularity), a multiple of --record-every")
    checkpoint_every: int = param(5000, low=1, resumable=True, help="cycles between orbax checkpoints")
    watchdog_minutes: float = like(RunConfig, "watchdog_minutes", 30.0)

    def validate(self) -> None:
        """Raises ``ConfigError`` with a one-line message naming the bad option (the declarations, then these rules)."""
        check(self)
        if self.chunk_cycles % self.record_every:
            raise ConfigError(f"--chunk-cycles must be a multiple of --record-every ({self.record_every}), "
                              f"got {self.chunk_cycles}")
        try:
            motion.load(self.motion)
        except ValueError as err:
            raise ConfigError(str(err)) from None

    @property
    def controller(self) -> task.Controller:
        return task.Controller(physics=physics.resolve(self.physics), hidden=tuple(self.hidden), k=self.k,
                               record_every=self.record_every, sa_group=self.sa_group)

    def resolved(self) -> OnlineConfig:
        """This config with ``physics`` resolved (``auto`` → the backend it runs on here)."""
        return dataclasses.replace(self, physics=physics.resolve(self.physics))

    def groups(self) -> list[tuple[str, float, float]]:
        """``(name, tilt_deg, added_mass)`` of each perturbation group."""
        out = [("clean", 0.0, 0.0)]
        if self.tilt_deg:
            out.append((f"tilt {self.tilt_deg:g} deg", self.tilt_deg, 0.0))
        if self.added_mass:
            out.append((f"mass {self.added_mass:g} kg", 0.0, self.added_mass))
        return out

    def settings(self) -> task.Settings:
        """Per-robot settings ``[R]``, groups one after another."""
        groups = self.groups()
        tilt = np.repeat([g[1] for g in groups], self.chains)
        mass = np.repeat([g[2] for g in groups], self.chains)
        n = len(tilt)
        one = task.Settings(
            sa=sa_settings(self, self.t0, None, self.delta_e),
            delta_c=jnp.float32(self.delta_c), max_epochs=jnp.int32(self.max_epochs),
            ankle_gain=jnp.float32(self.ankle_gain), ankle_deadband=jnp.float32(self.ankle_deadband),
            stall_cycles=jnp.int32(self.stall_cycles), perturbation=perturbation.make(0.0, 0.0), motion=jnp.zeros(()))
        batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), one)
        # The first stable position is searched with the paper's Δc whatever --delta-c is: the search is dynamic
        # (motion.first_stable_position) and a faster lean outruns the COM (Δc = 5e-3 leans 0.40 rad instead
        # of 0.125 on flat ground; 1e-2 finds no lean at all).
        motions = np.repeat([motion.load(self.motion, g[1], g[2]) for g in groups], self.chains, axis=0)
        return batched._replace(perturbation=perturbation.make(tilt, mass), motion=jnp.asarray(motions))
