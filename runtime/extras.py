"""Optional dependencies of the onboard runtime (the package's extras) and the error when one is missing.

A slim board installs ``foundloc`` alone; plotting (``plot``: matplotlib) and ROS bag replay (``bags``:
rosbags) are extras, imported only by the commands that need them.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from runtime.errors import FoundlocError


class MissingExtraError(FoundlocError):
    """A command needs a package from one of foundloc's extras that is not installed here."""


def require(module: str, extra: str, what: str, *, hint: str | None = None) -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtraError` naming the extra that provides it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        advice = f"pip install 'foundloc[{extra}]'" + (f", or {hint}" if hint else "")
        raise MissingExtraError(
            f"{what} needs {module.split('.')[0]}, which is not installed", hint=advice
        ) from None
