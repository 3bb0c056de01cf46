"""Finding the package's config files (profiles, scenarios) from a parameter value."""
from __future__ import annotations

from pathlib import Path

PACKAGE = 'walker_dynamics'


def resolve_config_path(name: str) -> Path:
    """``name`` as given if it exists, else under the installed share/<pkg>/config, else the source config/.

    Returns the first candidate that exists, or ``Path(name)`` (so the caller reports it missing).
    """
    path = Path(name).expanduser()
    candidates = [path]
    if not path.is_absolute():
        try:
            from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
            try:
                candidates.append(Path(get_package_share_directory(PACKAGE)) / 'config' / path)
            except (PackageNotFoundError, OSError):  # not installed, or no AMENT_PREFIX_PATH
                pass
        except ImportError:
            pass
        candidates.append(Path(__file__).resolve().parents[2] / 'config' / path)
    return next((c for c in candidates if c.is_file()), path)
