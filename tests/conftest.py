"""Test configuration: float64 on the CPU, and the repository's bundled data."""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The CLI caches compiled programs per user (tendon_jax._cli_cache); in-process CLI tests must
# neither read a stale entry nor pay for writing one: tests that exercise the cache set their own.
os.environ["TENDON_JAX_CACHE"] = "off"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "experiments" / "data"
