"""Moving or renaming code never makes a committed result stale: every committed cell file's hash, recomputed here
from today's code, equals the hash the file carries (the files were hashed before labcore moved into subpackages;
``labcore.sweep.runner.HASHED_AS`` keeps the old names of the moved cell functions)."""

import json
from pathlib import Path

import pytest

from labcore.core.paths import RESULTS_DIR
from labcore.sweep.runner import HASHED_AS, Sweep, content_hash, hashed_name


def _ppl_study():
    from labcore.studies.policy_label import sweep_cells

    return sweep_cells("paper"), RESULTS_DIR / "ppl_study" / "paper"


def _ppl_lift():
    from labcore.studies.lift import LABEL_CELL_DIR, LABEL_STUDY_SCALES
    from labcore.studies.policy_label import sweep_cells

    return sweep_cells("paper", LABEL_STUDY_SCALES["paper"]), LABEL_CELL_DIR / "paper"


def _online(scale: str, folder: str):
    def grid():
        from labcore.studies.equal_feedback import cells

        return cells(scale), RESULTS_DIR / folder

    return grid


STUDIES = {"ppl-study": _ppl_study, "ppl-lift": _ppl_lift, "online (paper-reconstruction)": _online("paper-reconstruction", "online_study"),
           "online (paper, B-Pref)": _online("paper", "online_study_bpref")}
"""Every study with committed cell files, and the folder they are in (the history folders beside them, such as
``ppl_study/paper-one-sample-kl``, keep earlier protocols on purpose and are not current cells)."""


STALE_INPUTS = {f"data/{task}__{dataset}.json" for task, dataset in [
    ("bin-picking-v3", "homogeneous"), ("button-press-v3", "heterogeneous"), ("door-open-v3", "homogeneous"),
    ("door-open-v3", "heterogeneous"), ("sweep-into-v3", "homogeneous"), ("sweep-into-v3", "heterogeneous")]}
"""The PPL study's data cells whose hash was already out of date before the move (found by this test on the code just
before it). They were made while a data cell's config still held the whole study scale, its methods and seeds
included; since 25ccb73 it holds only what a dataset depends on, so adding a method changed their hash without
changing them. They are on-demand inputs, part of no merge: a run that needs one makes it again, and its readers stay
current when the remade record has the same fingerprint (``sweep.input_results``). Remaking one makes this test fail
until it leaves this set (drawer opening's and plate sliding's four were remade with the same fingerprints, 7ee4190 and
186c754)."""


@pytest.mark.parametrize("study", list(STUDIES))
def test_every_committed_cell_file_carries_the_hash_todays_code_computes(study):
    grid, folder = STUDIES[study]()
    sweep = Sweep(grid, folder)
    by_path = {sweep.path(c).resolve(): c for c in grid}
    files = [p for p in folder.rglob("*.json") if "artefacts" not in p.relative_to(folder).parts]
    assert files, f"no committed cell file under {folder}"
    wrong, stale_inputs = [], set()
    for path in files:
        cell = by_path.get(path.resolve())
        assert cell is not None, f"{path.relative_to(RESULTS_DIR)} is no cell of the {study} study today"
        stored = json.loads(path.read_text()).get(cell.hash_field)
        if stored == sweep.hashes[cell.key]:
            continue
        if cell.on_demand and cell.result_file in STALE_INPUTS:
            stale_inputs.add(cell.result_file)
        else:
            wrong.append(f"{path.relative_to(folder)}: file {stored}, today {sweep.hashes[cell.key]}")
    assert not wrong, f"{len(wrong)} of {len(files)} committed cells would be stale: {wrong[:3]}"
    if study == "ppl-study":
        assert stale_inputs == STALE_INPUTS, f"made current again (leave STALE_INPUTS): {sorted(STALE_INPUTS - stale_inputs)}"


def test_a_moved_cell_function_is_hashed_under_its_old_name():
    assert hashed_name("labcore.studies.equal_feedback:online_cell") == "labcore.online_study:online_cell"
    assert hashed_name("labcore.toy.mdp:f") == "labcore.toy.mdp:f", "a module that did not move keeps its name"
    config = {"seed": 1}
    assert content_hash("labcore.studies.dpo_cells:method_cell", config, []) == content_hash("labcore.dpo_sweep:method_cell", config, [])
    for new in HASHED_AS:  # every mapped module exists where the cells now import it from
        __import__(new)
