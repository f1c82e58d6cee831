"""The arithmetic of the Meta-World DPO pipeline follows the machine, is recorded, and a cell keeps the one it was planned in."""

import pytest

from labcore.core import precision
from labcore.studies import dpo_cells as dpo_sweep


def test_the_default_is_bfloat16_exactly_where_the_cpu_has_bfloat16_units(monkeypatch):
    monkeypatch.delenv("LAB_PRECISION", raising=False)
    for units, expected in ((True, "bfloat16"), (False, "float32")):
        monkeypatch.setattr(precision, "bfloat16_units", lambda units=units: units)
        assert precision.machine_precision() == expected


def test_lab_precision_overrides_the_machine_and_a_wrong_value_is_named(monkeypatch):
    monkeypatch.setattr(precision, "bfloat16_units", lambda: False)
    monkeypatch.setenv("LAB_PRECISION", "bfloat16")
    assert precision.machine_precision() == "bfloat16"
    monkeypatch.setenv("LAB_PRECISION", "fp8")
    with pytest.raises(ValueError, match="LAB_PRECISION must be one of float32, bfloat16"):
        precision.machine_precision()


def test_the_probe_agrees_with_the_cpus_reported_flags():
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            flags = set(f.read().split())
    except OSError:
        pytest.skip("no /proc/cpuinfo here")
    assert precision.bfloat16_units() == bool(flags & {"amx_bf16", "avx512_bf16"})


def test_every_cell_records_the_arithmetic_and_a_worker_keeps_the_planners():
    from labcore.studies.dpo_pipeline import SCALES

    grid = dpo_sweep.cells("metaworld-dpo", "metaworld/bin-picking-v3", "smoke")
    assert {c.config["scale"]["precision"] for c in grid} == {SCALES["smoke"].precision}
    other = "float32" if SCALES["smoke"].precision == "bfloat16" else "bfloat16"
    planned = dpo_sweep.cells("metaworld-dpo", "metaworld/bin-picking-v3", "smoke", precision=other)
    assert dpo_sweep._cell_scale(planned[1].config).precision == other  # not the machine's choice again
    assert planned[1].key == grid[1].key and planned[1].config != grid[1].config  # the same cell name, another computation
