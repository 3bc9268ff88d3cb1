"""The layering contracts of ``[tool.importlinter]`` (pyproject.toml): kept by the code, and
able to fail.

``scripts/check`` runs ``lint-imports`` as a step of its own; these tests run the same
command, so ``pytest`` alone catches a service importing another, ``shared/`` importing a
service, anything importing the launcher, or an import cycle. The last two tests plant each
of those in a copy of the packages and watch every contract break, so that no contract is
kept because it checks nothing.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEADLINE_S = 120.0  # the graph of ~100 modules builds in well under a second
CONTRACT_NAMES = {
    "shared-imports-no-service": "shared/ imports no service",
    "services-independent": "No service imports another service (the launcher aside)",
    "launcher-imported-by-none": (
        "The launcher is the declared exception: no service or shared module imports it"
    ),
    "no-import-cycle": "No import cycle",
}


def _lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    """``lint-imports`` of the ``pyproject.toml`` in ``root``, run there (as scripts/check)."""
    executable = Path(sys.executable).with_name("lint-imports")
    assert executable.exists(), f"{executable}: missing; scripts/bootstrap installs the dev extra"
    return subprocess.run(
        [str(executable), "--no-cache", "--no-logo"],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=DEADLINE_S,
        check=False,
    )


def _contracts() -> list[dict[str, object]]:
    with (REPO / "pyproject.toml").open("rb") as f:
        contracts: list[dict[str, object]] = tomllib.load(f)["tool"]["importlinter"]["contracts"]
    return contracts


def test_the_layering_contracts_are_kept() -> None:
    result = _lint_imports(REPO)
    report = result.stdout + result.stderr
    assert result.returncode == 0, report
    for name in CONTRACT_NAMES.values():
        assert f"{name} KEPT" in report, report


def test_the_contracts_are_the_four_of_the_layering() -> None:
    assert {c["id"]: c["name"] for c in _contracts()} == CONTRACT_NAMES


def test_every_service_but_the_launcher_is_in_the_independence_contract() -> None:
    (independence,) = (c for c in _contracts() if c["id"] == "services-independent")
    services = {
        f"services.{p.name}"
        for p in (REPO / "services").iterdir()
        if (p / "__init__.py").is_file() and p.name != "launcher"
    }
    modules = independence["modules"]
    assert isinstance(modules, list)
    assert services == set(modules)


def _append(path: Path, line: str) -> None:
    path.write_text(path.read_text() + f"\n{line}\n")


def test_each_contract_breaks_on_the_import_it_forbids(tmp_path: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for package in ("shared", "services"):
        shutil.copytree(REPO / package, tmp_path / package, ignore=ignore)
    shutil.copy(REPO / "pyproject.toml", tmp_path)
    # lint-imports puts its working directory first on sys.path: the copy is what it reads.
    _append(tmp_path / "shared" / "keys.py", "import services.pvo_planner.pvo")
    _append(tmp_path / "services" / "supervisor" / "node.py", "import services.bof_estimator")
    _append(tmp_path / "services" / "router" / "node.py", "import services.launcher.cli")
    (tmp_path / "shared" / "_cycle_a.py").write_text("import shared._cycle_b\n")
    (tmp_path / "shared" / "_cycle_b.py").write_text("import shared._cycle_a\n")

    result = _lint_imports(tmp_path)
    report = result.stdout + result.stderr
    assert result.returncode != 0, report
    for name in CONTRACT_NAMES.values():
        assert f"{name} BROKEN" in report, report
    assert "shared.keys -> services.pvo_planner.pvo" in report, report
    assert "services.supervisor.node -> services.bof_estimator" in report, report
    assert "services.router.node -> services.launcher.cli" in report, report
    assert "._cycle_a -> ._cycle_b" in report or "._cycle_b -> ._cycle_a" in report, report
