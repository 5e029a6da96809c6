"""The container files: the compose file is valid and the Dockerfile keeps its promises."""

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


def test_dockerfile_runs_as_a_user_with_a_healthcheck_and_a_volume():
    lines = [line.strip() for line in (REPO_ROOT / "Dockerfile").read_text().splitlines()]
    assert any(line.startswith("FROM python:") and "slim" in line for line in lines)
    assert "USER tensorcoord" in lines
    assert any(line.startswith("HEALTHCHECK") for line in lines)
    assert 'VOLUME ["/data"]' in lines
    for directory in ("app", "migrations", "static"):
        assert f"COPY {directory} ./{directory}" in lines


def test_compose_file_has_the_service_its_volume_and_llm_settings():
    yaml = pytest.importorskip("yaml")
    compose = yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())
    service = compose["services"]["tensor-coord"]
    assert service["build"] == "."
    assert "tensor-coord-data:/data" in service["volumes"] and "tensor-coord-data" in compose["volumes"]
    environment = service["environment"]
    assert {"OPENAI_API_KEY", "OPENAI_BASE_URL", "TENSORCOORD_LLM_MODEL"} <= set(environment)
    assert all("=" not in entry for entry in environment), "values come from the caller's environment only"
