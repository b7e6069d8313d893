"""benchmarks/results/ holds only current results of the bundled checkpoints (v1's, or frozen v0's), each naming
how it was made."""

import json
import re
from pathlib import Path

import pytest

from generators.model_store import bundled_checkpoint_shas

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
FACTS = ("command", "package_version", "checkpoint_sha256", "machine", "date")
PNG_FACTS = (b"Command", b"Package version", b"Checkpoint sha256", b"Machine", b"Date")


def _json_files() -> list[Path]:
    return sorted(RESULTS.glob("*.json"))


def test_results_hold_no_rejected_candidates():
    names = [p.name for p in RESULTS.iterdir()]
    assert names, f"no results under {RESULTS}"
    assert not [n for n in names if "candidate" in n], "rejected candidates belong in git history, not the tree"


@pytest.mark.parametrize("path", _json_files(), ids=lambda p: p.name)
def test_every_result_names_its_command_version_checkpoint_machine_and_date(path):
    result = json.loads(path.read_text())
    if path.name == "soak.json":  # the soak benchmark writes these facts at its top level
        facts = {**result, "checkpoint_sha256": result["checkpoint"]["sha256"]}
    else:
        assert "provenance" in result, f"{path.name} has no provenance block; see benchmarks/README.md"
        facts = result["provenance"]
        assert set(FACTS) <= set(facts) and set(facts["basis"]) >= set(FACTS)
    assert facts["command"] and re.match(r"\d{4}-\d\d-\d\d", facts["date"])
    assert facts["package_version"] or facts.get("package_version_at_commit")
    without_tae = facts["checkpoint_sha256"] is None and "no TAE checkpoint" in facts["basis"]["checkpoint_sha256"]
    assert without_tae or facts["checkpoint_sha256"] in bundled_checkpoint_shas().values(), (
        f"{path.name} was made with another checkpoint than the bundled ones; rerun it or remove it"
    )


@pytest.mark.parametrize("path", sorted(RESULTS.glob("*.png")), ids=lambda p: p.name)
def test_every_figure_carries_its_facts_as_png_text(path):
    data = path.read_bytes()
    keys = set(re.findall(rb"tEXt([^\x00]{1,79})\x00", data))
    assert set(PNG_FACTS) <= keys, f"{path.name} lacks PNG text chunks {set(PNG_FACTS) - keys}"
