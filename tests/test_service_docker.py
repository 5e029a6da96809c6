"""The compose file is valid, as the docker compose plugin reads it (where it is installed)."""

from __future__ import annotations

import shutil
import subprocess

import pytest
from conftest import REPO_ROOT


def test_docker_compose_config_is_valid():
    if shutil.which("docker") is None:
        pytest.skip("the docker client is not installed")
    plugin = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True, cwd=REPO_ROOT)
    if plugin.returncode != 0:
        pytest.skip(f"the docker compose plugin is not available: {plugin.stderr.strip() or plugin.stdout.strip()}")
    result = subprocess.run(["docker", "compose", "config", "-q"], capture_output=True, text=True, cwd=REPO_ROOT)
    assert result.returncode == 0, result.stderr


def test_compose_file_has_postgres_migrations_api_and_scalable_workers():
    yaml = pytest.importorskip("yaml")
    compose = yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    postgres = services["postgres"]
    assert "tensor-coord-postgres:/var/lib/postgresql/data" in postgres["volumes"]
    assert "tensor-coord-postgres" in compose["volumes"] and "pg_isready" in " ".join(postgres["healthcheck"]["test"])
    assert services["migrate"]["command"] == ["tensor-coord", "db", "upgrade"]
    assert services["migrate"]["depends_on"] == {"postgres": {"condition": "service_healthy"}}
    for name, command in (("api", "serve"), ("worker", "worker")):
        service = services[name]
        assert service["build"] == "." and service["command"] == ["tensor-coord", command]
        assert service["depends_on"] == {"migrate": {"condition": "service_completed_successfully"}}
        assert service["environment"]["TENSORCOORD_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert "container_name" not in services["worker"] and "ports" not in services["worker"], "--scale worker=N"
    worker_env = services["worker"]["environment"]
    assert {"OPENAI_API_KEY", "OPENAI_BASE_URL", "TENSORCOORD_LLM_MODEL"} <= set(worker_env)
    assert all(worker_env[name] is None for name in worker_env if "OPENAI" in name or "LLM" in name), (
        "LLM settings come from the caller's environment only"
    )
