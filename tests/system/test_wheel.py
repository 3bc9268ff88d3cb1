"""The built wheel, installed in a fresh venv, finds its scenarios and configs.

The wheel is built from a copy of the sources (``pip wheel --no-deps
--no-build-isolation --no-index``: offline, the venv's setuptools), installed
with ``--no-deps`` into a venv made with ``--without-pip``; the dependencies
(torch, zenoh, ...) come from this venv's site-packages through a ``.pth``
file, as what is under test is pvonav's own files, not downloading torch. The
installed ``pvonav`` then runs from a folder outside the repository, with no
``PYTHONPATH``, so only the installed ``shared``, ``services`` and ``deploy``
can answer.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path

import pytest

pytestmark = [pytest.mark.system, pytest.mark.packaging]

REPO = Path(__file__).resolve().parents[2]
# What the build reads; tests/ and the rest of the checkout stay out of it.
SOURCES = ("pyproject.toml", "README.md", "LICENSE", "shared", "services", "deploy")
BUILD_TIMEOUT_S = 120.0
RUN_TIMEOUT_S = 120.0  # the CLI imports torch on a loaded two-core machine

# Run in the fresh venv: where each package was imported from and what it found.
_PROBE = """
import json, sys
from importlib.resources import files

import deploy, services, shared
from services.launcher.stack import ALL_SERVICES, DEPLOY_DIR, OPTIONAL_SERVICES
from shared.scenario import SCENARIO_DIR, load_scenario, suite_scenarios
from shared.zenoh_config import ZENOH_CONFIG_DIR, ZENOH_MODES

suite = suite_scenarios()
for name in suite:
    load_scenario(name)
json.dump(
    {
        "modules": [shared.__file__, services.__file__, deploy.__file__],
        "data": [str(files("deploy")), str(SCENARIO_DIR), str(DEPLOY_DIR), str(ZENOH_CONFIG_DIR)],
        "services": [
            (DEPLOY_DIR / f"{name}.toml").is_file() for name in ALL_SERVICES + OPTIONAL_SERVICES
        ],
        "zenoh": [(ZENOH_CONFIG_DIR / f"{mode}.json5").is_file() for mode in ZENOH_MODES],
        "suite": suite,
        "crossroad": load_scenario("crossroad").source,
    },
    sys.stdout,
)
"""


@dataclass(frozen=True, slots=True, kw_only=True)
class Installed:
    """A fresh venv with the wheel installed in it."""

    python: Path
    pvonav: Path
    site_packages: Path
    cwd: Path  # outside the repository
    env: dict[str, str]


def _run(
    argv: list[str | Path], *, cwd: Path, timeout_s: float, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        [str(a) for a in argv],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    assert result.returncode == 0, (
        f"{argv} exited {result.returncode}\n"
        f"--- stdout\n{result.stdout}\n--- stderr\n{result.stderr}"
    )
    return result


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    if importlib.util.find_spec("setuptools") is None:
        pytest.skip("builds the wheel offline with this venv's setuptools, and it has none")
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    for name in SOURCES:
        if (REPO / name).is_dir():
            shutil.copytree(
                REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
            )
        elif (REPO / name).is_file():
            src.mkdir(exist_ok=True)
            shutil.copy2(REPO / name, src / name)
    dist = root / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    _run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", dist, src],
        cwd=root,
        timeout_s=BUILD_TIMEOUT_S,
    )
    (wheel,) = dist.glob("pvonav-*.whl")

    venv = root / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=root, timeout_s=BUILD_TIMEOUT_S)
    python = venv / "bin" / "python"
    _run(
        [*pip, "--python", python, "install", "--no-deps", "--no-index", "--no-compile", wheel],
        cwd=root,
        timeout_s=BUILD_TIMEOUT_S,
    )
    site_packages = Path(
        _run(
            [python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            cwd=root,
            timeout_s=BUILD_TIMEOUT_S,
        ).stdout.strip()
    )
    # The dependencies, from this venv: appended after the fresh site-packages, and its own
    # .pth files (the editable install's finder among them) are not read.
    ours = dict.fromkeys(sysconfig.get_path(kind) for kind in ("purelib", "platlib"))
    (site_packages / "_pvonav_test_dependencies.pth").write_text("".join(f"{p}\n" for p in ours))

    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    cwd = root / "elsewhere"
    cwd.mkdir()
    return Installed(
        python=python, pvonav=venv / "bin" / "pvonav", site_packages=site_packages, cwd=cwd, env=env
    )


def test_installed_package_finds_its_data(installed: Installed) -> None:
    result = _run(
        [installed.python, "-c", _PROBE],
        cwd=installed.cwd,
        env=installed.env,
        timeout_s=RUN_TIMEOUT_S,
    )
    found = json.loads(result.stdout)
    for path in found["modules"] + found["data"] + [found["crossroad"]]:
        assert Path(path).is_relative_to(installed.site_packages), path
        assert not Path(path).is_relative_to(REPO), path
    assert all(found["services"]), found["services"]
    assert all(found["zenoh"]), found["zenoh"]
    assert found["suite"] == sorted(
        f"suite/{p.stem}" for p in (REPO / "deploy" / "scenarios" / "suite").glob("*.toml")
    )


def test_installed_pvonav_runs_a_shipped_scenario(installed: Installed) -> None:
    result = _run(
        [installed.pvonav, "run", "--scenario", "crossroad"],
        cwd=installed.cwd,
        env=installed.env,
        timeout_s=RUN_TIMEOUT_S,
    )
    summary = dict(
        line.strip().split(": ", 1) for line in result.stdout.splitlines() if ": " in line
    )
    assert summary["scenario"] == "crossroad"
    assert summary["reached_goal"] in ("True", "False")
    assert int(summary["steps"]) > 0
