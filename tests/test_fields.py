"""Hyperparameters declared once (``mjx_biped.runs.fields``): traced fields really share one compiled
program, and the CLI flags, help and bounds come from the declarations."""

import argparse
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_biped.cli import anneal
from mjx_biped.cli import online as online_cli
from mjx_biped.cli.args import add_arguments
from mjx_biped.runs import fields
from mjx_biped.tasks.offline import training
from mjx_biped.tasks.online import training as online_training

RunConfig = training.RunConfig
EPOCHS = 6
# Tiny, with a ladder so that ladder_top reaches the state; every pair below shares its static fields.
BASE = RunConfig(chains=2, epochs=EPOCHS, k=4, hidden=(3,), t0=0.05, temp_var=2, delta_epoch=4, ladder_rungs=2,
                 t0_samples=8, t0_pilots=1, chunk_epochs=EPOCHS, checkpoint_every=EPOCHS)
AUTO = {"t0_acceptance": 0.5}
# Each traced field: (the pair's common changes to BASE, its two values).
VARIANTS = {
    "seed": ({}, 0, 1),
    "t0": ({}, 0.05, 0.5),
    "delta_t": ({}, 0.85, 0.5),
    "temp_var": ({}, 2, 3),
    "delta_epoch": ({}, 4, 0),
    "t_reheat": ({}, None, 0.5),
    "limits_w": ({}, (-2.0, 2.0), (-1.0, 1.0)),
    "limits_v": ({}, (-0.5, 0.5), (-0.1, 0.2)),
    "alpha": ({}, 0.75, 0.5),
    "beta": ({}, 0.25, 1.0),
    "greedy": ({}, False, True),
    "target_energy": ({}, 0.03, 1e9),
    "t0_acceptance": ({}, 0.0, 0.5),
    "t0_samples": (AUTO, 8, 16),
    "t0_pilots": (AUTO, 0, 2),
    "ladder_top": ({}, 10.0, 2.0),
}
LOWERING = "/jax/core/compile/jaxpr_to_mlir_module_duration"


def _leaves(tree):
    """NumPy leaves of ``tree``, keys as their data."""
    keys = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    return [np.asarray(keys(x)) for x in jax.tree.leaves(tree)]


def _stack(*trees):
    return jax.tree.map(lambda *x: jnp.concatenate(x), *trees)


def test_the_sweep_lists_are_derived():
    # the feasible energy's weights: tests/test_feasibility.py (they change nothing under the paper's energy)
    assert fields.traced_fields(RunConfig) == frozenset(VARIANTS) | {
        "posture_weight", "floor_weight", "range_weight", "support_weight"}
    assert set(RunConfig.__dataclass_fields__) - fields.identity_fields(RunConfig) == {
        "seed", "chains", "epochs", "chunk_epochs", "checkpoint_every", "target_energy", "watchdog_minutes"}
    assert fields.resumable(RunConfig) == {"epochs", "chunk_epochs", "checkpoint_every", "watchdog_minutes"}
    assert fields.resumable(online_training.OnlineConfig) == {"max_cycles", "chunk_cycles", "checkpoint_every",
                                                              "watchdog_minutes"}


def test_traced_fields_stack_into_one_program():
    """Per traced field, two configs differing only in it run side by side (S = 2) through one runner of
    the shared static config: one program for every pair, and each row equals its own single run."""
    traced = fields.traced_fields(RunConfig)
    runner, _ = training.make_engine(dataclasses.replace(BASE, **{k: getattr(RunConfig(), k) for k in traced}))
    lowered = []
    listener = lambda event, _secs, **_: lowered.append(event) if event == LOWERING else None
    per_pair = {}  # programs lowered while running each stacked pair
    for name, (common, a, b) in VARIANTS.items():
        configs = [dataclasses.replace(BASE, **common, **{name: v}) for v in (a, b)]
        for c in configs:
            c.validate()
        starts = [training.start(c, runner) for c in configs]
        singles = [runner.run(state, settings, n_epochs=EPOCHS) for settings, state in starts]
        settings, state = (_stack(*parts) for parts in zip(*starts))
        jax.monitoring.register_event_duration_secs_listener(listener)
        try:
            both = runner.run(state, settings, n_epochs=EPOCHS)
            jax.block_until_ready(both)
        finally:
            jax.monitoring.unregister_event_duration_listener(listener)
        per_pair[name], lowered[:] = len(lowered), []
        for s, single in enumerate(singles):
            for x, y in zip(_leaves(jax.tree.map(lambda v: v[s:s + 1] if v.ndim >= 1 else v, both[0])),
                            _leaves(single[0])):
                np.testing.assert_array_equal(x, y, err_msg=name)
            for x, y in zip(_leaves(both[1]), _leaves(single[1])):
                np.testing.assert_array_equal(x[:, s:s + 1], y, err_msg=name)
        assert any(not np.array_equal(x, y) for x, y in zip(_leaves(singles[0]), _leaves(singles[1]))), \
            f"{name}: the two values ran the same"
    first, *later = per_pair
    # The first pair compiles the S = 2 program (and its input placement); every later pair reuses them.
    assert per_pair[first] > 0 and all(per_pair[k] == 0 for k in later), per_pair


def _violations(p: fields.Param, kind: str) -> list:
    """Values just outside each bound of a declaration (in the field's own type)."""
    integer = kind in ("int", "widths")
    high = fields.INT32_MAX if integer and p.high is None else p.high
    step = 1 if integer else 0.5
    out = []
    if p.low is not None:
        out.append(p.low if p.low_open else p.low - step)
    if high is not None:
        out.append(high if p.high_open else high + step)
    if not integer:
        out.append(math.nan)
    return [int(v) if integer and not math.isnan(v) else v for v in out]


def _argv(flag: str, kind: str, value) -> list[str]:
    if kind == "pair":
        return [f"{flag}={value},{value}" if not math.isnan(value) else f"{flag}=nan,1"]
    return [flag, str(value)]


def _cases(cls):
    for name, (p, tp) in fields.declarations(cls).items():
        kind = fields.kind(tp)
        if kind in ("bool", "str"):
            continue
        for value in _violations(p, kind) if kind != "pair" else [0.0, math.nan]:  # low == high, or not finite
            yield pytest.param(fields.flag(cls, name), kind, value, id=f"{name}={value}")


@pytest.mark.parametrize("main, cls", [(anneal.main, RunConfig), (online_cli.main, online_training.OnlineConfig)],
                         ids=["anneal", "online"])
def test_every_field_has_a_flag_in_help(main, cls, capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    for name, (p, _) in fields.declarations(cls).items():
        assert f" {fields.flag(cls, name)} " in text.replace("\n", " "), name
        assert p.help.split()[0] in text, name


@pytest.mark.parametrize("flag, kind, value", list(_cases(RunConfig)))
def test_every_anneal_bound_is_enforced(flag, kind, value, capsys, tmp_path):
    code = anneal.main(["--run-dir", str(tmp_path / "x"), "--no-progress", *_argv(flag, kind, value)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and flag in err, err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("flag, kind, value", list(_cases(online_training.OnlineConfig)))
def test_every_online_bound_is_enforced(flag, kind, value, capsys, tmp_path):
    code = online_cli.main(["--run-dir", str(tmp_path / "x"), "--no-progress", *_argv(flag, kind, value)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and flag in err, err
    assert not (tmp_path / "x").exists()


def test_online_refuses_a_negative_alpha_like_anneal(capsys, tmp_path):
    for main in (anneal.main, online_cli.main):
        assert main(["--run-dir", str(tmp_path / "x"), "--alpha", "-1"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "--alpha" in err and ">= 0" in err


def test_shared_rules_are_declared_once():
    """OnlineConfig's SA fields carry RunConfig's declarations (bounds, symbol, flag), not copies of their own."""
    for name in ("seed", "t0", "delta_t", "temp_var", "delta_epoch", "limits_w", "limits_v", "k", "alpha", "beta",
                 "hidden"):
        p, q = fields.declaration(RunConfig, name), fields.declaration(online_training.OnlineConfig, name)
        assert dataclasses.replace(q, help=p.help, group=p.group) == p, name


def test_config_json_round_trips():
    for cls in (RunConfig, online_training.OnlineConfig):
        config = cls()
        assert cls.from_json(config.to_json()) == config
    assert list(RunConfig.__dataclass_fields__)[:4] == ["chains", "epochs", "seed", "t0"]


def test_choices_are_declared_enforced_and_listed():
    @dataclasses.dataclass(frozen=True)
    class Demo:
        mode: str = fields.param("a", help="a mode", choices=("a", "b"))

    fields.check(Demo(mode="b"))
    with pytest.raises(fields.ConfigError, match=r"^--mode must be one of a, b, got 'c'$"):
        fields.check(Demo(mode="c"))
    p = argparse.ArgumentParser()
    add_arguments(p, Demo, {"run": "run"})
    assert p.parse_args(["--mode", "b"]).mode == "b"
    assert "{a,b}" in p.format_help()
