"""Files that ship with the ehope checkout, found from the package, not the current folder.

Defaults such as the shipped weights must work from any working directory; a path the user
types is still taken relative to where they are."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SHIPPED_WEIGHTS = REPO / "weights" / "ehope_tiny.safetensors"
TINY_CONFIG = REPO / "configs" / "ehope_tiny.yaml"
