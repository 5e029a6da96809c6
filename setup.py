"""The package's layout in the wheel (the metadata is in pyproject.toml).

static/ (the dashboard) and migrations/ (Alembic) stay at the top of the repository and are installed inside
the package, as ``app/static`` and ``app/migrations``, where :mod:`app.service.resources` finds them.
"""

from pathlib import Path

from setuptools import find_packages, setup

DATA_TREES = {"app.static": "static", "app.migrations": "migrations"}
NOT_INSTALLED = {"static/vendor/build"}  # the sources of the vendored Plotly bundles, not served


def data_packages(package: str, top: str) -> list[str]:
    """``package`` and one package per folder below ``top`` (setuptools installs files by package)."""
    folders = [Path(top), *sorted(path for path in Path(top).rglob("*") if path.is_dir())]
    return [
        ".".join((package, *folder.relative_to(top).parts))
        for folder in folders
        if folder.name != "__pycache__" and not any(folder.is_relative_to(skipped) for skipped in NOT_INSTALLED)
    ]


data = [name for package, top in DATA_TREES.items() for name in data_packages(package, top)]

setup(
    packages=find_packages(include=["app", "app.*"]) + data,
    package_dir={"": ".", **DATA_TREES},
    package_data={"app": ["data/movingai/*"], **{name: ["*"] for name in data}},
)
