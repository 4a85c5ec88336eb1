"""docker-compose.yml is a valid Compose file with the services the README describes, as the
real Compose tool reads it: the docker CLI's ``compose`` plugin where it has one, else Debian's
``docker-compose`` (make install and .ci/run install it when neither is there). ``config``
needs no Docker engine: it validates the file against Compose's schema and prints it resolved,
with the .env values substituted."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"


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
        "no Compose tool on this machine (neither `docker compose` nor docker-compose; "
        "make install and .ci/run install Debian's docker-compose)"
    )


def _config(compose_file: Path, env_file: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            *_compose(),
            "--env-file",
            str(env_file),
            "--project-directory",
            str(ROOT),
            "-f",
            str(compose_file),
            "config",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


@pytest.fixture
def env_file(tmp_path: Path) -> Path:
    env = tmp_path / "test.env"
    env.write_text((ROOT / ".env.example").read_text(encoding="utf-8"), encoding="utf-8")
    return env


def _resolved(env_file: Path) -> dict[str, Any]:
    yaml = pytest.importorskip("yaml")
    result = _config(COMPOSE_FILE, env_file)
    assert result.returncode == 0, result.stderr
    spec = yaml.safe_load(result.stdout)
    assert isinstance(spec, dict)
    return spec


def test_compose_resolves_the_services_with_the_env_values(env_file: Path) -> None:
    spec = _resolved(env_file)
    services = spec["services"]
    assert set(services) == {"postgres", "migrate", "daemon"}
    assert set(spec["volumes"]) == {"mocapbench-db", "mocapbench-data"}
    postgres, migrate, daemon = services["postgres"], services["migrate"], services["daemon"]
    assert postgres["environment"]["POSTGRES_PASSWORD"] == "change-me"  # from the .env file
    url = "postgresql+psycopg://mocapbench:change-me@127.0.0.1:5432/mocapbench"
    for app in (migrate, daemon):
        assert app["network_mode"] == "host"
        assert app["environment"]["MOCAPBENCH_STORAGE__URL"] == url
        assert app["image"] == "mocapbench:latest"
    assert migrate["command"] == ["db", "upgrade"]
    assert daemon["command"][-5:] == ["serve", "--host", "127.0.0.1", "--port", "8765"]
    assert daemon["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert daemon["depends_on"]["postgres"]["condition"] == "service_healthy"
    lab = next(v for v in daemon["volumes"] if "lab.toml" in json.dumps(v))
    # the lab profile the .env names, resolved against the project directory, read-only
    assert str(ROOT / "config/labs/optitrack-modbus.toml") in json.dumps(lab)
    assert (ROOT / "config/labs/optitrack-modbus.toml").is_file()
    published = json.dumps(postgres["ports"])
    assert "127.0.0.1" in published and "5432" in published  # the host's loopback only


def test_compose_rejects_a_file_that_breaks_its_schema(env_file: Path, tmp_path: Path) -> None:
    """The tool really validates (so the test above can fail): a misspelt option is refused."""
    broken = tmp_path / "docker-compose.yml"
    text = COMPOSE_FILE.read_text(encoding="utf-8")
    assert "  network_mode: host" in text
    broken.write_text(text.replace("  network_mode: host", "  netwrok_mode: host"), "utf-8")
    result = _config(broken, env_file)
    assert result.returncode != 0
    assert "netwrok_mode" in result.stderr


def test_compose_file_parses_and_wires_the_services() -> None:
    """Without a Compose tool too: the services, the host network, the volumes and the order."""
    yaml = pytest.importorskip("yaml")
    spec = yaml.safe_load(COMPOSE_FILE.read_text(encoding="utf-8"))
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
