"""Golden tests: the env rollouts, a small sweep, training and evaluation of a tiny TAE and the ``--help`` texts
come out exactly as stored in ``tests/golden/golden.json`` (see :mod:`tests.golden` for the cases and how to
regenerate them after an intended change)."""

from __future__ import annotations

import json

import pytest

from tests import golden

STORED = golden.load()
CASES = golden.cases()


def test_every_case_is_stored():
    assert sorted(STORED) == sorted(CASES), "run `python -m tests.golden --write` after adding a case"


@pytest.mark.parametrize("name", sorted(CASES))
def test_case_matches_the_stored_value(name):
    if name not in STORED:
        pytest.fail(f"golden case {name!r} is not stored; run `python -m tests.golden --write --only '{name}'`")
    actual = json.loads(json.dumps(CASES[name]()))
    diff = golden.first_difference(STORED[name], actual)
    assert diff is None, f"golden case {name!r} changed at {diff}"
