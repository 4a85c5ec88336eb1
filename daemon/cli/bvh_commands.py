"""``mocapbench export``: BVH to global joint positions (CSV or NPZ)."""

from __future__ import annotations
