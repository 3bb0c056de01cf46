"""Optional libraries: a missing one is one clear line before the work starts, not a traceback later."""
from __future__ import annotations

import importlib.util


class MissingOptionalLibraryError(ImportError):
    """A library that a requested feature needs is not installed; the message says how to get it."""


def require(module: str, feature: str, alternative: str = '', package: str = '') -> None:
    """Raise MissingOptionalLibraryError unless ``module`` can be imported, e.g.
    ``require('matplotlib', 'plots', '--no-plots')`` → "plots need matplotlib: pip install matplotlib,
    or --no-plots". ``package`` is the pip name when it differs from the module's."""
    if importlib.util.find_spec(module) is None:
        advice = f'pip install {package or module}' + (f', or {alternative}' if alternative else '')
        raise MissingOptionalLibraryError(f'{feature} need {module}: {advice}', name=module)
