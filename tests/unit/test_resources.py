"""shared.resources: the shipped data found as the ``deploy`` package's files.

From a checkout (the editable install) that is the repository's ``deploy/``;
the installed wheel is tested in ``tests/system/test_wheel.py``.
"""

from __future__ import annotations

import io
import tomllib
import zipfile
from pathlib import Path

import pytest

import shared.resources
from services.launcher.stack import DEPLOY_DIR
from shared.resources import deploy_dir
from shared.scenario import SCENARIO_DIR
from shared.zenoh_config import ZENOH_CONFIG_DIR

REPO = Path(__file__).resolve().parents[2]


def test_deploy_dir_is_the_checkouts_deploy_folder() -> None:
    assert deploy_dir() == REPO / "deploy"
    assert (
        deploy_dir("scenarios", "crossroad.toml")
        == REPO / "deploy" / "scenarios" / "crossroad.toml"
    )
    assert deploy_dir("scenarios", "crossroad.toml").is_file()


def test_every_lookup_goes_through_deploy_dir() -> None:
    assert deploy_dir("scenarios") == SCENARIO_DIR
    assert deploy_dir("services") == DEPLOY_DIR
    assert deploy_dir("zenoh") == ZENOH_CONFIG_DIR


def test_package_data_covers_every_file_under_deploy() -> None:
    """A file of a kind the package-data globs leave out would be missing from the wheel."""
    with (REPO / "pyproject.toml").open("rb") as f:
        globs = tomllib.load(f)["tool"]["setuptools"]["package-data"]["deploy"]
    assert all(g.startswith("**/*.") for g in globs), globs
    shipped = {Path(g).suffix for g in globs}
    data = [
        p
        for p in (REPO / "deploy").rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix not in (".py", ".pyc")
    ]
    assert data
    assert [p for p in data if p.suffix not in shipped] == []


def test_data_outside_the_file_system_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as z:
        z.writestr("deploy/__init__.py", "")
    monkeypatch.setattr(shared.resources, "files", lambda _package: zipfile.Path(buffer, "deploy/"))
    with pytest.raises(RuntimeError, match="not on the file system"):
        deploy_dir("scenarios")
