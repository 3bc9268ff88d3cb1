"""``pvonav up``'s arguments: each mistake is refused before anything starts, in one line, exit 2.

Every case runs ``main`` in this process and must return before a router or a
service would start (``--out`` is never created); the stack file's own
problems come as its list, one per line.
"""

from __future__ import annotations

import socket
import textwrap
from pathlib import Path

import pytest

from services.launcher.cli import main
from shared.auth import new_key_file

SPLIT = """
schema_version = 1
name = "apart"
scenario = "occlusion"
[hosts.a]
listen = ["tcp/203.0.113.7:7447"]
[hosts.b]
connect = ["tcp/203.0.113.7:7447"]
[services.supervisor]
host = "a"
[services.sensor_sim]
host = "b"
[services.planner]
host = "b"
"""


def refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], *args: str, one_line: bool = True
) -> str:
    """``pvonav up ARGS --out DIR``: exit status 2, nothing made, nothing on stdout; stderr."""
    out = tmp_path / "out"
    assert main(["up", *args, "--out", str(out)]) == 2
    assert not out.exists(), "refused after it started"
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("pvonav up: "), captured.err
    if one_line:
        assert captured.err.count("\n") == 1, captured.err
    return captured.err


def stack_file(tmp_path: Path, text: str) -> str:
    path = tmp_path / "stack.toml"
    path.write_text(textwrap.dedent(text))
    return str(path)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--stack", "robot_and_laptop"], "spans 2 hosts"),
        (["--stack", "robot_and_laptop", "--only", "planner,supervisor"], "one host's part"),
        (["--stack", "robot_and_laptop", "--only", "planner", "--only", "robot"], "one host"),
        (["--stack", "robot_and_laptop", "--only", "teleporter"], "'teleporter' is not a service"),
        (["--stack", "robot_and_laptop", "--only", ","], "--only: give a host or services"),
        (["--stack", "robot_and_laptop", "--only", "ros2_bridge"], "'ros2_bridge' is not in"),
        (
            ["--stack", "robot_and_laptop", "--only", "robot"],
            "cannot listen on tcp/192.168.1.10:7447: 192.168.1.10 is not an address",
        ),
        (
            ["--stack", "robot_and_laptop", "--with", "ros2_bridge", "--only", "laptop"],
            "name the bridge's host there",
        ),
        ([], "give --scenario"),
        (["--scenario", "occlusion", "--connect", "nonsense"], "--connect 'nonsense'"),
        (["--scenario", "occlusion", "--listen", "tcp/0.0.0.0:0"], "the port must be in"),
        (["--scenario", "occlusion", "--listen", "tcp/203.0.113.7:7447"], "not an address"),
        (["--scenario", "occlusion", "--port", "70000"], "--port 70000"),
        (["--scenario", "occlusion", "--timeout-s", "-1"], "--timeout-s -1.0: must be > 0"),
        (["--scenario", "occlusion", "--robot", "a/b"], "single chunk"),
        (["--scenario", "occlusion", "--prefix", "a//b"], "--robot/--prefix"),
    ],
)
def test_a_wrong_argument_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], words: str
) -> None:
    err = refused(tmp_path, capsys, *args)
    assert words in err, err


def test_a_missing_unreadable_or_bad_command_key_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "missing.key"
    err = refused(tmp_path, capsys, "--scenario", "occlusion", "--command-key-file", str(missing))
    assert f"--command-key-file refused: {missing}" in err
    bad = tmp_path / "bad.key"
    bad.write_text("not hex\n")
    err = refused(tmp_path, capsys, "--scenario", "occlusion", "--command-key-file", str(bad))
    assert "cannot read a hex command key" in err
    short = tmp_path / "short.key"
    short.write_text("00ff\n")
    err = refused(tmp_path, capsys, "--scenario", "occlusion", "--command-key-file", str(short))
    assert "at least 16 bytes" in err
    folder = tmp_path / "a_folder.key"
    folder.mkdir()
    err = refused(tmp_path, capsys, "--scenario", "occlusion", "--command-key-file", str(folder))
    assert "cannot read a hex command key" in err


def test_a_stack_s_key_file_is_checked_too(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = stack_file(
        tmp_path,
        """
        schema_version = 1
        name = "keyed"
        command_key_file = "nowhere.key"
        [services.planner]
        """,
    )
    err = refused(tmp_path, capsys, "--stack", path, "--scenario", "occlusion")
    assert f"command_key_file of {path} refused" in err


def test_a_supervisor_and_a_robot_side_apart_need_one_key_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = stack_file(tmp_path, SPLIT)
    err = refused(tmp_path, capsys, "--stack", path, "--only", "b")
    assert "supervisor on a, sensor_sim on b share the command key" in err
    assert "--command-key-file" in err
    # With the key given, that check passes: the next one (the address) refuses.
    key = tmp_path / "command.key"
    new_key_file(key)
    err = refused(tmp_path, capsys, "--stack", path, "--only", "a", "--command-key-file", str(key))
    assert "cannot listen on tcp/203.0.113.7:7447" in err


def test_joining_instead_drops_the_stack_s_listen(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = stack_file(tmp_path, SPLIT)
    key = tmp_path / "command.key"
    new_key_file(key)
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        # --connect alone: host a's listen (not on this machine) is not used, so the
        # refusal is the loopback port, held here.
        err = refused(
            tmp_path, capsys, "--stack", path, "--only", "a", "--command-key-file", str(key),
            "--connect", "tcp/127.0.0.1:7999", "--port", str(port),
        )  # fmt: skip
        assert err == f"pvonav up: port {port} is in use (use --port)\n"
        err = refused(
            tmp_path, capsys, "--scenario", "occlusion", "--listen", f"tcp/0.0.0.0:{port}",
            "--port", str(port),
        )  # fmt: skip
        assert f"cannot listen on tcp/0.0.0.0:{port}: port {port} is in use" in err


def test_a_bad_stack_file_lists_its_problems(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = stack_file(
        tmp_path,
        """
        schema_version = 1
        name = "bad"
        [services.planner.parameters]
        max_grid_age_s = -1.0
        [services.teleporter]
        """,
    )
    err = refused(tmp_path, capsys, "--stack", path, "--scenario", "occlusion", one_line=False)
    lines = err.splitlines()
    assert lines[0] == "pvonav up: stack file refused:"
    assert len(lines) == 3, err
    assert lines[1].startswith(f"{path}: services.planner.parameters.max_grid_age_s = -1.0: ")
    assert lines[2].startswith(f'{path}: services.teleporter = "teleporter": not a service')
    err = refused(tmp_path, capsys, "--stack", str(tmp_path / "nope.toml"), one_line=False)
    assert "no such stack file" in err


def test_help_tells_the_timeout_default_and_the_new_options(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["up", "--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "default: 300 s where this part runs the simulator; without it, no limit" in text
    for option in ("--stack", "--only", "--connect", "--listen", "--command-key-file"):
        assert option in text
    assert "planner, estimator, supervisor, sensor_sim, ros2_bridge" in text
