"""``rtdom credentials init|path`` and what the clients say without a usable users file."""

from __future__ import annotations

import os
import stat
import uuid
from pathlib import Path

import pytest

from rtdom.cli import main
from rtdom.config import load
from rtdom.runtime.identity import ProcessRole, claim
from rtdom.transport.auth import USERS_FILE, DeploymentUsers, runtime_dir
from rtdom.transport.session import free_tcp_port


def _config(tmp_path: Path, *, credentials_dir: str | None) -> Path:
    robot = f"cr{os.getpid()}{uuid.uuid4().hex[:6]}"
    lines = [f'robot = "{robot}"', "[zenoh]", f"hub_port = {free_tcp_port()}"]
    if credentials_dir is not None:
        lines.append(f'credentials_dir = "{credentials_dir}"')
    path = tmp_path / "c.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_init_makes_a_private_users_file_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "etc" / "rtdom"
    cfg = _config(tmp_path, credentials_dir=str(folder))
    assert main(["credentials", "path", "--config", str(cfg)]) == 0
    assert capsys.readouterr().out.strip() == str(folder / USERS_FILE)

    assert main(["credentials", "init", "--config", str(cfg)]) == 0
    assert f"wrote {folder / USERS_FILE}" in capsys.readouterr().out
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert stat.S_IMODE((folder / USERS_FILE).stat().st_mode) == 0o600
    first = DeploymentUsers.load(folder / USERS_FILE)

    assert main(["credentials", "init", "--config", str(cfg)]) == 1  # never silently replaced
    assert "exists already; --force" in capsys.readouterr().err
    assert DeploymentUsers.load(folder / USERS_FILE).passwords == first.passwords

    with claim(load(cfg), ProcessRole.DAEMON):  # not while the deployment runs
        assert main(["credentials", "init", "--force", "--config", str(cfg)]) == 1
        assert "stop it before replacing its users" in capsys.readouterr().err
    assert main(["credentials", "init", "--force", "--config", str(cfg)]) == 0
    assert DeploymentUsers.load(folder / USERS_FILE).passwords != first.passwords


def _status(cfg: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    rc = main(["status", "--config", str(cfg), "--request-timeout", "0.5"])
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err  # one line, whatever went wrong
    return rc, err


def test_clients_say_in_one_line_why_they_cannot_ask(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # No deployment of this robot ever started here: clients do not make a users file.
    auto = _config(tmp_path, credentials_dir=None)
    rc, err = _status(auto, capsys)
    assert rc == 3 and "no deployment of this robot has started here" in err
    assert not runtime_dir(load(auto).robot, create=False).exists()  # nothing was made
    # The robot PC's folder, not made yet.
    missing = _config(tmp_path, credentials_dir=str(tmp_path / "none"))
    rc, err = _status(missing, capsys)
    assert rc == 3 and "rtdom credentials init" in err
    # A users file others can read is refused, as ssh refuses such a key.
    folder = tmp_path / "open"
    cfg = _config(tmp_path, credentials_dir=str(folder))
    assert main(["credentials", "init", "--config", str(cfg)]) == 0
    os.chmod(folder / USERS_FILE, 0o644)
    rc, err = _status(cfg, capsys)
    assert rc == 2 and "chmod 600" in err
    # Usable users, but no daemon: the timeout says there is no link at all.
    os.chmod(folder / USERS_FILE, 0o600)
    rc, err = _status(cfg, capsys)
    assert rc == 3 and "nothing answers there" in err and "no Zenoh link" in err
