"""Credentials folders (shared/trust.py): what ``pvonav keys`` writes and what loading refuses."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest

from services.launcher.cli import main
from shared.trust import IDENTITIES, load_credentials, make_credentials


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_pvonav_keys_writes_every_identity_private_to_the_owner(tmp_path: Path) -> None:
    folder = tmp_path / "creds"
    assert main(["keys", str(folder)]) == 0
    assert mode(folder) == 0o700
    assert mode(folder / "users.txt") == 0o600
    assert mode(folder / "command.key") == 0o600
    trust = json.loads((folder / "trust.json").read_text())
    assert set(trust["identities"]) == set(IDENTITIES)
    users = dict(line.split(":", 1) for line in (folder / "users.txt").read_text().split())
    for name in IDENTITIES:
        assert mode(folder / name / "secret.json") == 0o600
        creds = load_credentials(folder, name)
        assert users[name] == creds.password
    passwords = {load_credentials(folder, n).password for n in IDENTITIES}
    assert len(passwords) == len(IDENTITIES)  # no two identities share a password


def test_pvonav_keys_refuses_a_folder_that_is_not_empty(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "creds").mkdir()
    (tmp_path / "creds" / "old").write_text("x")
    assert main(["keys", str(tmp_path / "creds")]) == 2
    assert "not empty" in capsys.readouterr().err


def test_only_the_identities_asked_for(tmp_path: Path) -> None:
    folder = make_credentials(tmp_path / "c", identities=["pvo_planner", "supervisor"])
    load_credentials(folder, "pvo_planner")
    with pytest.raises(ValueError, match="holds no credentials for 'bof_estimator'"):
        load_credentials(folder, "bof_estimator")
    with pytest.raises(ValueError, match="unknown identities"):
        make_credentials(tmp_path / "d", identities=["mallory"])


def test_a_folder_others_can_read_is_refused(tmp_path: Path) -> None:
    folder = make_credentials(tmp_path / "c")
    folder.chmod(0o755)
    with pytest.raises(ValueError, match="readable by others"):
        load_credentials(folder, "pvo_planner")
    folder.chmod(0o700)
    (folder / "pvo_planner" / "secret.json").chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        load_credentials(folder, "pvo_planner")


def test_a_secret_whose_key_the_trust_file_does_not_hold_is_refused(tmp_path: Path) -> None:
    a = make_credentials(tmp_path / "a")
    b = make_credentials(tmp_path / "b")
    (a / "pvo_planner" / "secret.json").write_text((b / "pvo_planner" / "secret.json").read_text())
    with pytest.raises(ValueError, match=r"not the one .* trusts"):
        load_credentials(a, "pvo_planner")


def test_a_malformed_trust_file_is_refused_naming_it(tmp_path: Path) -> None:
    folder = make_credentials(tmp_path / "c")
    (folder / "trust.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"trust\.json: not a pvonav trust file"):
        load_credentials(folder, "observer")
    with pytest.raises(ValueError, match=r"no trust\.json"):
        load_credentials(tmp_path, "observer")


def test_a_service_without_credentials_refuses_to_start_unless_insecure(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    from services.router.node import main as router_main

    assert router_main(["--listen", "tcp/127.0.0.1:0"]) == 2
    assert "no credentials" in capfd.readouterr().err
    folder = make_credentials(tmp_path / "c")
    args = ["--credentials", str(folder), "--insecure"]
    assert router_main(args) == 2
    assert "contradict" in capfd.readouterr().err


def test_a_service_with_credentials_refuses_to_run_as_a_peer(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    from services.supervisor.node import main as supervisor_main

    folder = make_credentials(tmp_path / "c")
    args = [
        "--credentials",
        str(folder),
        "--mode",
        "peer",
        "--command-key-file",
        str(folder / "command.key"),
    ]
    assert supervisor_main(args) == 2
    assert "bypass the router's access control" in capfd.readouterr().err


def test_tools_find_the_credentials_of_a_local_up_by_its_port(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from shared.tool_bus import find_credentials
    from shared.trust import stack_credentials_dir

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    folder = make_credentials(stack_credentials_dir(7999))
    found = find_credentials(
        credentials=None, identity="operator", endpoints=("tcp/127.0.0.1:7999",)
    )
    assert found is not None and found.folder == folder and found.identity == "operator"
    other_port = ("tcp/127.0.0.1:7998",)
    assert find_credentials(credentials=None, identity="operator", endpoints=other_port) is None
    remote = ("tcp/10.1.2.3:7999",)
    assert find_credentials(credentials=None, identity="operator", endpoints=remote) is None
