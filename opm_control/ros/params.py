"""Node parameters whose defaults come from config/params.yaml (the one source of defaults)."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from ..paths import config_path

PARAMS_FILE = "params.yaml"


@lru_cache(maxsize=4)
def _sections(path: str) -> dict[str, dict[str, Any]]:
    with open(path, encoding="utf-8") as f:
        doc = yaml.safe_load(f) or {}
    return {name: dict((body or {}).get("ros__parameters") or {}) for name, body in doc.items()}


def defaults(node_name: str, path: Path | None = None) -> dict[str, Any]:
    """The ros__parameters of node_name in config/params.yaml."""
    sections = _sections(str(path or config_path(PARAMS_FILE)))
    if node_name not in sections:
        raise KeyError(f"{path or PARAMS_FILE}: no section for node {node_name!r}")
    return dict(sections[node_name])


def declare(node: Node, descriptions: dict[str, str], read_only: bool = True,
            section: str | None = None, skip: set[str] | None = None) -> dict[str, Any]:
    """Declare every parameter of the node's section with its default from params.yaml and
    return their values (overrides applied); ``skip`` names those the node declares itself
    (e.g. because they are not read-only). A parameter missing from params.yaml or a
    description missing here is a programming error, reported at start-up."""
    values = {k: v for k, v in defaults(section or node.get_name()).items()
              if k not in (skip or set())}
    missing = sorted(set(descriptions) - set(values))
    undocumented = sorted(set(values) - set(descriptions))
    if missing or undocumented:
        raise KeyError(f"params.yaml and node {node.get_name()} disagree: missing in yaml "
                       f"{missing}, undocumented {undocumented}")
    out = {}
    for name, default in values.items():
        desc = ParameterDescriptor(description=descriptions[name], read_only=read_only)
        out[name] = node.declare_parameter(name, default, desc).value
    return out
