"""docker-compose.yml is a valid Compose file with the services the README describes (checked by
the docker CLI's own ``compose config`` where it is installed)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _compose() -> list[str]:
    """The compose command of this machine: ``docker compose`` (v2) or ``docker-compose``."""
    docker = shutil.which("docker")
    if docker is not None:
        probe = subprocess.run([docker, "compose", "version"], capture_output=True, timeout=30)
        if probe.returncode == 0:
            return [docker, "compose"]
    legacy = shutil.which("docker-compose")
    if legacy is not None:
        return [legacy]
    pytest.skip(
        "no docker compose CLI on this machine (neither `docker compose` nor docker-compose)"
    )


def test_docker_compose_config_is_valid(tmp_path: Path) -> None:
    compose = _compose()
    env = tmp_path / "test.env"
    env.write_text((ROOT / ".env.example").read_text(encoding="utf-8"), encoding="utf-8")
    result = subprocess.run(
        [*compose, "--env-file", str(env), "-f", str(ROOT / "docker-compose.yml"), "config"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr
    text = result.stdout
    for service in ("postgres:", "migrate:", "daemon:"):
        assert service in text
    assert "network_mode: host" in text
    assert "mocapbench-db" in text and "mocapbench-data" in text
    assert "service_completed_successfully" in text
    assert "change-me" in text  # the .env values reach the services


def test_compose_file_parses_and_wires_the_services() -> None:
    """Without the docker CLI too: the services, the host network, the volumes and the order."""
    yaml = pytest.importorskip("yaml")
    spec = yaml.safe_load((ROOT / "docker-compose.yml").read_text(encoding="utf-8"))
    services = spec["services"]
    assert set(services) == {"postgres", "migrate", "daemon"}
    assert services["migrate"]["command"] == ["db", "upgrade"]
    daemon = services["daemon"]
    assert daemon["network_mode"] == "host"
    assert "serve" in daemon["command"]
    assert daemon["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert "healthcheck" in daemon and "healthcheck" in services["postgres"]
    assert set(spec["volumes"]) == {"mocapbench-db", "mocapbench-data"}
    json.dumps(spec)  # plain data
