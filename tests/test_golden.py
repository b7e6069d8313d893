"""Golden tests: the env rollouts, a small sweep, training and evaluation of a tiny TAE and the ``--help`` texts
come out exactly as stored in ``tests/golden/golden.json`` (see :mod:`tests.golden` for the cases and how to
regenerate them after an intended change)."""

from __future__ import annotations

import json

import pytest

from tests import golden

STORED = golden.load()
CASES = golden.cases()
PLATFORM_MOVED = golden.platform_difference(golden.stored_platform(), golden.platform_fingerprint())


def test_every_case_is_stored():
    assert sorted(STORED) == sorted(CASES), "run `python -m tests.golden --write` after adding a case"


@pytest.mark.parametrize("name", sorted(CASES))
def test_case_matches_the_stored_value(name):
    if PLATFORM_MOVED and name not in golden.PLATFORM_FREE_CASES:
        pytest.skip(
            f"exact float digests hold only on the platform they were written on ({PLATFORM_MOVED}); on this machine "
            "write them on the commit before a change (`python -m tests.golden --write`), then compare after it"
        )
    if name not in STORED:
        pytest.fail(f"golden case {name!r} is not stored; run `python -m tests.golden --write --only '{name}'`")
    actual = json.loads(json.dumps(CASES[name]()))
    diff = golden.first_difference(STORED[name], actual)
    assert diff is None, f"golden case {name!r} changed at {diff}"


def test_platform_difference_names_what_moved():
    here = golden.platform_fingerprint()
    assert golden.platform_difference(here, here) is None
    assert "no platform" in golden.platform_difference(None, here)
    there = {**here, "cpu_flags": ["avx2"] if here["cpu_flags"] != ["avx2"] else []}
    assert golden.platform_difference(there, here).startswith("cpu_flags: ")
