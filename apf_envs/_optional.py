"""Optional dependencies, imported where used, with an error that names the extra."""

from __future__ import annotations

import importlib


class MissingExtraError(ImportError):
    """An optional dependency is missing; the message names the pip extra that installs it."""


def require(module: str, extra: str, purpose: str):
    """Import ``module`` or raise ``MissingExtraError`` telling which extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingExtraError(
            f"{purpose} needs the '{module}' package, which is not installed. "
            f"Install it with: pip install 'apf-envs[{extra}]'"
        ) from err
