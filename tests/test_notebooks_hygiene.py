"""Every committed lesson was executed top to bottom, without errors, and is small enough to commit."""

from pathlib import Path

import nbformat
import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
MAX_BYTES = 3 * 1024 * 1024


def test_there_are_notebooks():
    assert NOTEBOOKS, "no notebooks found under notebooks/"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_executed_in_order_without_errors(path):
    nb = nbformat.read(path, as_version=4)
    code_cells = [c for c in nb.cells if c.cell_type == "code"]
    counts = [c.execution_count for c in code_cells]
    assert all(isinstance(n, int) for n in counts), f"{path.name}: some code cells were never executed: {counts}"
    assert counts == list(range(1, len(counts) + 1)), f"{path.name}: cells not executed top to bottom once: {counts}"
    for i, cell in enumerate(code_cells):
        errors = [o for o in cell.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, f"{path.name}: code cell {i + 1} has an error output: {errors[0].get('ename')}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_under_three_megabytes(path):
    size = path.stat().st_size
    assert size < MAX_BYTES, f"{path.name} is {size / 1e6:.2f} MB; keep committed notebooks under 3 MB"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_a_lesson_opens_with_the_setup_check_and_ends_with_takeaway_and_exercises(path):
    nb = nbformat.read(path, as_version=4)
    first_code = next(c for c in nb.cells if c.cell_type == "code")
    assert "check_environment(" in first_code.source, f"{path.name}: the first code cell should check the environment"
    markdown = [c.source for c in nb.cells if c.cell_type == "markdown"]
    assert any("## What to take away" in s for s in markdown), f"{path.name}: no 'What to take away' section"
    assert any("## Exercises" in s for s in markdown[-3:]), f"{path.name}: no 'Exercises' section near the end"
    # the grading machinery lives in the lesson's master (notebooks/masters/), not in what a student reads
    assert not any("```otter" in s for s in markdown), f"{path.name}: Otter fences in a lesson; run `python -m labcore lessons`"
    assert not any("BEGIN TEST CONFIG" in c.source or "# BEGIN SOLUTION" in c.source for c in nb.cells), path.name


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_no_machine_paths_or_widget_stubs_in_outputs(path):
    nb = nbformat.read(path, as_version=4)
    for i, cell in enumerate(nb.cells):
        for out in cell.get("outputs", []):
            text = out.get("text", "") + "".join(v for k, v in out.get("data", {}).items() if k == "text/plain" and isinstance(v, str))
            for marker in ("/work/", "/home/", "/root/", "/tmp/", ".venv/"):
                assert marker not in text, f"{path.name}: cell {i} shows a machine path ({marker}): {text[:120]!r}"
            assert "HBox(children=" not in text, f"{path.name}: cell {i} stored a progress-bar widget stub; run headless (LAB_HEADLESS=1)"
            assert "interactive(children=" not in text, f"{path.name}: cell {i} stored sliders as text; use labcore.viz.notebook.sliders"
            assert "application/vnd.jupyter.widget-view+json" not in out.get("data", {}), f"{path.name}: cell {i} stored a widget view"
