"""docs/results.md and the README's headline table are written from the manifest, never by hand."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from svvla.evaluation.methods import edge_default
from svvla.evaluation.report import BEGIN, END, headline_markdown, pooled, results_markdown, write_docs
from svvla.evaluation.tables import wilson

REPO = Path(__file__).resolve().parent.parent


def _suite(episodes: int, success: float, calls: float, **extra: float) -> dict:
    return {
        "episodes": episodes,
        "success": success,
        "interval95": [0, 1],
        "planner_calls": calls,
        "verifier_calls": 2 * calls,
        **extra,
    }


def test_pooling_weighs_suites_by_their_episodes() -> None:
    p = pooled({"a": _suite(10, 0.5, 4.0, steps=10.0), "b": _suite(30, 1.0, 8.0, steps=20.0)})
    assert p["episodes"] == 40 and p["success"] == pytest.approx(35 / 40)
    assert p["planner_calls"] == pytest.approx((10 * 4 + 30 * 8) / 40)
    assert p["steps"] == pytest.approx(17.5) and p["interval95"] == wilson(35, 40)
    assert pooled({"a": _suite(10, 0.5, 4.0)})["steps"] is None  # an older record without it


def test_docs_are_rewritten_between_the_markers_and_refused_without_them(tmp_path: Path) -> None:
    manifest = {
        "results": {
            "heldout": {
                "commands": ["svvla eval ..."],
                "results": {
                    "static": {
                        "base-k8": {"goal": _suite(50, 0.9, 8.0)},
                        edge_default(): {"goal": _suite(50, 0.92, 4.0)},
                        "sv-gate": {"goal": _suite(50, 0.5, 9.0)},  # not a headline row
                        "base-k3": {"goal": _suite(50, 0.96, 20.0)},
                    }
                },
            },
            "heldout-ar": {"results": {"static": {"spec-decoding": {"goal": _suite(50, 0.8, 16.0)}}}},
        }
    }
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text(f"intro\n{BEGIN}\nold table\n{END}\noutro\n")
    write_docs(tmp_path, manifest)
    readme = (tmp_path / "README.md").read_text()
    assert readme.startswith("intro\n") and readme.endswith("outro\n") and "old table" not in readme
    assert "| replan gate (default) | 92.0% | 4.0 |" in readme and "| replan every 8 | 90.0% | 8.0 |" in readme
    table = [line for line in readme.splitlines() if line.startswith("|")]
    assert len({line.count("|") for line in table}) == 1  # header, rule and rows have as many cells
    assert "base-k3" not in readme and "| sv-gate " not in readme  # the headline keeps its rows
    assert "| Spec-VLA (speculative decoding) | 80.0% | 16.0 |" in readme  # from another record
    assert "dynamic" not in readme  # no scene without a recorded row
    results = (tmp_path / "docs" / "results.md").read_text()
    assert "base-k3" in results and "| sv-gate | 50% |" in results  # docs/results.md has every row of every record
    (tmp_path / "README.md").write_text("no markers\n")
    with pytest.raises(ValueError, match="no results markers"):
        write_docs(tmp_path, manifest)


def test_the_committed_results_equal_what_the_manifest_renders() -> None:
    manifest = json.loads((REPO / "checkpoints" / "manifest.json").read_text())
    assert (REPO / "docs" / "results.md").read_text() == results_markdown(manifest)
    readme = (REPO / "README.md").read_text()
    assert f"{BEGIN}\n{headline_markdown(manifest)}{END}" in readme
