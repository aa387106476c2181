"""The check that the ``solvers`` extra is installed, run first by each solver subpackage."""

from __future__ import annotations

import importlib.util

REQUIRED = ("optimistix", "lineax", "equinox")


def require_solvers(package: str) -> None:
    """Raise an ImportError naming the extra if a solver dependency is missing."""
    missing = [name for name in REQUIRED if importlib.util.find_spec(name) is None]
    if missing:
        raise ImportError(
            f"{package} needs {', '.join(missing)}, which `import so3jax` does not: "
            f"install the solvers extra with  pip install 'so3jax[solvers]'"
        )
