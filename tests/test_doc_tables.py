"""The tables in docs/ that quote flights are what benchmarks/doc_tables.py
flew: each block between its markers is its JSON rendered, to the byte (a
hand edit, or a JSON regenerated without its document, fails here)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import doc_tables

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", sorted(doc_tables.SECTIONS))
def test_each_table_is_its_data(name):
    doc = doc_tables.SECTIONS[name][0]
    data = json.loads((doc_tables.TABLES / f"{name}.json").read_text())
    text = doc.read_text()
    begin, end = f"<!-- table {name} -->", f"<!-- end table {name} -->"
    assert text.count(begin) == 1 and text.count(end) == 1
    written = text[text.index(begin) : text.index(end) + len(end)]
    assert written == doc_tables.render(name, data)


def test_autopilots_table_has_every_cell_and_helicopter():
    data = json.loads((doc_tables.TABLES / "autopilots.json").read_text())
    assert list(data["cells"]) == [c.label for c in doc_tables.AUTOPILOT_CELLS]
    for cell in data["cells"].values():
        assert cell["simulated_s"] == pytest.approx(100.0, abs=0.02) and cell["seed"] == 1
        assert sorted(cell["helicopters"], key=int) == [str(s) for s in range(1, 7)]
        assert all(all(v is not None for v in h["errors_m"]) for h in cell["helicopters"].values())


def documented(cell: str) -> dict[str, list[float]]:
    """One column of the autopilots table: helicopter -> its four figures."""
    data = json.loads((doc_tables.TABLES / "autopilots.json").read_text())
    return {s: h["errors_m"] for s, h in data["cells"][cell]["helicopters"].items()}
