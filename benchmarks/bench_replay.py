"""The rig's fixed-step replay (what ``identify``'s dynamics fit runs ~170 times): now against the
arithmetic before session 29, in the same process.

Since session 29 the closed-form M(q), its derivatives and the velocity term (``_fast._kinetic``,
``_robot.mass_matrix_from_weights``, ``kinetic_force_from_weights``) write their sums over the
links out as chains of additions (``_robot.prefix_sums`` / ``suffix_sums``) and their small
matrix-vector products as fused multiply-and-sums (``_robot.small_matvec``), where they were
products with the triangular ones matrix, XLA cumulative sums and dots. The baseline here is
that earlier arithmetic, rebuilt in this file (dense ``A^T X A`` products, ``jnp.cumsum``, dots);
everything else (e.g. the tracker's loop, also session 29) is today's in both.

Prints, per formulation: one ROS2 step of the rig (vmapped over 9 configurations, in a scan of
1600 steps, as a replay runs it) in us per configuration-step, and one replay of the nine bundled
runs through the rig at the bundled optimum (``_rig_identify._replay_residuals``, the dynamics
fit's program) in s; the ratios baseline / now; and the largest difference between the two
replays' residuals (rounding only: the same arithmetic, summed in the same order up to XLA).

    python benchmarks/bench_replay.py [--smoke] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import json
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _dense_kinetic(geo, q, v):
    # the session-28 _fast._kinetic: products with the lower-triangular ones A
    import jax.numpy as jnp

    n = q.shape[0]
    a = jnp.tril(jnp.ones((n, n), q.dtype))
    phi, om = a @ q, a @ v
    c, s = jnp.cos(phi), jnp.sin(phi)
    sc = geo.S * (c[:, None] * c[None, :] + s[:, None] * s[None, :])
    sn = geo.S * (s[:, None] * c[None, :] - c[:, None] * s[None, :])
    m = a.T @ (sc + jnp.diag(geo.inertias)) @ a
    snw, scw = sn @ om, sc @ om
    kin = a.T @ (-om * snw)
    kin_q = a.T @ (om[:, None] * sc * om[None, :] - jnp.diag(om * scw)) @ a
    kin_v = a.T @ (-jnp.diag(snw) - om[:, None] * sn) @ a
    nn = a.T @ (sn * om[None, :] - jnp.diag(snw)) @ a
    return 0.5 * (m + m.T), kin, kin_q, kin_v, nn


@contextlib.contextmanager
def _baseline():
    # the earlier formulation: dense products in _kinetic, XLA's cumsum, dots for small mat-vecs
    import jax.numpy as jnp

    from tendon_jax import _fast as F
    from tendon_jax import _robot as R

    saved = (F._kinetic, R.UNROLLED_SUMS_MAX, F.small_matvec, R.small_matvec)
    F._kinetic, R.UNROLLED_SUMS_MAX = _dense_kinetic, 0
    F.small_matvec = R.small_matvec = lambda m, x: jnp.dot(m, x)
    try:
        yield
    finally:
        F._kinetic, R.UNROLLED_SUMS_MAX, F.small_matvec, R.small_matvec = saved


def _best(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def _measure(rig, replay_args, repeats, steps):
    import jax
    import jax.numpy as jnp

    from tendon_jax import _fast as F
    from tendon_jax import _rig as RG
    import tendon_jax._rig_identify as RI

    # the programs below nest jitted functions whose traces jax keeps per function: without this
    # the second formulation would reuse the first one's
    jax.clear_caches()
    n, b = rig.n, 9
    geo = F.geometry(rig.robot)
    q0 = jnp.full((b, n), 0.08) + 0.01 * jnp.arange(n)
    p0 = jnp.zeros((b, n))
    L = jnp.tile(jnp.asarray([0.25, 0.25]), (b, 1))

    def one(q, p, lengths):
        u_of = lambda qq, vv: (RG.cable_tensions(rig, qq, lengths), None)  # noqa: E731
        y, _ = F.ros2_step_fast(rig.robot, geo, u_of, None, jnp.concatenate([q, p]), 0.05 / 8)
        return y[:n], y[n:]

    @jax.jit
    def scan(q, p, lengths):
        return jax.lax.scan(lambda c, _: (jax.vmap(one)(*c, lengths), None), (q, p), None, length=steps)[0]

    jax.block_until_ready(scan(q0, p0, L))
    step_us = 1e6 * _best(lambda: jax.block_until_ready(scan(q0, p0, L)), repeats) / (steps * b)
    replay = jax.jit(lambda *a: RI._replay_residuals_traced(*a, tip_reading="position"))
    r = jax.block_until_ready(replay(*replay_args))
    replay_s = _best(lambda: jax.block_until_ready(replay(*replay_args)), repeats)
    return step_us, replay_s, r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny size (CI): 2 runs, 1 repeat, 200 steps")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import tendon_jax._rig_identify as RI
    from tendon_jax import Robot
    from tendon_jax.io import read_run

    paths = sorted(glob.glob(str(ROOT / "experiments" / "data" / "closed_loop" / "*.csv")))
    runs = [read_run(p) for p in (paths[:2] if args.smoke else paths)]
    structure = RI.DEFAULT_STRUCTURE
    rig = RI.make_rig(RI._starts(structure)[0], structure, Robot.paper())  # the bundled optimum
    base, t, cmds, theta, mask, rest = RI._replay_inputs(rig, runs)
    dt = base.motor_lag.dtype
    replay_args = (base, jnp.asarray(0.0688, dt), jnp.asarray(0.0763, dt), t, cmds, theta, mask, rest)
    repeats, steps = (1, 200) if args.smoke else (5, 1600)

    with _baseline():
        old_step, old_replay, r_old = _measure(rig, replay_args, repeats, steps)
    new_step, new_replay, r_new = _measure(rig, replay_args, repeats, steps)
    diff_deg = float(np.degrees(np.max(np.abs(np.asarray(r_new) - np.asarray(r_old)))))
    out = {"machine": f"{platform.machine()}, {jax.device_count()} {jax.default_backend()} device(s)",
           "runs": len(runs), "samples": int(t.shape[1]), "substeps": int(base.substeps),
           "step_us_baseline": old_step, "step_us": new_step, "step_ratio": old_step / new_step,
           "replay_s_baseline": old_replay, "replay_s": new_replay, "replay_ratio": old_replay / new_replay,
           "max_residual_difference_deg": diff_deg, "smoke": bool(args.smoke)}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"rig replay ({out['machine']}): {len(runs)} bundled run(s) x {out['samples']} samples x "
          f"{out['substeps']} ROS2 steps each")
    print(f"  one ROS2 step (9 configurations vmapped): {old_step:.2f} us before session 29, {new_step:.2f} us now "
          f"(x{out['step_ratio']:.2f})")
    print(f"  one replay of the runs (the dynamics fit's program): {old_replay:.3f} s before, {new_replay:.3f} s now "
          f"(x{out['replay_ratio']:.2f})")
    print(f"  largest difference between the two replays' theta residuals: {diff_deg:.1e} deg (rounding)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
