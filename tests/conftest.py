"""Test configuration: float64 on the CPU, and the repository's bundled data."""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The CLI caches compiled programs per user (tendon_jax._cli_cache); in-process CLI tests must
# neither read a stale entry nor pay for writing one: tests that exercise the cache set their own.
os.environ["TENDON_JAX_CACHE"] = "off"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

# One persistent compilation cache for every pytest process of a suite run (scripts/test.sh
# sets TENDON_JAX_TEST_CACHE to a fresh folder): a program compiled by one test file is loaded,
# not compiled again, by the next. Entries are written atomically (safe with the files running
# in parallel). Equinox's error mode is left as it is, so programs with runtime checks (host
# callbacks) are not cached and every check still raises.
_TEST_CACHE = os.environ.get("TENDON_JAX_TEST_CACHE", "").strip()
if _TEST_CACHE and _TEST_CACHE.lower() not in ("off", "0", "none", "false", "no"):
    from tendon_jax._cli_cache import use_persistent_cache  # noqa: E402

    Path(_TEST_CACHE).mkdir(parents=True, exist_ok=True)
    use_persistent_cache(Path(_TEST_CACHE), min_compile_time_secs=float(
        os.environ.get("TENDON_JAX_TEST_CACHE_MIN_SECS", "0.2")))

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "experiments" / "data"
