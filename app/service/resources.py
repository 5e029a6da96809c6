"""Where the dashboard's files (static/) and the migrations (migrations/) are.

An installed wheel holds them inside the package, as ``app/static`` and ``app/migrations`` (setup.py maps them
there); a checkout of the repository, or an editable install of it, has them at its top, beside ``app/``.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1]


def resource_dir(name: str) -> Path:
    """The folder ``name`` (``static`` or ``migrations``) of the installed package, else of the checkout."""
    for candidate in (PACKAGE_DIR / name, PACKAGE_DIR.parent / name):
        if candidate.is_dir():
            return candidate
    raise RuntimeError(f"the {name}/ folder is missing: neither {PACKAGE_DIR / name} nor {PACKAGE_DIR.parent / name}")
