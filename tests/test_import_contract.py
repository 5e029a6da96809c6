"""The import contract, read from the code's imports: the core is pure, its tensor and MAPF parts never import each
other or the loop, and the client loads nothing heavy or POSIX-only.

Every import counts, at module level or inside a function, and so does a module named by a string (the lazy
re-exports name their modules that way).
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

from conftest import REPO_ROOT

NOT_IN_CORE = (
    "app.service",
    "app.llm",
    "fastapi",
    "starlette",
    "sqlmodel",
    "sqlalchemy",
    "httpx",
    "openai",
    "alembic",
    "uvicorn",
    "fcntl",
)
NOT_IN_PART = {
    "app.core.tensor": ("app.core.mapf", "app.core.loop"),
    "app.core.mapf": ("app.core.tensor", "app.core.loop"),
}
HEAVY = ("numpy", "scipy", "openai", "numba", "tensorly", "fcntl")


def module_name(root: Path, path: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(root: Path, path: Path) -> set[str]:
    """The modules ``path`` imports: absolute names, relative ones resolved, and dotted ``app.`` strings."""
    module = module_name(root, path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and _is_app_module(node.value):
            found.add(node.value)
    return found


def _is_app_module(text: str) -> bool:
    parts = text.split(".")
    return len(parts) > 1 and parts[0] == "app" and all(part.isidentifier() for part in parts)


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def contract_violations(root: Path) -> list[str]:
    """Each import under ``root/app/core`` that breaks the contract, as ``"<module> imports <name>"``."""
    violations = []
    for path in sorted((root / "app" / "core").rglob("*.py")):
        module = module_name(root, path)
        forbidden = NOT_IN_CORE + next((bad for part, bad in NOT_IN_PART.items() if _within(module, part)), ())
        for name in sorted(imported_modules(root, path)):
            if any(_within(name, prefix) for prefix in forbidden):
                violations.append(f"{module} imports {name}")
    return violations


def test_the_core_keeps_the_import_contract():
    assert contract_violations(REPO_ROOT) == []


def test_the_contract_check_finds_each_kind_of_violation(tmp_path):
    files = {
        "app/core/__init__.py": "",
        "app/core/domain.py": "import sqlalchemy.orm\n",
        "app/core/tensor/__init__.py": "",
        "app/core/tensor/cp.py": "import numpy\nfrom app.core.mapf import astar\n",
        "app/core/mapf/__init__.py": "EXPORTS = {'refine': 'app.core.loop.refine'}\n",
        "app/core/mapf/astar.py": "def search():\n    from ..tensor.cp import als\n    from . import grid\n",
        "app/core/loop/refine.py": "from app.core.tensor import cp\nfrom app.core.mapf import astar\nimport fcntl\n",
        "app/core/loop/planner.py": "from app.llm.planner import OpenAIPlanner\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)

    assert contract_violations(tmp_path) == [
        "app.core.domain imports sqlalchemy.orm",
        "app.core.loop.planner imports app.llm.planner",
        "app.core.loop.planner imports app.llm.planner.OpenAIPlanner",
        "app.core.loop.refine imports fcntl",
        "app.core.mapf imports app.core.loop.refine",
        "app.core.mapf.astar imports app.core.tensor.cp",
        "app.core.mapf.astar imports app.core.tensor.cp.als",
        "app.core.tensor.cp imports app.core.mapf",
        "app.core.tensor.cp imports app.core.mapf.astar",
    ]


def test_importing_the_client_loads_nothing_heavy_and_nothing_posix_only():
    # fcntl is refused, as on Windows: the standard library copes (subprocess, asyncio), our modules must too.
    script = (
        "import sys\n"
        "class NoFcntl:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'fcntl':\n"
        "            raise ImportError('no fcntl on this platform')\n"
        "sys.meta_path.insert(0, NoFcntl())\n"
        "import app.client\n"
        f"print(' '.join(name for name in {HEAVY!r} if name in sys.modules) or 'none')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    loaded = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.split() == ["none"]


def test_the_embedded_shape_loads_without_the_postgres_extra():
    """`pip install .` has no psycopg nor procrastinate (the `postgres` extra): the service, the LLM planner and the
    command must load without them."""
    code = (
        "import sys\n"
        "sys.modules['psycopg'] = None\n"
        "sys.modules['procrastinate'] = None\n"
        "import app.cli, app.llm.planner, app.service.api\n"
        "print('loaded')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "loaded", out.stderr
