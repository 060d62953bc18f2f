"""The tour notebook runs top to bottom (at its small size)."""

import os
from pathlib import Path

import jupytext
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]


def test_tour_notebook_executes(tmp_path, monkeypatch):
    monkeypatch.setenv("HJVERIFY_TOUR_SIZE", "small")
    nb = jupytext.read(ROOT / "notebooks" / "tour.py")
    client = NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    outputs = "".join(
        o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
    assert "certified false-safe rate" in outputs and "closed loop" in outputs and "shield:" in outputs
    runs = Path(os.environ.get("HJVERIFY_RUNS", tmp_path / "runs"))
    assert (runs / "tour_audit" / "report.md").exists()
    assert os.environ["HJVERIFY_TOUR_SIZE"] == "small"
