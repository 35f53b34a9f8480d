"""``tendon-jax stiffness`` and ``tendon-jax tune``: thin wrappers over _stiffness and _tune.

Units at this edge: degrees, N/mm, N, seconds; the library works in radians and N/m.
With ``--json`` the last line printed is one JSON object.
"""

from __future__ import annotations

import json
import math
import time

from .cli import CliError, check_model, finite_float, load_robot, nonneg_float, positive_float, setup_jax


def _stiffness_report(robot, ctrl):
    """K_T, kappa1, kappa2 and the tip stiffness at the closed-loop equilibrium, in one compiled program.

    One jit unit with one root find (plain Newton steps, ``_stiffness._settled_equilibrium``): K_T
    and its slope in gamma (implicit differentiation through one Newton correction, the derivative
    of :func:`~tendon_jax.kappa_linearisation`) come from one ``value_and_grad`` whose auxiliary
    output is the tip stiffness itself, instead of two separately traced and compiled solves
    (and the persistent cache keeps the executable for the next call).
    """
    import equinox as eqx
    import jax

    import jax.numpy as jnp

    from ._cli_cache import cached_program
    from ._stiffness import _settled_tip_stiffness

    def report(args):
        r, c = args

        def kt(g):
            st = _settled_tip_stiffness(r, eqx.tree_at(lambda cc: cc.gamma, c, g), jnp.zeros((2,), c.gamma.dtype))
            return st.K_T, st

        (val, st), slope = jax.value_and_grad(kt, has_aux=True)(c.gamma)
        return {"K": st.K, "K_T": st.K_T, "K_A": st.K_A, "asymmetry": st.asymmetry, "u": st.u,
                "kappa": (val, slope, val - slope * c.gamma)}

    return cached_program("stiffness", report, (robot, ctrl))


def infeasible_tension_message(ctrl, theta_ref_deg: float, tau2: float) -> str:
    """Why theta_ref cannot be held with these tensions, and the tau2 that would hold it (never 'inf')."""
    import numpy as np

    from . import equilibrium_tensions, min_feasible_tau2

    u = np.asarray(equilibrium_tensions(ctrl))
    need = float(min_feasible_tau2(ctrl))
    msg = f"theta_ref = {theta_ref_deg:g} deg needs tensions u = ({u[0]:.4g}, {u[1]:.4g}) N < 0 with --tau2 {tau2:g}"
    if math.isfinite(need):
        return msg + f"; use --tau2 >= {need:.4g}"
    return msg + " and no --tau2 can hold it (cable 2 cannot pull it back there)"


def register(subparsers) -> None:
    """Add the ``stiffness`` and ``tune`` subcommands."""
    p = subparsers.add_parser(
        "stiffness",
        help="closed-loop tip stiffness K_T, K_O eigenvalues and kappa1, kappa2 at a gamma",
        description=(
            "Exact model stiffness at the closed-loop equilibrium theta_ref: transverse tip stiffness K_T "
            "(perpendicular to the tip tangent), the joint stiffness K's eigenvalues, and the tangent line "
            "K_T ~ kappa1 gamma + kappa2 at this gamma."
        ),
    )
    p.add_argument("--theta-ref", type=finite_float, required=True, metavar="DEG", help="target common link angle [deg]")
    p.add_argument("--gamma", type=positive_float, required=True, help="energy-shaping gain gamma [N m/rad]")
    p.add_argument("--tau2", type=nonneg_float, default=0.0, metavar="N", help="stiffening input tau2_star [N] (default 0)")
    p.add_argument("--params", metavar="FILE.json", help="robot params file (default: the paper's robot); a rig "
                   "params file (from identify with stiffness data) gives the rig's K_T")
    p.add_argument("--controller-params", metavar="C.json", default=None,
                   help="params file whose model (alpha1, alpha2, g0, g1_coef) the controller uses "
                   "(default: the --params file's controller model, i.e. the controller that ran its experiments)")
    p.add_argument("--law", choices=("as-run", "paper"), default=None, help=LAW_HELP)
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    p.set_defaults(func=cmd_stiffness)
    # (stiffness has no --solver: it is a static root find, exact to the Newton tolerance, no time stepping)

    t = subparsers.add_parser(
        "tune",
        help="tune gamma for a target tip stiffness (and K_d for a transient spec)",
        description=(
            "Find gamma so that the model's transverse tip stiffness at theta_ref equals the target "
            "(to 0.1 %). With --overshoot and/or --settling, also tune K_d on the 20 Hz sampled-data loop "
            "with measurement noise (on a rig params file: on the rig's closed loop as it ran, at the runs' rate, "
            "the fast scheme). An unreachable target exits with status 2 and the reachable range."
        ),
    )
    t.add_argument("--target-stiffness", type=positive_float, required=True, metavar="N_PER_MM",
                   help="target transverse tip stiffness [N/mm]")
    t.add_argument("--theta-ref", type=finite_float, required=True, metavar="DEG", help="target common link angle [deg]")
    t.add_argument("--tau2", type=nonneg_float, default=0.0, metavar="N", help="stiffening input tau2_star [N] (default 0)")
    t.add_argument("--kd", type=nonneg_float, default=None, metavar="KD",
                   help="damping gain K_d [N m s/rad] (default 1, or tuned when --overshoot/--settling are given)")
    t.add_argument("--overshoot", type=nonneg_float, default=None, metavar="PCT", help="max overshoot [%%]")
    t.add_argument("--settling", type=positive_float, default=None, metavar="S", help="max 2 %% settling time [s]")
    t.add_argument("--gamma-min", type=positive_float, default=1e-3, help="smallest gamma searched (default 1e-3)")
    t.add_argument("--gamma-max", type=positive_float, default=1e3, help="largest gamma searched (default 1e3)")
    t.add_argument("--noise", type=nonneg_float, default=0.02, metavar="DEG",
                   help="theta measurement noise std for the transient check [deg] (default 0.02)")
    t.add_argument("--params", metavar="FILE.json", help="robot params file (default: the paper's robot); with a rig "
                   "params file gamma is tuned on the rig plant")
    t.add_argument("--controller-params", metavar="C.json", default=None,
                   help="params file whose model the controller uses (default: the --params file's controller model)")
    t.add_argument("--law", choices=("as-run", "paper"), default=None, help=LAW_HELP)
    t.add_argument("--solver", choices=("fast", "diffrax"), default="fast",
                   help="transient check: fast (default): 2 x 32 K_d as vmapped batches on the exact-Jacobian "
                        "exponential scheme (steps of 1/60 s, settling resolved to one step; overshoot within ~0.01 "
                        "percentage points of the diffrax core); diffrax: grid + forward-mode Adam through the "
                        "Kvaerno5 core (rtol 1e-5; slower to compile)")
    t.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    t.set_defaults(func=cmd_tune)


def _fmt(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None


LAW_HELP = ("rig params file only: which implementation of the law drives the rig: as-run (default) = the "
            "controller as the paper's rig ran it (the file's estimator: its position gain and reversed, filtered "
            "damping, read back from the runs' commands; what the measured stiffness saw), paper = the law as "
            "written, which is what `export` and `run` execute")


def _rig_law(args, spec):
    """``(estimator, name, description)`` for ``--law``: the paper's law as written (name ``"paper"``:
    ``None``, or the default :class:`~tendon_jax.Estimator` with the file's ``tip_reading``: how the
    rig's tracker reads theta is the sensor's, not the law's), else the file's (``"as-run"``)."""
    est = spec.estimator
    if args.law == "paper" or est is None:
        if est is not None and est.tip_reading != "angle":
            from ._rig import Estimator

            return (Estimator(tip_reading=est.tip_reading), "paper",
                    f"the paper's law as written (what export/run execute; on the hardware with [aurora] method = "
                    f"\"{est.tip_reading}\"), theta from the tip {est.tip_reading}")
        return None, "paper", "the paper's law as written (what export/run execute)"
    return est, "as-run", (f"the law as the paper's rig ran it: position gain {float(est.position_gain):.3g} N m/rad, damping "
                 f"{float(est.damping_scale):+.3g} K_d, theta from the tip {est.tip_reading} (--law paper: the law as "
                 "written, what export/run execute)")


def rig_setup(params: str | None, controller_params: str | None, theta_ref_deg: float, tau2: float, law=None,
              require_feasible: bool = True):
    """``(spec, template controller, command)`` for a rig params file, or ``None`` for a tension-input one.

    The template is the controller at ``theta_ref_deg`` [deg] and ``tau2`` [N] (gamma = K_d = 1)
    whose model comes from ``controller_params`` (default: the rig file's ``controller_model``).
    ``law`` (``--law``, rig files only) is checked here; :func:`_rig_law` applies it.
    ``require_feasible``: refuse (``CliError``, with the tau2 that would do) a set-point whose law
    asks for a negative cable tension (the controller cannot hold it; the rig would pay the cable
    out instead, as the length law extrapolates: ``stiffness``/``tune``); ``simulate`` passes
    ``False`` and says so beside its run.
    """
    from . import Controller, is_feasible
    from .io import load_plant

    if params is None:
        if law is not None:
            raise CliError("--law: only meaningful with a rig params file (--params from identify with stiffness data)")
        return None
    try:
        spec = load_plant(params)
    except ValueError as e:
        raise CliError(str(e)) from None
    if spec.rig is None:
        if law is not None:
            raise CliError("--law: only meaningful with a rig params file (the tension-input plant's controller is "
                           "the law as written)")
        if controller_params is not None:
            raise CliError("--controller-params: only meaningful with a rig params file (--params from identify with "
                           "stiffness data); a tension-input plant's controller uses its own model")
        return None
    model = spec.controller_model
    if controller_params is not None:
        try:
            cspec = load_plant(controller_params)
        except ValueError as e:
            raise CliError(str(e)) from None
        model = cspec.controller_model or {f: float(getattr(cspec.robot, f)) for f in ("alpha1", "alpha2", "g0", "g1_coef")}
    if model is None:
        model = {f: float(getattr(spec.robot, f)) for f in ("alpha1", "alpha2", "g0", "g1_coef")}
    template = Controller(theta_ref=math.radians(theta_ref_deg), gamma=1.0, K_d=1.0, tau2=tau2,
                          n=spec.robot.n, **model)
    from ._diagnose import check_workspace

    try:
        check_workspace(template)  # the controller's own input map must hold the set-point
    except ValueError as e:
        raise CliError(f"--theta-ref: {e}") from None
    if require_feasible and not bool(is_feasible(template)):
        # the law's tensions at the set-point do not depend on gamma (grad U_d(q_star) = 0)
        raise CliError(infeasible_tension_message(template, theta_ref_deg, tau2))
    return spec, template, spec.length_command


#: ``stiffness`` on the rig warns when the model's loop settles farther than this [deg] from theta_ref
#: (the measured runs settled 0.04-0.24 deg from theirs: 4.92-4.96 deg at 5 deg, 14.76 deg at 15 deg).
RIG_SETPOINT_NOTE_DEG = 0.5


def _rig_report(a, at: str = "set_point"):
    # K_T where rig_pushed_point pushes (``at``), the drive offset that holds it there, the lengths,
    # tensions and the loop's stability there, and (at the set-point) the model's own steady state:
    # one program (eagerly, each solve was dispatched op by op: ~3 s of a warm command)
    from ._rig import closed_loop_theta, rig_pushed_point

    rig, c, cmd, e = a
    p = rig_pushed_point(rig, c, cmd, at=at, estimator=e, stability=True)
    out = {"K_T": p["K_T"], "th": p["theta"], "b": p["drive_offset"], "L": p["lengths"], "u": p["tensions"],
           "eig_min": p["eig_min"]}
    if at == "set_point":
        out["th_model"] = closed_loop_theta(rig, c, cmd, estimator=e)
    return out


def _rig_point(spec, ctrl, command, est, at: str = "set_point") -> dict:
    """:func:`_rig_report` of the rig file ``spec`` under ``ctrl`` (one cached program per ``at``).

    ``at="steady_state"``: the stiffness command's fallback where no drive offset holds theta_ref,
    K_T where the model's own loop settles (a program of its own, cached too: at 2 deg, warm
    4.9 -> 2.8 s, session 30)."""
    from ._cli_cache import cached_program

    name = "rig_stiffness" if at == "set_point" else "rig_stiffness_ss"
    return cached_program(name, lambda a: _rig_report(a, at), (spec.rig, ctrl, command, est))  # the name keys ``at``


def _rig_stiffness(args, spec, template, command) -> int:
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    ctrl = eqx.tree_at(lambda c: c.gamma, template, jnp.asarray(args.gamma, dtype=template.gamma.dtype))
    est, law_name, law = _rig_law(args, spec)  # as run (its position gain stiffens the loop) or as written

    r = _rig_point(spec, ctrl, command, est)
    K_T, th, th_model, b = (float(r[k]) for k in ("K_T", "th", "th_model", "b"))
    at = "set_point"
    if not math.isfinite(b):
        # no drive offset holds theta_ref: push the robot where the model's own loop settles instead
        # (said in a warning), or refuse when it has no steady state near theta_ref either
        from ._rig import no_offset_reason

        why = no_offset_reason(spec.rig, args.theta_ref)
        if not math.isfinite(th_model):
            raise CliError(f"{why}, and the model's own loop has no steady state near it either, so the model gives "
                           "no K_T at this set-point")
        r = _rig_point(spec, ctrl, command, est, at="steady_state")
        K_T, th = float(r["K_T"]), float(r["th"])
        at, b = "steady_state", math.nan
    if not (math.isfinite(K_T) and K_T > 0 and math.isfinite(th)):
        raise CliError((f"{why}; and at the model's own steady state " if at == "steady_state" else "")
                       + f"the rig has no stable closed-loop equilibrium near theta_ref = {args.theta_ref:g} deg "
                       f"at gamma = {args.gamma:g} (K_T = {K_T:.3g} N/m)")
    if not float(r["eig_min"]) > 0:  # a positive K_T does not make K stable
        where = (f"at theta_ref = {args.theta_ref:g} deg" if at == "set_point" else
                 f"where the model's own loop settles ({math.degrees(th):.4g} deg; {why})")
        raise CliError(f"the rig's closed-loop equilibrium {where} is unstable at gamma = "
                       f"{args.gamma:g}: the loop's joint stiffness has an eigenvalue of {float(r['eig_min']):.3g} N m/rad "
                       f"(K_T = {K_T * 1e-3:.3g} N/mm would be meaningless)")
    L, u = np.asarray(r["L"]), np.asarray(r["u"])
    out = {"plant": "rig", "theta_ref_deg": args.theta_ref, "gamma": args.gamma, "tau2_N": args.tau2,
           "K_T_N_per_mm": K_T * 1e-3, "theta_ss_deg": math.degrees(th_model), "at": at,
           "drive_offset_mm": b * 1e3 if at == "set_point" else None,
           "tensions_N": [float(x) for x in u], "lengths_mm": [float(x) * 1e3 for x in L],
           "controller_model": {f: float(getattr(ctrl, f)) for f in ("alpha1", "alpha2", "g0", "g1_coef")}}
    if at == "set_point":
        print(f"K_T = {K_T * 1e-3:.6g} N/mm  (rig plant, transverse, pushed at theta_ref = {args.theta_ref:g} deg, "
              f"gamma = {args.gamma:g}; a {b * 1e3:+.3f} mm drive offset holds it there; without it the model's loop "
              f"would settle at {math.degrees(th_model):.4f} deg)")
    else:
        print(f"K_T = {K_T * 1e-3:.6g} N/mm  (rig plant, transverse, pushed where the model's own loop settles, "
              f"{math.degrees(th):.4f} deg, not at theta_ref = {args.theta_ref:g} deg; gamma = {args.gamma:g})")
    print(f"cable tensions {u[0]:.4g}, {u[1]:.4g} N at commanded lengths {L[0] * 1e3:.3f}, {L[1] * 1e3:.3f} mm "
          "(model labels: cable 1 bends towards +theta)")
    print(f"controller: {law}")
    out["law"] = law_name
    off = abs(math.degrees(th_model) - args.theta_ref)
    if at == "steady_state":
        out["warning"] = (f"{why}; K_T is the model's at its own steady state, {math.degrees(th):.4g} deg ({off:.3g} deg from "
                          "theta_ref): read it as where the model is weak, not as the robot's stiffness at theta_ref")
    elif not math.isfinite(th_model):
        out["theta_ss_deg"] = None
        out["warning"] = ("the model's own loop has no steady state near theta_ref (its fixed-point solve failed): K_T is "
                          f"for the tip held at theta_ref by the {b * 1e3:+.3g} mm drive offset; treat it with care")
    elif off > RIG_SETPOINT_NOTE_DEG:
        out["warning"] = (f"the model's own loop settles {off:.3g} deg from theta_ref (at {math.degrees(th_model):.4g} deg): "
                          f"K_T is for the tip held at theta_ref by the {b * 1e3:+.3g} mm drive offset; a robot whose loop "
                          "settles at its set-point needs no such offset, so read this as where the model is weak")
    if "warning" in out:
        print(f"warning: {out['warning']}")
    if at == "set_point":
        out["extrapolation"] = _domain_notes(spec, args.theta_ref, gamma=args.gamma, tensions=u, drive_offset_mm=b * 1e3)
    else:  # K_T was taken at the model's own steady state: that is the theta to judge
        out["extrapolation"] = _domain_notes(spec, math.degrees(th), gamma=args.gamma, tensions=u,
                                             theta_label="the model's steady state")
    if args.json:
        print(json.dumps(out))
    return 0


def _domain_notes(spec, theta_ref_deg: float, **kw) -> list[str]:
    """The rig file's extrapolation notes (:func:`tendon_jax._rig_identify.extrapolation_notes`), each
    printed as one ``extrapolation:`` line; ``[]`` for a file without an identification domain."""
    from ._rig_identify import extrapolation_notes

    meta = spec.meta or {}
    notes = extrapolation_notes(meta.get("domain"), theta_ref_deg, held_out=meta.get("scores_held_out"), **kw)
    for n in notes:
        print(f"extrapolation: {n}")
    return notes


def cmd_stiffness(args) -> int:
    """Run ``tendon-jax stiffness``."""
    setup_jax()
    rig = rig_setup(args.params, args.controller_params, args.theta_ref, args.tau2, args.law)
    if rig is not None:
        return _rig_stiffness(args, *rig)
    import jax.numpy as jnp
    import numpy as np

    from . import Controller, is_feasible

    robot = load_robot(args.params)
    ctrl = Controller.for_robot(robot, theta_ref=math.radians(args.theta_ref), gamma=args.gamma, tau2=args.tau2)
    check_model(robot, ctrl)
    if not bool(is_feasible(ctrl)):
        raise CliError(infeasible_tension_message(ctrl, args.theta_ref, args.tau2))
    try:
        st = _stiffness_report(robot, ctrl)
        kt, k1, k2 = (float(v) for v in st["kappa"])
    except RuntimeError as e:  # eqx.error_if / optimistix failures (the root find has a 64-step budget)
        raise CliError(f"the equilibrium solve failed: {str(e).strip().splitlines()[0]}") from None
    if not bool(jnp.all(jnp.isfinite(st["K"]))) or not bool(jnp.isfinite(st["K_T"])):
        raise CliError("the equilibrium solve failed (no finite stiffness at this theta_ref and gamma)")
    eig = np.linalg.eigvals(np.asarray(st["K"]))
    eig = eig[np.argsort(eig.real)]
    eig_real = bool(np.all(np.abs(eig.imag) <= 1e-9 * np.max(np.abs(eig))))
    asym = float(st["asymmetry"])
    convex = robot.n * args.gamma < float(ctrl.alpha2)
    out = {
        "theta_ref_deg": args.theta_ref,
        "gamma": args.gamma,
        "tau2_N": args.tau2,
        "K_T_N_per_mm": kt * 1e-3,
        "K_A_N_per_mm": float(st["K_A"]) * 1e-3,
        "kappa1_N_per_mm": k1 * 1e-3,
        "kappa2_N_per_mm": k2 * 1e-3,
        "K_O_eigenvalues_Nm_per_rad": [float(e.real) for e in eig] if eig_real else [[float(e.real), float(e.imag)] for e in eig],
        "K_asymmetry": asym,
        "tensions_N": [float(v) for v in np.asarray(st["u"])],
        "globally_convex": convex,
    }
    print(f"K_T = {kt * 1e-3:.6g} N/mm  (transverse, at theta_ref = {args.theta_ref:g} deg, gamma = {args.gamma:g}, "
          f"tau2 = {args.tau2:g} N)")
    print("K_O eigenvalues [N m/rad]: " + ", ".join(f"{e.real:.6g}" + (f"{e.imag:+.3g}j" if not eig_real else "") for e in eig)
          + (f"  (K non-symmetric, rel. asymmetry {asym:.2g})" if asym > 1e-12 else ""))
    print(f"kappa1 = {k1 * 1e-3:.6g} N/mm per (N m/rad), kappa2 = {k2 * 1e-3:.6g} N/mm  (tangent of K_T(gamma) here)")
    if not convex:
        print(f"note: n*gamma = {robot.n * args.gamma:g} >= alpha2 = {float(ctrl.alpha2):g}: stability is local only")
    if args.json:
        print(json.dumps(out))
    return 0


def _rig_tune(args, spec, template, command) -> int:
    from ._rig_tune import tune_gamma_rig

    t0 = time.perf_counter()
    est, law_name, law = _rig_law(args, spec)
    res = tune_gamma_rig(spec.rig, template, command, args.target_stiffness * 1e3,
                         gamma_range=(args.gamma_min, args.gamma_max), estimator=est)
    if not res.feasible:
        raise CliError(res.message)
    kd = 1.0 if args.kd is None else args.kd
    check = (spec.meta or {}).get("closed_loop_as_run")
    transient = None
    if args.overshoot is not None or args.settling is not None:
        if args.solver == "diffrax":
            raise CliError("--solver diffrax: K_d on a rig params file is tuned on the fast scheme (2 x 32 closed loops "
                           "at once); check the result with `simulate --params ... --solver diffrax`")
        transient = _rig_tune_kd(args, spec, template, command, est, res.gamma, kd, check)
        kd = transient.K_d
    out = {"plant": "rig", "gamma": res.gamma, "K_d": kd, "tau2_N": args.tau2, "theta_ref_deg": args.theta_ref,
           "K_T_N_per_mm": res.K_T_N_per_mm, "target_N_per_mm": args.target_stiffness, "feasible": True,
           "reachable_N_per_mm": [res.reachable[0] * 1e-3, res.reachable[1] * 1e-3],
           "theta_pushed_deg": math.degrees(res.theta_pushed), "monotone": res.monotone,
           "law": law_name, "tune_time_s": time.perf_counter() - t0}
    print(f"gamma = {res.gamma:.6g} N m/rad gives K_T = {res.K_T_N_per_mm:.6g} N/mm on the rig (target "
          f"{args.target_stiffness:g}; reachable [{res.reachable[0] * 1e-3:.4g}, {res.reachable[1] * 1e-3:.4g}] N/mm "
          f"for gamma in [{args.gamma_min:g}, {args.gamma_max:g}]), pushed at {math.degrees(res.theta_pushed):.4g} deg")
    if transient is not None:
        out["overshoot_pct"] = _fmt(transient.overshoot_pct)
        out["settling_time_s"] = _fmt(transient.settling_time)
        out["transient_rate_hz"] = transient.rate
        out["final_theta_deg"] = math.degrees(transient.final_theta)
        out["closed_loop_check"] = None if check is None else {k: check.get(k) for k in ("settled", "of", "gamma10_oscillates")}
        print(f"K_d = {kd:.6g} N m s/rad: overshoot {transient.overshoot_pct:.3g} %, 2 % settling "
              f"{transient.settling_time:.3g} s about where the rig model settles ({math.degrees(transient.final_theta):.4g} deg; "
              f"its step from rest as run, " + (f"the drives at the rig's home {float(spec.rig.home[0]) * 1e3:.4g}/{float(spec.rig.home[1]) * 1e3:.4g} mm"
                                                if spec.rig.home is not None else "the drives at the zero-tension command")
              + f", {transient.rate:.3g} Hz, noise {args.noise:g} deg)")
        off = abs(math.degrees(transient.final_theta) - args.theta_ref)
        if off > RIG_SETPOINT_NOTE_DEG:
            out["warning"] = (f"the rig model's loop settles {off:.3g} deg from theta_ref (at "
                              f"{math.degrees(transient.final_theta):.4g} deg): the transient is about that steady state")
            print(f"warning: {out['warning']}")
        print("note: " + _transient_caveat(check))
    print(f"controller: {law}")
    if (spec.meta or {}).get("domain"):  # the tensions and drive offset at the tuned gamma, for the notes
        u, b = list(res.tensions), res.drive_offset * 1e3
    else:
        u, b = None, None
    out["extrapolation"] = _domain_notes(spec, args.theta_ref, gamma=res.gamma, tensions=u, drive_offset_mm=b)
    if not res.monotone:
        print("warning: K_T(gamma) does not rise monotonically on the search grid; the smallest gamma reaching the "
              "target was taken")
    if args.json:
        print(json.dumps(out))
    return 0


def _rig_tune_kd(args, spec, template, command, est, gamma, kd, check):
    """:func:`~tendon_jax._rig_tune.tune_kd_rig` at the tuned gamma, at the identification's loop rate
    (the runs' ``meta.closed_loop_as_run.rate_hz``; 18 Hz, the paper's, without it); refuses an
    unmet spec in one line with the best candidate and the model's check against the runs."""
    import equinox as eqx
    import jax.numpy as jnp

    from ._cli_cache import cached_program
    from ._rig_tune import tune_kd_rig

    rate = float((check or {}).get("rate_hz") or 18.0)
    dt = template.gamma.dtype
    ctrl = eqx.tree_at(lambda c: (c.gamma, c.K_d), template, (jnp.asarray(gamma, dt), jnp.asarray(kd, dt)))
    k = tune_kd_rig(spec.rig, ctrl, command, overshoot_pct=math.inf if args.overshoot is None else args.overshoot,
                    settling_time=math.inf if args.settling is None else args.settling, rate=rate,
                    noise_std=math.radians(args.noise), estimator=est, runner=cached_program)
    if not k.feasible:
        raise CliError(f"{k.message} ({_transient_caveat(check)})")
    return k


def _transient_caveat(check) -> str:
    """What the params file's closed-loop check says about the rig model's transients, one sentence."""
    if not check or not check.get("runs"):
        return ("the params file has no closed-loop check of the model against the runs (identify runs it with "
                "--closed-loop-check on, the default, when the runs' names carry their gains, <deg>deg_Kd<kd>_gamma<g>): "
                "how well the rig model's transients match the robot's is unknown")
    from ._rig_identify import step_metrics_summary

    return (f"the model's transients, not yet the robot's: in identify's check {check['settled']} of {check['of']} runs "
            f"settle like the robot, {step_metrics_summary(check)}")


def cmd_tune(args) -> int:
    """Run ``tendon-jax tune``."""
    setup_jax()
    import jax

    from . import Controller
    from ._tune import tune_gamma, tune_kd

    if args.gamma_min >= args.gamma_max:
        raise CliError(f"--gamma-min {args.gamma_min:g} must be < --gamma-max {args.gamma_max:g}")
    rig = rig_setup(args.params, args.controller_params, args.theta_ref, args.tau2, args.law)
    if rig is not None:
        return _rig_tune(args, *rig)
    robot = load_robot(args.params)
    theta = math.radians(args.theta_ref)
    check_model(robot, Controller.for_robot(robot, theta_ref=theta))
    target = args.target_stiffness * 1e3
    t0 = time.perf_counter()
    from ._cli_cache import cached_program

    res = tune_gamma(robot, target, theta, tau2=args.tau2, gamma_range=(args.gamma_min, args.gamma_max),
                     runner=cached_program)
    t_gamma = time.perf_counter() - t0
    if not res.feasible:
        raise CliError(res.message)
    kd = 1.0 if args.kd is None else args.kd
    transient = None
    if args.overshoot is not None or args.settling is not None:
        ctrl = Controller.for_robot(robot, theta_ref=theta, gamma=res.gamma, K_d=kd, tau2=args.tau2)
        kres = tune_kd(
            robot, ctrl,
            overshoot_pct=math.inf if args.overshoot is None else args.overshoot,
            settling_time=math.inf if args.settling is None else args.settling,
            noise_std=math.radians(args.noise), key=jax.random.PRNGKey(0), solver=args.solver,
            runner=cached_program,
        )
        if not kres.feasible:
            raise CliError(kres.message)
        kd = kres.K_d
        transient = kres
    out = {
        "gamma": res.gamma,
        "K_d": kd,
        "tau2_N": args.tau2,
        "theta_ref_deg": args.theta_ref,
        "K_T_N_per_mm": res.K_T_N_per_mm,
        "target_N_per_mm": args.target_stiffness,
        "feasible": True,
        "reachable_N_per_mm": [res.reachable[0] * 1e-3, res.reachable[1] * 1e-3],
        "globally_convex": res.globally_convex,
        "warnings": list(res.warnings),
        "iterations": res.iterations,
        "tune_time_s": t_gamma,
    }
    if transient is not None:
        out["overshoot_pct"] = _fmt(transient.overshoot_pct)
        out["settling_time_s"] = _fmt(transient.settling_time)
    print(f"gamma = {res.gamma:.6g} N m/rad gives K_T = {res.K_T_N_per_mm:.6g} N/mm (target {args.target_stiffness:g}; "
          f"reachable [{res.reachable[0] * 1e-3:.4g}, {res.reachable[1] * 1e-3:.4g}] N/mm), {res.iterations} Newton steps")
    print(f"K_d = {kd:.6g} N m s/rad" + ("" if transient is None else
          f": overshoot {transient.overshoot_pct:.3g} %, 2 % settling {transient.settling_time:.3g} s (20 Hz, noise)"))
    for w in res.warnings:
        print("warning: " + w)
    if args.json:
        print(json.dumps(out))
    return 0
