"""The layers of labcore, as its folders name them, checked rather than described.

``.importlinter`` states the order (a package imports only those below it), that the toy package and the objectives
stand alone and that visualisation knows nothing of training, and that no package's modules import each other in a
cycle. import-linter follows every import, lazy ones inside functions included, and indirect chains."""

import ast
import configparser
import subprocess
import sys
from pathlib import Path

import labcore

ROOT = Path(labcore.__file__).resolve().parents[1]
CONFIG = ROOT / ".importlinter"


def _lint(config: Path, cwd: Path) -> subprocess.CompletedProcess:
    code = ("import sys; from importlinter.cli import lint_imports; "
            f"sys.exit(lint_imports(config_filename={str(config)!r}, no_cache=True, no_logo=True))")
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300,
                          env={"PYTHONPATH": str(cwd), "PATH": "/usr/bin:/bin"})


def test_the_import_contracts_hold():
    run = _lint(CONFIG, ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert "0 broken" in run.stdout


def test_the_layers_contract_catches_an_import_upwards(tmp_path):
    """The same check on a copy of labcore in which the lowest layer imports a study fails, naming the import."""
    import shutil

    shutil.copytree(ROOT / "labcore", tmp_path / "labcore", ignore=shutil.ignore_patterns("__pycache__"))
    paths = tmp_path / "labcore" / "core" / "paths.py"
    paths.write_text(paths.read_text() + "\n\ndef _upwards():\n    from labcore.studies import survey  # noqa: F401\n")
    run = _lint(CONFIG, tmp_path)
    assert run.returncode != 0 and "labcore.core.paths -> labcore.studies.survey" in run.stdout, run.stdout[-2000:]


def test_every_subpackage_has_its_place_in_the_layers():
    config = configparser.ConfigParser()
    config.read(CONFIG)
    named = {m.strip().removeprefix("labcore.") for line in config["importlinter:contract:layers"]["layers"].split("\n")
             for m in line.split("|") if m.strip()}
    packages = {p.name for p in (ROOT / "labcore").iterdir() if (p / "__init__.py").exists()} | {"__main__"}
    assert packages - named == {"toy"}, f"not in the layers contract: {sorted(packages - named - {'toy'})}"
    assert not list((ROOT / "labcore").glob("[!_]*.py")), "a module beside the packages has no layer: put it in one"


def test_no_module_uses_another_modules_private_names():
    """``from labcore.x import _name`` or ``labcore_module._name`` across modules: a private name is its module's own."""
    offences = []
    for path in (ROOT / "labcore").rglob("*.py"):
        tree = ast.parse(path.read_text())
        modules = set()  # names bound to labcore modules in this file
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("labcore"):
                for alias in node.names:
                    if alias.name.startswith("_") and not alias.name.startswith("__"):
                        offences.append(f"{path.relative_to(ROOT)}: from {node.module} import {alias.name}")
                    modules.add(alias.asname or alias.name)
            elif isinstance(node, ast.Import):
                modules |= {a.asname or a.name.split(".")[0] for a in node.names if a.name.startswith("labcore")}
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                offences.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value.id}.{node.attr}")
    assert not offences, offences


def test_the_readme_architecture_table_names_every_module_of_each_package():
    import re

    text = (ROOT / "labcore" / "README.md").read_text()
    rows = dict(re.findall(r"^\| `labcore\.(\w+)` \| ([^|]*) \|", text, re.M))
    for package in sorted(p for p in (ROOT / "labcore").iterdir() if (p / "__init__.py").exists() and p.name != "benchmarks"):
        modules = {p.stem for p in package.glob("*.py") if p.stem != "__init__"}
        listed = set(re.findall(r"`(\w+)`", rows.get(package.name, "")))
        assert modules == listed, f"labcore/README.md's row for {package.name}: missing {sorted(modules - listed)}, gone {sorted(listed - modules)}"
