"""The README's lesson times are the committed runs' own (one source: the notebooks' execution records)."""

import re

from labcore.core.paths import REPO_ROOT
from labcore.course.setup_check import recorded_minutes


def test_the_readme_states_each_lessons_recorded_time():
    rows = re.findall(r"^\| (\d\d) \| \[[^\]]+\]\(notebooks/(\S+?)\.ipynb\)[^|]*\| ([^|]+) \|$", (REPO_ROOT / "README.md").read_text(), re.M)
    lessons = sorted(p.stem for p in (REPO_ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    assert sorted(name for _, name, _ in rows) == lessons, "the README's lessons table lists every lesson once"
    for number, name, minutes in rows:
        m = recorded_minutes(REPO_ROOT / "notebooks" / f"{name}.ipynb")
        assert name.startswith(number) and minutes.strip() == ("under 1" if m < 1 else f"{m:.0f}"), (
            f"lesson {number}: the README says {minutes.strip()!r} min, its committed run took {m:.1f}")


def test_recorded_minutes_reads_a_notebooks_execution_stamps(tmp_path):
    import nbformat
    import pytest

    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_markdown_cell("x"), nbformat.v4.new_code_cell("1"), nbformat.v4.new_code_cell("2")]
    nb.cells[1].metadata["execution"] = {"iopub.execute_input": "2026-01-01T10:00:00Z", "shell.execute_reply": "2026-01-01T10:01:00Z"}
    nb.cells[2].metadata["execution"] = {"iopub.execute_input": "2026-01-01T10:01:00Z", "shell.execute_reply": "2026-01-01T10:07:30Z"}
    nbformat.write(nb, tmp_path / "lesson.ipynb")
    assert recorded_minutes(tmp_path / "lesson.ipynb") == pytest.approx(7.5)
    nb.cells[1].metadata["execution"] = {"iopub.execute_input": "2026-01-01T11:00:00Z", "shell.execute_reply": "2026-01-01T11:01:00Z"}
    nbformat.write(nb, tmp_path / "rerun.ipynb")
    with pytest.raises(ValueError, match="not those of one run"):
        recorded_minutes(tmp_path / "rerun.ipynb")
    nb.cells = nb.cells[:1]
    nbformat.write(nb, tmp_path / "bare.ipynb")
    with pytest.raises(ValueError, match="no recorded execution times"):
        recorded_minutes(tmp_path / "bare.ipynb")
