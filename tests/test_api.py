"""The public API: every name of ``mjx_biped.__all__`` resolves, and importing the package is cheap."""

import subprocess
import sys

import pytest

import mjx_biped


@pytest.mark.parametrize("name", mjx_biped.__all__)
def test_every_public_name_resolves(name):
    assert getattr(mjx_biped, name) is not None


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mjx_biped.nope  # noqa: B018


def test_import_does_not_pull_in_jax():
    code = "import sys, mjx_biped; from mjx_biped import model, Verdict; sys.exit('jax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
