"""Where the package's shared files (config/, launch/) are, installed or in a source checkout.

No rclpy here: core modules use this to find config/ too.
"""
from __future__ import annotations

import os
from pathlib import Path

PACKAGE = "opm_control"


def share_dir() -> Path:
    """The package's share directory.

    Installed (colcon or pip into a venv whose prefix is on AMENT_PREFIX_PATH): what the ament
    index says. Run from a source checkout without an install: the checkout's top folder, which
    holds config/ and launch/ in the same layout.
    """
    try:
        from ament_index_python.packages import (PackageNotFoundError,
                                                 get_package_share_directory)
        try:
            return Path(get_package_share_directory(PACKAGE))
        except (PackageNotFoundError, LookupError, OSError, ValueError):
            pass
    except ImportError:  # pragma: no cover - ament_index_python ships with rclpy
        pass
    checkout = Path(__file__).resolve().parent.parent
    if (checkout / "package.xml").is_file() and (checkout / "config").is_dir():
        return checkout
    raise FileNotFoundError(
        f"cannot find the share directory of {PACKAGE}: not in the ament index "
        f"(AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH', '')!r}) and not a source checkout")


def config_path(name: str) -> Path:
    """A file under config/, e.g. config_path('opm_presets.yaml')."""
    return share_dir() / "config" / name


def checkout_config_path(name: str) -> Path:
    """A file under config/, the checkout's when this code runs from a source checkout that
    has it (so that code and settings match while an older install sits on the ament prefix),
    else config_path(name)."""
    top = Path(__file__).resolve().parent.parent
    path = top / "config" / name
    if (top / "package.xml").is_file() and path.is_file():
        return path
    return config_path(name)
