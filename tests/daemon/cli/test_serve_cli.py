"""``mocapbench serve``: loopback by default, a 0600 token generated on the first start and
printed once, a remote bind only with --allow-remote and an existing token file."""

from __future__ import annotations

import os
import stat
import subprocess
from pathlib import Path

from api_testing import CLI, daemon_process, lab_profile


def _serve(lab: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CLI, "--config", str(lab), "serve", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "COLUMNS": "200"},
    )


def test_a_remote_address_needs_allow_remote_and_an_existing_token(tmp_path: Path) -> None:
    lab = lab_profile(tmp_path, None)
    refused = _serve(lab, "--host", "0.0.0.0", "--port", "1")
    assert refused.returncode == 2
    assert "--allow-remote" in refused.stderr and "Traceback" not in refused.stderr
    no_token = _serve(lab, "--host", "0.0.0.0", "--allow-remote")
    assert no_token.returncode == 2
    assert "no API token file" in no_token.stderr
    assert not (tmp_path / "data" / "api-token").exists()  # never generated for a remote bind


def test_create_token_makes_a_private_file_once(tmp_path: Path) -> None:
    lab = lab_profile(tmp_path, None)
    path = tmp_path / "data" / "api-token"
    first = _serve(lab, "--create-token")
    assert first.returncode == 0, first.stderr
    token = path.read_text().strip()
    assert len(token) >= 32 and token in first.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    second = _serve(lab, "--create-token")
    assert second.returncode == 0 and token not in second.stderr and "exists" in second.stderr
    assert path.read_text().strip() == token
    path.chmod(0o644)  # readable by others: refused, like ssh refuses such a key
    exposed = _serve(lab, "--host", "0.0.0.0", "--allow-remote")
    assert exposed.returncode == 2 and "chmod 600" in exposed.stderr


def test_the_first_start_prints_the_token_and_later_starts_do_not(tmp_path: Path) -> None:
    lab = lab_profile(tmp_path, None)
    with daemon_process(lab, tmp_path) as first:
        token = first.token
        assert first.url.startswith("http://127.0.0.1:")
    assert token in first.stderr()
    assert stat.S_IMODE((tmp_path / "data" / "api-token").stat().st_mode) == 0o600
    with daemon_process(lab, tmp_path) as second:
        assert second.token == token
    assert token not in second.stderr()
    assert "Traceback" not in first.stderr() + second.stderr()
