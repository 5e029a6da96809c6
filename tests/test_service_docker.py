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


