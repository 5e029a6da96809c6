"""One warm-up of the compiled searches: the service's start, the Docker image's build and the tests use it."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO_ROOT

from app.core.mapf import repair
from app.service import api


def test_the_repair_warm_up_loads_the_space_time_search_and_lacam():
    loaded = subprocess.run(
        [
            sys.executable,
            "-c",
            "from app.core.mapf import lacam, repair, spacetime\n"
            "assert not spacetime._warm and not lacam._warm\n"
            "repair.warm_up()\n"
            "print(spacetime._warm, lacam._warm)",
        ],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        timeout=600,
    )
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.split() == ["True", "True"]


def test_the_service_and_the_image_warm_up_the_same_way():
    assert api.warm_up is repair.warm_up
    dockerfile = (REPO_ROOT / "Dockerfile").read_text()
    assert 'python -c "from app.core.mapf.repair import warm_up; warm_up()"' in dockerfile
