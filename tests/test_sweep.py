"""The sweep runner: hashes, resuming, retries, artefacts, and the same results in this process and on a real Ray cluster."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from labcore.sweep import check as sweep_check
from labcore.sweep.runner import Cell, Sweep, content_hash, exact_fingerprint, fingerprint_matches, resolve_hashes, result_fingerprint, run_sweep

sys.path.insert(0, str(Path(__file__).parent))
from local_ray import LocalRayCluster  # noqa: E402


def attempts(note_dir: Path) -> dict[int, int]:
    counts: dict[int, int] = {}
    for note in Path(note_dir).glob("*.attempt"):
        seed = int(note.name.split("-")[0])
        counts[seed] = counts.get(seed, 0) + 1
    return counts


def test_a_cell_hash_covers_function_config_and_inputs():
    base = content_hash("m:f", {"seed": 1}, [])
    assert base != content_hash("m:f", {"seed": 2}, []) and base != content_hash("m:g", {"seed": 1}, [])
    assert content_hash("m:f", {"a": 1, "b": 2}, []) == content_hash("m:f", {"b": 2, "a": 1}, []), "key order does not matter"
    one, two = sweep_check.cells(draws=2, n=10), sweep_check.cells(draws=2, n=11)
    assert resolve_hashes(one)["total"] != resolve_hashes(two)["total"], "a changed input changes every cell that reads it"
    with pytest.raises(ValueError, match="not earlier"):
        resolve_hashes([Cell("b", "m:f", {}, inputs=("a",)), Cell("a", "m:f", {})])
    with pytest.raises(ValueError, match="share the key"):
        resolve_hashes([Cell("a", "m:f", {}), Cell("a", "m:f", {"x": 1})])


def test_a_rerun_skips_finished_cells_and_recomputes_a_truncated_one(tmp_path):
    notes = tmp_path / "notes"
    cells = sweep_check.cells(draws=3, n=50, note_dir=str(notes))
    first = run_sweep(cells, tmp_path / "run", progress=False)
    assert first.complete and len(first.ran) == 4 and attempts(notes) == {0: 1, 1: 1, 2: 1}
    again = run_sweep(cells, tmp_path / "run", progress=False)
    assert again.ran == [] and len(again.skipped) == 4
    sweep = Sweep(cells, tmp_path / "run")
    damaged = sweep.path(sweep.by_key["draws/1"])
    damaged.write_text(damaged.read_text()[:25])
    repaired = run_sweep(cells, tmp_path / "run", progress=False)
    assert repaired.ran == ["draws/1"] and attempts(notes) == {0: 1, 1: 2, 2: 1}, "only the damaged cell is recomputed"
    assert sweep_check.merge(Sweep(cells, tmp_path / "run").records()) == sweep_check.merge(sweep.records())


def test_every_cell_runs_with_its_thread_pools_fixed_and_says_so(tmp_path):
    """Whatever the caller's settings, a cell runs with torch's threads and every BLAS/OpenMP pool at CELL_THREADS (as a
    Ray task does), its file records them, and the caller's settings come back afterwards."""
    import torch
    from threadpoolctl import threadpool_info

    from labcore.sweep.runner import CELL_THREADS

    before = torch.get_num_threads()
    cells = sweep_check.cells(draws=2, n=10)
    try:
        torch.set_num_threads(2)
        run_sweep(cells, tmp_path / "run", progress=False)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    records = Sweep(cells, tmp_path / "run").records()
    assert len(records) == len(cells)
    for record in records.values():
        assert record["sweep"]["torch_threads"] == CELL_THREADS
        pools = record["sweep"]["thread_pools"]
        assert pools and set(pools.values()) == {CELL_THREADS}, pools
        assert any(name.startswith("openmp/") for name in pools) and any(name.startswith("blas/") for name in pools)
        assert not any(k.startswith("_labcore") for k in record)
    assert {p["user_api"] for p in threadpool_info()} >= {"blas", "openmp"}


def test_a_failing_cell_is_retried_and_the_others_go_on(tmp_path):
    cells = sweep_check.cells(draws=2, n=20, note_dir=str(tmp_path / "notes"), fail_attempts=1)
    report = run_sweep(cells, tmp_path / "ok", retries=1, progress=False)
    assert report.complete and report.attempts["draws/0"] == 2 and report.attempts["total"] == 1
    cells = sweep_check.cells(draws=2, n=20, note_dir=str(tmp_path / "notes2"), fail_attempts=5)
    report = run_sweep(cells, tmp_path / "bad", retries=2, progress=False)
    assert sorted(report.failed) == ["draws/0", "draws/1"] and report.not_run == ["total"]
    assert "fails on purpose" in report.failed["draws/0"] and report.attempts["draws/0"] == 3
    assert not (tmp_path / "bad" / "cells" / "total.json").exists()
    with pytest.raises(ValueError, match="missing"):
        sweep_check.merge(Sweep(cells, tmp_path / "bad").records())
    assert not list((tmp_path / "bad").rglob("*.tmp")), "a failed cell leaves no temporary artefacts"


def test_missing_artefacts_are_remade_when_a_cell_needs_them(tmp_path):
    notes = tmp_path / "notes"
    cells = sweep_check.cells(draws=2, n=30, note_dir=str(notes))
    run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    for folder in (tmp_path / "store").iterdir():  # a fresh machine: the results were committed, the artefacts were not
        for f in folder.iterdir():
            f.unlink()
        folder.rmdir()
    assert run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False).ran == [], "nothing pending needs them"
    (tmp_path / "run" / "cells" / "total.json").unlink()
    report = run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    assert report.ran == ["draws/0", "draws/1", "total"] and attempts(notes) == {0: 2, 1: 2}


def _forget_artefacts(store: Path) -> None:
    """A fresh machine: the result files were committed, the artefacts were not."""
    for folder in store.iterdir():
        for f in folder.iterdir():
            f.unlink()
        folder.rmdir()


def test_a_remade_input_that_comes_out_the_same_leaves_its_dependants_alone(tmp_path):
    cells = sweep_check.cells(draws=2, n=30, totals=2, offset_file=str(tmp_path / "offset"))
    run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    _forget_artefacts(tmp_path / "store")
    (tmp_path / "run" / "cells" / "total__1.json").unlink()
    report = run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    assert report.ran == ["draws/0", "draws/1", "total/1"] and "total" in report.skipped


def test_a_remade_input_that_comes_out_different_makes_the_cells_computed_from_it_run_again(tmp_path, capsys):
    offset = tmp_path / "offset"
    cells = sweep_check.cells(draws=2, n=30, totals=3, offset_file=str(offset))
    run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    sweep = Sweep(cells, tmp_path / "run", tmp_path / "store")
    old_total = sweep.record("total")["total"]
    # one file from before input fingerprints existed: it is stamped with the results beside it, then judged like the rest
    legacy = sweep.path(sweep.by_key["total/2"])
    record = json.loads(legacy.read_text())
    del record["sweep"]["input_results"]
    legacy.write_text(json.dumps(record))
    _forget_artefacts(tmp_path / "store")
    (tmp_path / "run" / "cells" / "total__1.json").unlink()
    offset.write_text("1e-9")  # the draws now come out a little different, as on another CPU
    report = run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    assert report.complete and report.ran == ["draws/0", "draws/1", "total", "total/1", "total/2"] and report.skipped == []
    assert "stale" in capsys.readouterr().out
    records = Sweep(cells, tmp_path / "run", tmp_path / "store").records()
    totals = {records[k]["total"] for k in ("total", "total/1", "total/2")}
    assert len(totals) == 1 and totals != {old_total}, "every total is computed from the same, new draws"
    for key in ("total", "total/1", "total/2"):
        assert records[key]["sweep"]["input_results"] == {k: sweep.fingerprint(k) for k in ("draws/0", "draws/1")}
    assert run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False).ran == []


def test_an_input_remade_equal_in_its_first_twelve_digits_keeps_its_readers_and_a_ninth_digit_does_not(tmp_path):
    offset = tmp_path / "offset"
    cells = sweep_check.cells(draws=2, n=30, totals=3, offset_file=str(offset))
    run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    sweep = Sweep(cells, tmp_path / "run", tmp_path / "store")
    before = {k: sweep.record(k) for k in ("draws/0", "draws/1")}
    sweep.path(sweep.by_key["total/2"]).unlink()  # a missing reader, so that the draws are made again
    _forget_artefacts(tmp_path / "store")
    offset.write_text("1e-15")  # the last bits change, as a sum taken in another order would change them
    report = run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    after = {k: sweep.record(k) for k in ("draws/0", "draws/1")}
    assert all(after[k]["mean"] != before[k]["mean"] for k in after), "the remade draws differ in their last bits"
    assert all(result_fingerprint(after[k]) == result_fingerprint(before[k]) for k in after)
    assert not fingerprint_matches(exact_fingerprint(before["draws/0"]), after["draws/0"]), "an exact stamp would not vouch for them"
    assert report.complete and report.ran == ["draws/0", "draws/1", "total/2"], "the stored readers stay current"
    offset.write_text("1e-9")  # a change in the ninth digit is a different result
    _forget_artefacts(tmp_path / "store")
    sweep.path(sweep.by_key["total/2"]).unlink()
    assert run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False).ran == ["draws/0", "draws/1", "total", "total/1", "total/2"]


def test_restamp_writes_exact_stamps_as_rounded_ones_of_the_same_records_and_a_real_difference_stays_stale(tmp_path):
    cells = sweep_check.cells(draws=2, n=30, totals=4)
    run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    sweep = Sweep(cells, tmp_path / "run", tmp_path / "store")
    now = {k: sweep.record(k) for k in ("draws/0", "draws/1")}
    last_bit = {k: dict(v, mean=v["mean"] * (1 + 2.0 ** -52)) for k, v in now.items()}  # an earlier run, one bit off
    other = {k: dict(v, mean=v["mean"] + 1e-6) for k, v in now.items()}  # an earlier run that really differed
    unknown = {k: dict(v, mean=v["mean"] * (1 + 2.0 ** -51)) for k, v in now.items()}  # one nobody kept
    for key, stamps in (("total", now), ("total/1", last_bit), ("total/2", other), ("total/3", unknown)):
        path = sweep.path(sweep.by_key[key])
        record = json.loads(path.read_text())
        record["sweep"]["input_results"] = {k: exact_fingerprint(v) for k, v in stamps.items()}
        path.write_text(json.dumps(record))
    assert sweep.record("total") is not None and all(sweep.record(k) is None for k in ("total/1", "total/2", "total/3"))
    changed = sweep.restamp({k: [last_bit[k], other[k]] for k in now})
    assert changed == ["total", "total/1", "total/2"], "a stamp naming a record nobody kept is left as it is"
    assert sweep.record("total") is not None and sweep.record("total/1") is not None, "the last bit no longer counts"
    assert sweep.record("total/2") is None and sweep.record("total/3") is None, "a real difference, or an unknown one, is still stale"
    assert json.loads(sweep.path(sweep.by_key["total"]).read_text())["sweep"]["input_results"] == {k: result_fingerprint(v) for k, v in now.items()}
    assert sweep.restamp() == [], "a second pass changes nothing"
    # an input file whose cell hash has changed since still vouches for the content its readers' stamps name
    draw = sweep.path(sweep.by_key["draws/0"])
    record = json.loads(draw.read_text())
    total4 = sweep.path(sweep.by_key["total/3"])
    reader = json.loads(total4.read_text())
    reader["sweep"]["input_results"] = {"draws/0": exact_fingerprint(record), "draws/1": result_fingerprint(now["draws/1"])}
    total4.write_text(json.dumps(reader))
    draw.write_text(json.dumps(dict(record, cell_hash="from-an-earlier-config")))
    assert sweep.restamp() == ["total/3"]
    assert json.loads(total4.read_text())["sweep"]["input_results"]["draws/0"] == result_fingerprint(record)


def test_a_stale_result_is_not_merged_and_a_stranger_artefact_folder_is_not_used(tmp_path):
    offset = tmp_path / "offset"
    cells = sweep_check.cells(draws=1, n=10, totals=2, offset_file=str(offset))
    run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    sweep = Sweep(cells, tmp_path / "run", tmp_path / "store")
    assert result_fingerprint(sweep.record("draws/0")) == sweep.fingerprint("draws/0")
    draw = sweep.path(sweep.by_key["draws/0"])
    record = json.loads(draw.read_text())
    record["mean"] += 1.0  # as if the draw had been made again differently and the run stopped before the totals
    draw.write_text(json.dumps(record))
    assert sweep.record("total") is None and sweep.stale("total"), "a total computed from the old draw is not current"
    assert set(Sweep(cells, tmp_path / "run").records()) == {"draws/0"}
    record["sweep"]["seconds"] = 123.0  # timings and bookkeeping are not part of a result
    assert result_fingerprint(record) == result_fingerprint(dict(record, sweep={}))
    assert not sweep.artefacts_present(sweep.by_key["draws/0"]), "the folder was made with the old result"
    report = run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    assert report.ran == ["draws/0", "total", "total/1"]


def test_legacy_or_damaged_inputs_remade_differently_still_send_their_readers_back(tmp_path):
    offset = tmp_path / "offset"
    cells = sweep_check.cells(draws=2, n=20, totals=2, offset_file=str(offset))
    run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    sweep = Sweep(cells, tmp_path / "run", tmp_path / "store")
    legacy = sweep.path(sweep.by_key["total"])  # a reader from before fingerprints, without any "sweep" field
    record = json.loads(legacy.read_text())
    del record["sweep"]
    legacy.write_text(json.dumps(record))
    damaged = sweep.path(sweep.by_key["draws/1"])  # and an input whose file is damaged
    damaged.write_text(damaged.read_text()[:30])
    (tmp_path / "run" / "cells" / "draws__0.json").unlink()
    _forget_artefacts(tmp_path / "store")
    offset.write_text("1e-9")
    stamped = sweep.adopt_unstamped()
    assert stamped == [], "a reader of a missing input is not stamped with a guess"
    report = run_sweep(cells, tmp_path / "run", tmp_path / "store", progress=False)
    assert report.complete and report.ran == ["draws/0", "draws/1", "total", "total/1"]
    records = Sweep(cells, tmp_path / "run").records()
    assert records["total"]["total"] == records["total/1"]["total"]


def test_a_stale_input_makes_what_reads_it_stale_too(tmp_path):
    cells = sweep_check.cells(draws=1, n=10) + [Cell("report", "labcore.sweep.check:total_cell", {"of": "total"}, inputs=("total",))]
    sweep = Sweep(cells, tmp_path / "run")
    run_sweep(cells[:2], tmp_path / "run", progress=False)
    report_file = sweep.path(sweep.by_key["report"])
    report_file.parent.mkdir(parents=True, exist_ok=True)
    report_file.write_text(json.dumps({"cell_hash": sweep.hashes["report"], "value": 1.0,
                                       "sweep": {"input_results": {"total": sweep.fingerprint("total")}}}))
    assert sweep.record("report") is not None
    draw = sweep.path(sweep.by_key["draws/0"])
    record = json.loads(draw.read_text())
    record["mean"] += 1.0
    draw.write_text(json.dumps(record))
    assert sweep.stale("total") and sweep.stale("report"), "the report read a total that was computed from the old draw"


@pytest.fixture(scope="session")
def ray_cluster():
    pytest.importorskip("ray")
    cluster = LocalRayCluster()
    try:
        yield cluster
    finally:
        left = cluster.stop()
        assert left == [], f"Ray processes left running: {left}"


def test_the_local_cluster_runs_on_loopback_addresses_only(ray_cluster):
    from labcore.sweep.runner import ray_module

    ray = ray_module()
    ray.init(address=ray_cluster.address, log_to_driver=False, configure_logging=False)
    try:
        addresses = sorted(n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"])
    finally:
        ray.shutdown()
    assert addresses == ["127.0.0.2", "127.0.0.3"]


def test_a_sweep_on_ray_gives_the_same_results_as_in_process(ray_cluster, tmp_path):
    cells = sweep_check.cells(draws=4, n=500)
    here = run_sweep(cells, tmp_path / "here", progress=False)
    there = run_sweep(cells, tmp_path / "there", ray_address=ray_cluster.address, progress=False)
    assert here.complete and there.complete
    assert sweep_check.merge(Sweep(cells, tmp_path / "here").records()) == sweep_check.merge(Sweep(cells, tmp_path / "there").records())


def test_on_ray_too_cells_computed_from_an_input_that_came_out_different_run_again(ray_cluster, tmp_path):
    offset = tmp_path / "offset"
    cells = sweep_check.cells(draws=2, n=30, totals=2, offset_file=str(offset))
    run_sweep(cells, tmp_path / "run", tmp_path / "store", ray_address=ray_cluster.address, progress=False)
    _forget_artefacts(tmp_path / "store")
    (tmp_path / "run" / "cells" / "total__1.json").unlink()
    offset.write_text("1e-9")
    report = run_sweep(cells, tmp_path / "run", tmp_path / "store", ray_address=ray_cluster.address, progress=False)
    assert report.complete and sorted(report.ran) == ["draws/0", "draws/1", "total", "total/1"] and report.skipped == []
    records = Sweep(cells, tmp_path / "run").records()
    assert records["total"]["total"] == records["total/1"]["total"]


@pytest.fixture(scope="module")
def dpo_cells_here(tmp_path_factory):
    """The Meta-World DPO pipeline (BC, rollouts, DPO, both DPOPs, RLHF, evaluation) as smoke cells in bfloat16, run
    once in this process for the two tests below: whatever the machine chose (the precision check examines a bfloat16
    sweep), with torch's threads at 2 outside the cells (what an in-process run has on a 2-core machine: the cells
    must not depend on it)."""
    import torch

    from labcore.studies import dpo_cells as dpo_sweep

    folder = tmp_path_factory.mktemp("dpo-here")
    cells = dpo_sweep.cells("metaworld-dpo", "metaworld/bin-picking-v3", "smoke", precision="bfloat16")
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert run_sweep(cells, folder / "run", workers=1, progress=False).complete
    finally:
        torch.set_num_threads(before)
    merged = dpo_sweep.merge("metaworld-dpo", "metaworld/bin-picking-v3", "smoke", 0, Sweep(cells, folder / "run").records(), "bfloat16")
    return cells, folder / "run", merged


def _untimed(record):
    return {k: v for k, v in record.items() if k not in ("timings_s", "total_s")}


def test_the_metaworld_dpo_sweep_on_ray_equals_the_in_process_run(ray_cluster, dpo_cells_here, tmp_path):
    """The whole Meta-World DPO pipeline number for number, in this process with all its threads and on a two-node
    cluster with one CPU a task."""
    from labcore.studies import dpo_cells as dpo_sweep

    cells, _, here = dpo_cells_here
    assert run_sweep(cells, tmp_path / "there", tmp_path / "there-store", ray_address=ray_cluster.address, progress=False).complete
    there = dpo_sweep.merge("metaworld-dpo", "metaworld/bin-picking-v3", "smoke", 0, Sweep(cells, tmp_path / "there").records(), "bfloat16")
    assert _untimed(here) == _untimed(there)
    assert here["scale"]["precision"] == "bfloat16"


def test_the_ppl_study_on_ray_equals_the_in_process_run(ray_cluster, tmp_path):
    from labcore.studies import policy_label as study

    scale = study.SCALES["smoke"]
    kwargs = dict(progress=False, scale=scale, methods=("bc",))  # data and BC cells: the artefacts travel between nodes
    here = study.run_study("smoke", workers=1, cell_dir=tmp_path / "here", storage=tmp_path / "here-store", **kwargs)
    there = study.run_study("smoke", cell_dir=tmp_path / "there", storage=tmp_path / "there-store", ray_address=ray_cluster.address, **kwargs)

    def untimed(merged):
        for task in merged["tasks"].values():
            for cell in task.values():
                cell["data"] = {k: v for k, v in cell["data"].items() if not k.endswith("_s")}
                for entry in cell["methods"].values():
                    for r in entry["per_seed"]:
                        r.pop("timings_s")
        return merged
    assert here["cells_done"] == there["cells_done"] == 2
    assert untimed(here) == untimed(there), "bit for bit the same cells, in this process and on two Ray nodes"


DRIVER = textwrap.dedent("""
    import sys
    from labcore.sweep import check as sweep_check
    from labcore.sweep.runner import run_sweep
    out, notes, address, sleep_s = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    report = run_sweep(sweep_check.cells(draws=4, n=100, sleep_s=sleep_s, note_dir=notes), out, ray_address=address, retries=1,
                       progress=False)
    sys.exit(0 if report.complete else 1)
""")


def _driver(tmp_path: Path, address: str, sleep_s: float) -> subprocess.Popen:
    from labcore.sweep.runner import RAY_ENV

    env = dict(os.environ, **RAY_ENV)
    return subprocess.Popen([sys.executable, "-c", DRIVER, str(tmp_path / "run"), str(tmp_path / "notes"), address, str(sleep_s)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def test_a_killed_worker_is_retried_and_no_finished_cell_is_lost(ray_cluster, tmp_path):
    driver = _driver(tmp_path, ray_cluster.address, 4.0)
    notes = tmp_path / "notes"
    _wait_for(lambda: list(notes.glob("0-0-*.attempt")) if notes.exists() else False, 90, "draw 0 to start")
    victim = int(next(notes.glob("0-0-*.attempt")).read_text())
    os.kill(victim, signal.SIGKILL)
    output, _ = driver.communicate(timeout=180)
    assert driver.returncode == 0, output
    counts = attempts(notes)
    assert counts[0] == 2 and all(counts[k] == 1 for k in (1, 2, 3)), f"only the killed cell ran again: {counts}"
    cells = sweep_check.cells(draws=4, n=100, sleep_s=4.0, note_dir=str(notes))
    records = Sweep(cells, tmp_path / "run").records()
    assert len(records) == 5 and records["draws/0"]["sweep"]["attempts"] == 1, "Ray's own retry is inside one attempt of the driver"
    assert sweep_check.merge(records) == sweep_check.merge(_fresh(tmp_path)), "the same numbers as an undisturbed run"


def _fresh(tmp_path: Path) -> dict:
    cells = sweep_check.cells(draws=4, n=100)
    run_sweep(cells, tmp_path / "fresh", progress=False)
    return Sweep(cells, tmp_path / "fresh").records()


def test_a_killed_driver_leaves_no_partial_file_and_a_rerun_computes_only_what_is_missing(ray_cluster, tmp_path):
    driver = _driver(tmp_path, ray_cluster.address, 3.0)
    cells_dir = tmp_path / "run" / "cells"
    _wait_for(lambda: cells_dir.exists() and len(list(cells_dir.glob("draws__*.json"))) >= 2, 120, "two finished cells")
    driver.kill()
    driver.wait(timeout=30)
    finished = sorted(p.name for p in cells_dir.glob("*.json"))
    assert not list(cells_dir.glob(".*.tmp")), "no half-written result file"
    # the dead driver's running tasks are ended by Ray; wait until none is left computing before the rerun
    _wait_for(lambda: not any("execute_cell" in c for c in ray_cluster.own_processes().values()), 60, "the dead driver's tasks to end")
    before = attempts(tmp_path / "notes")
    notes = tmp_path / "notes"
    report = run_sweep(sweep_check.cells(draws=4, n=100, sleep_s=3.0, note_dir=str(notes)), tmp_path / "run", progress=False)
    assert report.complete and len(report.skipped) == len(finished)
    after = attempts(notes)
    done_seeds = [int(name.split("__")[1].split(".")[0]) for name in finished if name.startswith("draws__")]
    assert all(after[s] == before[s] for s in done_seeds), "finished cells are not recomputed"
    assert sorted(report.ran) == sorted([f"draws/{s}" for s in range(4) if s not in done_seeds] + ["total"])


def test_the_sweep_command_runs_resumes_and_writes_the_merge(tmp_path, capsys):
    from labcore.__main__ import main

    args = ["sweep", "check", "--out", str(tmp_path / "run"), "--draws", "3", "--merged", str(tmp_path / "check.json")]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "3 draws" in first and "4 to run in this process" in first
    assert main(args) == 0
    assert "4 already done (skipped), 0 to run" in capsys.readouterr().out
    merged = json.loads((tmp_path / "check.json").read_text())
    assert len(merged["draws"]) == 3 and merged["command"].startswith("python -m labcore sweep check")
    cells = sweep_check.cells(draws=3)
    assert merged["total"] == sweep_check.merge(Sweep(cells, tmp_path / "run").records())["total"]


def test_episodes_saved_as_arrays_come_back_exactly(tmp_path):
    import numpy as np

    from labcore.sim.episode_arrays import load_episodes, save_episodes
    from labcore.sim.rollouts import PolicySpec, collection_jobs, run_jobs

    episodes = run_jobs(collection_jobs("metaworld/door-open-v3", 2, 3, max_episode_steps=20), [PolicySpec("mixture", 0.1, epsilon=0.3)], 1,
                        "episodes", False)
    for i, ep in enumerate(episodes):
        ep.episode_id = i
    save_episodes(episodes, tmp_path)
    back = load_episodes(tmp_path)
    for a, b in zip(episodes, back, strict=True):
        for field in ("observations", "actions", "sampled_actions", "action_mean", "action_std", "log_prob", "rewards", "success"):
            x, y = getattr(a, field), getattr(b, field)
            assert x.dtype == y.dtype and np.array_equal(x, y), field
        assert (a.policy_id, a.job, a.episode_id) == (b.policy_id, b.job, b.episode_id)


def test_the_dpo_pipeline_as_cells_gives_the_pipelines_record(dpo_cells_here):
    from labcore.studies.dpo_pipeline import reproduce_metaworld_dpo

    from labcore.sweep.runner import CELL_THREADS, cell_threads

    with cell_threads(CELL_THREADS):  # the threads a cell runs with
        whole = json.loads(json.dumps(reproduce_metaworld_dpo("bin-picking-v3", "smoke", workers=1, progress=False, precision="bfloat16")))
    _, run, merged = dpo_cells_here
    assert merged["scale"]["precision"] == whole["scale"]["precision"] == "bfloat16"
    assert _untimed(merged) == _untimed(whole), "the same numbers, cell by cell or in one pipeline"
    assert set(merged["timings_s"]) == set(whole["timings_s"])
    # the precision check retrains DPO and both DPOPs in float32 from this sweep's own reference and pairs
    from labcore.benchmarks.precision_check import compare

    check = compare("bin-picking-v3", str(run), profile="smoke", progress=False)
    assert set(check["methods"]) == {"dpo", "dpop_outside", "dpop_inside"}
    for name, row in check["methods"].items():
        assert row["bfloat16"]["success_rate"] == merged["methods"][name]["success_rate"]
        assert row["difference"] == row["bfloat16"]["success_rate"] - row["float32"]["success_rate"]
        assert row["difference_ci95"][0] <= row["difference"] <= row["difference_ci95"][1]
        assert row["float32"]["episodes"] == row["bfloat16"]["episodes"] == 5
    assert (run / "artefacts").is_dir() and len(list((run / "artefacts").glob("*/dpo.pt"))) == 1


def test_the_sweep_command_looks_every_study_up_in_one_registry(tmp_path):
    """One interface: each study plans its grid, picks what runs and merges through the same three functions; the
    command line's choices are the registry's names, and an unknown name is refused with the list."""
    from labcore.__main__ import build_parser
    from labcore.studies.registry import STUDIES, Selection, study

    for name in STUDIES:
        args = build_parser().parse_args(["sweep", name, "--out", str(tmp_path)])
        assert args.study == name
        selection = Selection(tasks=("bin-picking-v3",) if name == "metaworld-dpo" else None)
        cells = study(name).cells("smoke", selection)
        sweep = Sweep(cells, study(name).folder(tmp_path, "smoke"))  # keys unique, inputs first
        chosen = study(name).to_run(sweep, selection)
        assert cells and chosen and {c.key for c in chosen} <= set(sweep.by_key), name
    with pytest.raises(SystemExit):
        build_parser().parse_args(["sweep", "no-such-study", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="available: ppl-study, ppl-lift"):
        study("no-such-study")
