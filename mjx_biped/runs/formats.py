"""Format versions of the files the project writes, so a file from another version (or of another kind) is
named as such instead of failing somewhere inside a reader.

Every file carries a tag ``"<kind>/<version>"``: ``config.json`` under the key
``"format"`` (its kind is the config class, ``RunConfig`` for ``anneal`` runs and
``OnlineConfig`` for online runs, its version the class's ``VERSION``: it versions
the whole run directory, its checkpoints' layout included), and the ``.npz``
files users hand to other commands (``buffer.npz`` for ``retrain``,
``trajectory.npz`` for ``video``) under the array ``format`` (``VERSIONS``).
Raise a version whenever its layout changes.
"""

from __future__ import annotations

import csv
import zipfile
import zlib

from mjx_biped.runs.fields import ConfigError

KEY = "format"
# What numpy's, json's and csv's readers raise on a damaged file (truncated, flipped bytes, not of its type);
# zipfile raises NotImplementedError / RuntimeError for flag bits that a flipped byte sets (found by hypothesis).
DAMAGED = (OSError, ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile, zlib.error, csv.Error,
           NotImplementedError, RuntimeError)
VERSIONS = {"buffer": 1, "trajectory": 1}


def tag(kind: str, version: int | None = None) -> str:
    """The tag a file of ``kind`` is written with (``version`` default: ``VERSIONS[kind]``)."""
    return f"{kind}/{VERSIONS[kind] if version is None else version}"


def check_npz(f, kind: str, path: object) -> None:
    """``check`` of an open ``.npz`` (``np.load``) written with ``tag(kind)`` under ``KEY``."""
    check(f[KEY][()] if KEY in f else None, kind, path)


def check(found: object, kind: str, path: object, version: int | None = None) -> None:
    """Refuses (``ConfigError``, one line naming ``path``) a file whose tag ``found`` is not ``tag(kind, version)``.

    ``found`` is None for a file without a tag: one written before versions were written, by an older version.
    """
    want = tag(kind, version)
    if found == want:
        return
    if found is None:
        raise ConfigError(f"{path} has no format version: it was written by an older version of mjx_biped "
                          f"(this version reads {want}); make it again with this version")
    found_kind, _, version = str(found).partition("/")
    if found_kind != kind:
        raise ConfigError(f"{path} is a {found_kind} file (format {found}), not a {kind} file")
    raise ConfigError(f"{path} has format {found}; this version of mjx_biped reads {want} "
                      f"({'a newer' if version.isdigit() and int(version) > int(want.rpartition('/')[2]) else 'an older'} "
                      "version wrote it)")
