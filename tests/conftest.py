"""Shared test fixtures."""

from __future__ import annotations

import os

# Tests never reach the network and never write analytics.
os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
