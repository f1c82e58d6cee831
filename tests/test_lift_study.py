"""Notebook 04's study on Robosuite Lift: the same cells, trainer and label-carrying KL, through the sweep runner."""

from __future__ import annotations

import json

import pytest

from labcore.studies import policy_label as study

pytest.importorskip("robosuite")


def test_the_lift_study_runs_through_the_sweep_runner_with_its_labels_estimator_and_family_in_every_cell(tmp_path, capsys):
    from labcore.studies.lift import LABEL_STUDY_SCALES

    scale = LABEL_STUDY_SCALES["smoke"]
    kwargs = dict(scale=scale, cell_dir=tmp_path / "cells", storage=tmp_path / "store", workers=1, progress=False,
                  datasets=["heterogeneous"], experiment="ppl-lift")
    merged = study.run_study("smoke", **kwargs)
    assert merged["experiment"] == "ppl-lift" and merged["behaviour_families"] == {"Lift": study.behaviour_family("Lift")}
    cell = merged["tasks"]["Lift"]["heterogeneous"]
    assert set(cell["methods"]) == set(scale.methods)
    assert cell["data"]["restore_check_max_abs_diff"] == 0.0, "the oracle restores Lift exactly"
    levels = study.behaviour_levels("Lift")
    assert sorted(cell["data"]["success_by_policy"]) == sorted(
        f"mixture/Lift/eps={levels[k]:g}/std=0.1" + ("" if study.behaviour_family("Lift") == "mixture" else f"/{study.behaviour_family('Lift')}")
        for k in ("0.2", "0.5"))
    assert all(f"Lift/homogeneous/{m}/seed0" in merged["missing_cells"] for m in scale.methods), "the dataset not run is listed"
    ppl = json.loads(study.cell_path("smoke", "Lift", "heterogeneous", "ppl", 0, tmp_path / "cells").read_text())
    assert ppl["kl_estimator"] == "exact" and ppl["behaviour_family"] == study.behaviour_family("Lift") and "label" in ppl
    assert ppl["episodes"] == scale.eval_goals * scale.eval_seeds and ppl["protocol"]["scale"]["eval_goals"] == scale.eval_goals
    assert ppl["protocol"]["scale"]["segment_length"] == 32
    capsys.readouterr()
    again = study.run_study("smoke", **kwargs)
    assert "0 to run now" in capsys.readouterr().out and again["tasks"] == merged["tasks"]
    # the command line reaches the same grid, folder and merge through the study registry: nothing to run, same record
    from labcore.__main__ import main

    assert main(["sweep", "ppl-lift", "--profile", "smoke", "--out", str(tmp_path / "cells"), "--storage", str(tmp_path / "store"),
                 "--workers", "1", "--datasets", "heterogeneous", "--merged", str(tmp_path / "lift.json")]) == 0
    assert "0 to run now" in capsys.readouterr().out
    assert json.loads((tmp_path / "lift.json").read_text())["tasks"] == json.loads(json.dumps(merged["tasks"]))


def test_every_committed_lift_cell_is_current_and_names_its_estimator_and_family():
    """The Lift study's committed cells (``assets/results/ppl_lift/paper``) all count as done under today's protocol,
    and each method cell says which KL estimator and behaviour family made it."""
    from labcore.studies.lift import LABEL_CELL_DIR, LABEL_STUDY_SCALES

    merged = study.merge_cells("paper", LABEL_STUDY_SCALES["paper"], cell_dir=LABEL_CELL_DIR, experiment="ppl-lift")
    done = {f"Lift__{d}__{m}__seed{r['seed']}.json" for d, cell in merged.get("tasks", {}).get("Lift", {}).items()
            for m, entry in cell["methods"].items() for r in entry["per_seed"]}
    files = {p.name for p in (LABEL_CELL_DIR / "paper").glob("*.json")}
    assert files and files == done, f"stale or unplanned cell files: {sorted(files ^ done)[:5]}"
    for name in files:
        record = json.loads((LABEL_CELL_DIR / "paper" / name).read_text())
        if record["method"] != "bc":
            assert record["kl_estimator"] == study.KL_OF_METHOD.get(record["method"]) and record["behaviour_family"] == study.behaviour_family("Lift")
