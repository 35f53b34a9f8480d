"""Test configuration: float64 on the CPU, and the repository's bundled data."""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "experiments" / "data"
