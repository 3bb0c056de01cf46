"""Finding the package's shipped files (parameters, profiles, scenarios) from wherever it is installed."""
from __future__ import annotations

import sys
from importlib import metadata
from pathlib import Path

PACKAGE = 'walker_dynamics'
SOURCE_TREE = Path(__file__).resolve().parents[2]
"""The folder above the package: the source tree (config/, package.xml) in a checkout or an editable install."""


def _ament_share() -> Path | None:
    """share/<pkg> from the ament index (AMENT_PREFIX_PATH: a colcon or ROS install), or None."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory(PACKAGE))
    except (PackageNotFoundError, OSError, ValueError):
        return None


def _distribution_share() -> Path | None:
    """share/<pkg> where the installed distribution put its package.xml (pip's data_files), or None."""
    try:
        files = metadata.distribution(PACKAGE).files or []
    except metadata.PackageNotFoundError:
        return None
    for file in files:
        if file.parts[-3:] == ('share', PACKAGE, 'package.xml'):
            return Path(file.locate()).resolve().parent
    return None


def share_folders() -> list[Path]:
    """The folders that may hold the shipped files, in the order they are searched: the ament index's
    share/<pkg>, the source tree (if this is one), the installed distribution's share/<pkg> and
    ``sys.prefix``/share/<pkg> (no duplicates)."""
    tree = SOURCE_TREE if (SOURCE_TREE / 'package.xml').is_file() else None
    folders = [_ament_share(), tree, _distribution_share(), Path(sys.prefix) / 'share' / PACKAGE]
    return list(dict.fromkeys(folder for folder in folders if folder is not None))


def config_candidates(name: str) -> list[Path]:
    """Where ``name`` is looked for: as given, then (if relative) under config/ of each share folder."""
    path = Path(name).expanduser()
    return [path] if path.is_absolute() else [path, *(folder / 'config' / path for folder in share_folders())]


def resolve_config_path(name: str) -> Path:
    """The first of ``config_candidates(name)`` that is a file, or ``Path(name)`` (the caller reports it
    missing, with ``not_found``)."""
    return next((c for c in config_candidates(name) if c.is_file()), Path(name).expanduser())


def not_found(name: str) -> str:
    """'no file NAME (looked in: ...)': the message of a shipped file found nowhere, naming each place."""
    return f'no file {name} (looked in: {", ".join(str(c) for c in config_candidates(name))})'
