"""Every map of the MovingAI benchmark imports through the CLI and the API, and its instance JSON can be posted.

The 33 maps are not shipped: these tests run where the benchmark's files are (``MOVINGAI_DATA``, by default
``../shared/data/movingai`` next to the repository) and are skipped elsewhere.
"""

import json
import os
from pathlib import Path

import pytest

from app.cli import main
from app.core.domain import parse_instance

DATA = Path(os.environ.get("MOVINGAI_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "movingai"))
MAPS = sorted(p.stem for p in DATA.glob("*.map")) if DATA.is_dir() else []
AGENTS = 10  # maze-128-128-2 was refused at 10: one of them needs 1079 steps

pytestmark = pytest.mark.skipif(len(MAPS) < 33, reason=f"the 33 benchmark maps are not in {DATA}")


def blocked_cells(map_name: str) -> int:
    lines = (DATA / f"{map_name}.map").read_text().splitlines()
    grid = lines[lines.index("map") + 1 :]
    return sum(ch in "@OTW" for line in grid for ch in line)


def test_every_benchmark_map_imports_through_the_cli(capsys):
    for name in MAPS:
        code = main(
            ["import-movingai", str(DATA / f"{name}.map"), str(DATA / f"{name}-random-1.scen"), "--agents", "10"]
        )
        out, err = capsys.readouterr()
        assert code == 0, (name, err)
        instance = parse_instance(json.loads(out))
        assert len(instance.agents) == AGENTS and len(instance.grid.obstacles) == blocked_cells(name), name


async def test_every_benchmark_map_imports_through_the_api_and_can_be_solved(client):
    largest = None
    for name in MAPS:
        files = {
            "map": (f"{name}.map", (DATA / f"{name}.map").read_bytes()),
            "scen": (f"{name}-random-1.scen", (DATA / f"{name}-random-1.scen").read_bytes()),
        }
        response = await client.post("/instances/movingai", files=files, data={"agents": str(AGENTS)})
        assert response.status_code == 200, (name, response.text)
        document = response.json()
        grid = document["grid"]
        cells = grid["width"] * grid["height"]
        assert ("rows" in grid) == (cells > 65_536), name  # the compact form for large maps
        assert len(parse_instance(document).grid.obstacles) == blocked_cells(name), name
        if largest is None or cells > largest[0]:
            largest = (cells, name, document)
    cells, name, document = largest
    assert name == "orz900d" and len(json.dumps(document)) < 4 * 1024 * 1024  # under the body limit
    solve = await client.post("/solve", json={"instance": document, "config": {"max_iterations": 1}})
    assert solve.status_code == 202, solve.text
    assert (await client.delete(f"/jobs/{solve.json()['job_id']}")).status_code == 204
