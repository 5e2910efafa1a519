"""The notebooks execute top to bottom on data the project makes (and are stored clean)."""
from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from onboard.formats import read_log

NOTEBOOKS = Path(__file__).resolve().parents[2] / "notebooks"
_spec = importlib.util.spec_from_file_location("offline_fixtures", Path(__file__).with_name("fixtures.py"))
fixtures = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = fixtures
_spec.loader.exec_module(fixtures)
toy_logs = fixtures.toy_logs


def _execute(name: str, env: dict[str, str]) -> nbformat.NotebookNode:
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        NotebookClient(notebook, timeout=300, kernel_name="python3",
                       resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return notebook


def _outputs(notebook) -> str:
    return json.dumps([c.get("outputs", []) for c in notebook.cells if c.cell_type == "code"])


def test_learning_curves_notebook_on_fixture_logs(toy_logs):
    notebook = _execute("learning_curves.ipynb", {"DCOB_LOG_DIR": str(toy_logs.directory)})
    text = _outputs(notebook)
    assert "image/png" in text and "dcob" in text and "grid3" in text


def test_learning_curves_notebook_without_logs_learns_a_demo_pair(tmp_path):
    """A fresh clone: an empty logs/ and (as committed) no notebooks/data, so a demo-toy pair is learnt."""
    notebook = _execute("learning_curves.ipynb", {"DCOB_LOG_DIR": str(tmp_path)})
    text = _outputs(notebook)
    assert f"{tmp_path} holds no run logs" in text and "image/png" in text
    assert ("30-episode `onboard demo-toy` run of dcob and grid3" in text) != ("notebooks/data" in text)
    assert "2 runs" in text or "notebooks/data" in text


def test_learning_curves_notebook_on_runs_shorter_than_last(toy_logs, tmp_path):
    """The 5-episode logs of a quick run: Fig. 14 averages what there is instead of failing."""
    for path in toy_logs.paths[::3]:
        offsets = fixtures.record_offsets(path)
        kept = [o for o, rec in zip(offsets[1:], read_log(path).records) if rec["type"] == "episode"][4]
        (tmp_path / path.name).write_bytes(path.read_bytes()[:kept])
    notebook = _execute("learning_curves.ipynb", {"DCOB_LOG_DIR": str(tmp_path)})
    text = _outputs(notebook)
    assert "run logs from LOG_DIR" in text and text.count("image/png") == 3 and "fewer than 10 episodes" in text


def test_learning_curves_notebook_on_compact_logs(toy_logs, tmp_path):
    from offline.compact import compact_logs

    compact_logs(toy_logs.paths, tmp_path)  # header and episode records only, as committed to notebooks/data/
    text = _outputs(_execute("learning_curves.ipynb", {"DCOB_LOG_DIR": str(tmp_path)}))
    assert "image/png" in text and "dcob" in text and "grid3" in text


def test_bf_allocation_notebook(tmp_path):
    notebook = _execute("bf_allocation.ipynb", {"DCOB_NB_QUICK": "1"})
    text = _outputs(notebook)
    assert "image/png" in text and "spring-damper" in text and "nearest-centre distance" in text


@pytest.mark.parametrize("path", sorted(NOTEBOOKS.glob("*.ipynb")), ids=lambda p: p.name)
def test_notebooks_are_stored_without_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    tagged = [c for c in notebook.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1 and tagged[0].cell_type == "code"  # papermill's convention: one parameter cell
    for cell in notebook.cells:
        if cell.cell_type == "code":
            assert not cell.get("outputs") and cell.get("execution_count") is None


def test_dynamics_allocation_notebook():
    notebook = _execute("dynamics_allocation.ipynb", {"DCOB_NB_SAMPLES": "3000", "DCOB_NB_UNITS": "10"})
    text = _outputs(notebook)
    assert "image/png" in text and "started with 10 units" in text and "full em" in text
