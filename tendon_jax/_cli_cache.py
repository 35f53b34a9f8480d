"""The command line's persistent compilation cache (the library itself never touches ``jax.config``).

Each ``tendon-jax`` command compiles a handful of XLA programs (a fixed-grid run, an
equilibrium root find, ...). JAX can keep the compiled executables on disk, keyed by a hash
of the program, the compile options, the jax/jaxlib version and the backend, so that a
repeated command loads them instead of compiling again. The CLI turns this on by default:

- traced programs: :func:`cached_program` keeps a ``jax.export`` artefact per program in
  ``programs/`` (keyed on shapes, settings, jax version and a hash of the package source), so a
  warm command skips Python tracing as well as XLA compilation;
- folder: ``$TENDON_JAX_CACHE`` if set, else ``$XDG_CACHE_HOME/tendon_jax/jax``, else
  ``~/.cache/tendon_jax/jax``; ``TENDON_JAX_CACHE=off`` (or ``0``, ``none``, ``""``) disables it;
- every program is cached, however small or quick to compile (JAX's defaults skip programs
  compiled in under a second, which are most of ours);
- runtime checks become NaN: equinox's ``error_if`` (used by diffrax, optimistix, lineax and
  this library) raises through a host callback by default, and JAX never caches a program
  with a host callback; so the CLI sets equinox's error mode to ``"nan"`` (unless the user
  set ``EQX_ON_ERROR``), and every command checks its results for NaN and ``ok`` flags instead,
  ending with its one-line error;
- quick programs compile for compile speed: a program that runs for milliseconds (one root
  find, one run, a batch of a few dozen runs: :data:`QUICK_PROGRAMS`) is compiled with
  :data:`QUICK_COMPILE_OPTIONS` (XLA's legacy CPU emitters, its code generator before the MLIR
  fusion emitters), which take ~60 % of the default compile time and run at the same speed within ~15 %;
  the heavy programs (the identification's fit and replays, sweeps) keep XLA's defaults.
  ``TENDON_JAX_QUICK_COMPILE=off`` compiles every program with the defaults;
- writes are atomic: JAX's own file cache writes an entry in place, so a second process
  reading the same key at that moment sees a truncated file (JAX then warns and compiles);
  here each entry is written to a temporary file and renamed, so two processes sharing the
  folder each see either no entry or a whole one. Entries are never evicted: delete the
  folder to reclaim the space (a few MB per command).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

#: Values of ``TENDON_JAX_CACHE`` that disable the cache.
OFF_VALUES = ("off", "0", "none", "false", "no", "")

_SUFFIX = "-cache"

#: XLA options for :data:`QUICK_PROGRAMS` (passed per program as ``jax.jit(compiler_options=...)``,
#: so that an XLA without them raises a catchable error, where an unknown flag in ``XLA_FLAGS``
#: aborts the process). Measured on 2 cores, 2026-12-25 (session 31): tune's K_d batch program
#: compiles in 2.95-3.2 s against 4.6-5.3 s; for the commands' cold times, same-hour A/B runs, see
#: the CHANGELOG's session 31. Not kept:
#: ``xla_backend_optimization_level = 0`` besides (the K_d batch in 1.2 s, ``tune --overshoot
#: --settling`` 8.4-9.9 s cold): with both, XLA miscompiles the vmapped diffrax loop of
#: ``tests/test_simulate.py`` (one of four runs takes 99784 steps to its budget instead of 222,
#: identical to 1e-12 before; either option alone is right), and without optimisation a 10^4-run
#: sweep runs 2.7x longer. The sweeps, the rig's transient tune and the rig fit keep the defaults
#: (a 10^4-run sweep: warm 27.7 s, 31.3 s with the legacy emitters).
QUICK_COMPILE_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

#: The command line's programs that run for milliseconds, by their :func:`cached_program` name.
QUICK_PROGRAMS = frozenset({
    "stiffness", "kt_report", "kd_batch", "linearisation", "simulate_fast", "replay_fast",
    "rig_replay", "rig_simulate", "rig_stiffness", "rig_stiffness_ss", "rig_k_vs_gamma",
})
#: set by :func:`enable_quick_compile` (the command line: every command calls it, so a library
#: session that ran a command in-process compiles the quick programs this way too)
_QUICK_ON: list[bool] = [False]
#: True once this jax/XLA refused the options: then they stay off for the process
_QUICK_REFUSED: list[bool] = [False]


def enable_quick_compile(environ=None) -> bool:
    """Compile :data:`QUICK_PROGRAMS` with :data:`QUICK_COMPILE_OPTIONS` in this process (every
    command calls it) unless ``TENDON_JAX_QUICK_COMPILE`` is one of :data:`OFF_VALUES` or this
    jax/XLA refused the options before. Returns whether it is on."""
    env = os.environ if environ is None else environ
    on = env.get("TENDON_JAX_QUICK_COMPILE", "on").strip().lower() not in OFF_VALUES
    _QUICK_ON[0] = on and not _QUICK_REFUSED[0]
    return _QUICK_ON[0]


def compile_options(name: str) -> dict:
    """The XLA compile options :func:`cached_program` compiles the program ``name`` with ({}: XLA's defaults)."""
    return dict(QUICK_COMPILE_OPTIONS) if _QUICK_ON[0] and name in QUICK_PROGRAMS else {}


def cache_dir(environ=None) -> Path | None:
    """The folder of the CLI's compilation cache, or None when ``TENDON_JAX_CACHE`` disables it."""
    env = os.environ if environ is None else environ
    if "TENDON_JAX_CACHE" in env:
        value = env["TENDON_JAX_CACHE"].strip()
        if value.lower() in OFF_VALUES:
            return None
        return Path(value).expanduser()
    base = env.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "tendon_jax" / "jax"


def _atomic_cache_class():
    from jax._src.compilation_cache_interface import CacheInterface

    from .io._atomic import write_bytes_atomic

    class AtomicFileCache(CacheInterface):
        """A flat folder of ``<key>-cache`` files, each written to a temporary file and renamed."""

        def __init__(self, path: Path):
            self._path = Path(path)
            self._path.mkdir(parents=True, exist_ok=True)

        def get(self, key: str):
            try:
                return (self._path / f"{key}{_SUFFIX}").read_bytes()
            except FileNotFoundError:
                return None

        def put(self, key: str, value: bytes) -> None:
            target = self._path / f"{key}{_SUFFIX}"
            if not target.exists():
                write_bytes_atomic(target, value)

    return AtomicFileCache


def use_persistent_cache(path: Path, *, min_compile_time_secs: float = 0.0) -> None:
    """Point JAX's persistent compilation cache at ``path`` (atomic entries, safe to share).

    Programs that took under ``min_compile_time_secs`` to compile are not written (0: every
    program). Unlike :func:`enable_compilation_cache` this leaves equinox's error mode alone,
    so programs with runtime checks (host callbacks) are compiled as usual and not cached;
    the test suite shares one folder per run this way (``tests/conftest.py``).
    """
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_secs))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    try:  # atomic entries; JAX's in-place file cache stays the fallback on other jax versions
        from jax._src import compilation_cache as cc

        with cc._cache_initialized_mutex:
            if not cc._cache_initialized:
                cc._cache = _atomic_cache_class()(path)
                cc._cache_initialized = True
    except (ImportError, AttributeError, TypeError):
        pass


def enable_compilation_cache(environ=None) -> Path | None:
    """Turn on JAX's persistent compilation cache for this process (the CLI calls it once).

    Returns the folder, or None when disabled (``TENDON_JAX_CACHE=off``) or when the folder
    cannot be created (then the command runs uncached rather than failing).
    """
    path = cache_dir(environ)
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if "EQX_ON_ERROR" not in os.environ:
        try:
            import equinox._errors as eqx_errors

            eqx_errors.EQX_ON_ERROR = "nan"  # no host callback: the program can be cached
        except (ImportError, AttributeError):
            pass
    use_persistent_cache(path)
    _CLI_CACHE_ON[0] = True
    return path


# ---------------------------------------------------------------------------------
# Traced programs: jax.export artefacts, so that a repeated command skips Python tracing too
# ---------------------------------------------------------------------------------

_SOURCE_HASH: list[str] = []
#: set by :func:`enable_compilation_cache` (the command line): only then does :func:`cached_program`
#: keep ``jax.export`` artefacts. A library session that turned on JAX's persistent cache itself
#: gets plainly jitted programs, which ``jax.grad``/``vmap`` can transform (an exported call cannot).
_CLI_CACHE_ON: list[bool] = [False]
#: key -> the loaded program, jitted once per process (a command calls one program many times).
_LOADED: dict = {}
_LOCKS: dict = {}  # key -> the lock its first build holds (cached_program)
_LOCKS_LOCK = threading.Lock()


def _source_hash() -> str:
    # The package's own source: an edited library must never run a stale program.
    if not _SOURCE_HASH:
        import hashlib

        h = hashlib.sha256()
        root = Path(__file__).resolve().parent
        for p in sorted(root.rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
        _SOURCE_HASH.append(h.hexdigest()[:24])
    return _SOURCE_HASH[0]


_DEPS: list[str] = []


def _deps_signature() -> str:
    # What a traced program also depends on besides jax and this source: the versions of the
    # libraries traced into it (an upgraded equinox or diffrax may trace differently) and equinox's
    # error mode at trace time (an artefact traced with checks returning NaN must not serve a
    # process that asked for them to raise). Versions read once per process; the mode every call.
    if not _DEPS:
        from importlib import metadata

        vs = []
        for dist in ("equinox", "diffrax", "optimistix", "lineax", "jaxlib"):
            try:
                vs.append(f"{dist}={metadata.version(dist)}")
            except metadata.PackageNotFoundError:
                vs.append(f"{dist}=none")
        _DEPS.append(",".join(vs))
    try:
        import equinox._errors as eqx_errors

        mode = str(getattr(eqx_errors, "EQX_ON_ERROR", "?"))
    except ImportError:
        mode = "?"
    return f"{_DEPS[0]};EQX_ON_ERROR={mode}"


def program_key(name: str, args, *, static: str = "") -> str:
    """The key :func:`cached_program` files ``fn(args)`` under: the name, the settings, the
    structure, static values, shapes and dtypes of ``args`` (not their values), and the versions
    (see :func:`cached_program`). Same key, same compiled program."""
    import equinox as eqx
    import jax

    dyn, stat = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(dyn)
    return _key(name, static, treedef, stat, leaves)


def _key(name, static, treedef, stat, leaves) -> str:
    # program_key from the arguments already split (cached_program splits them once, for both)
    import hashlib

    import jax

    # Same name, settings, structure, static values and shapes: the same program (the caller's
    # contract), so one jitted callable per key serves every later call in this process.
    sig = repr((name, static, str(treedef), str(jax.tree_util.tree_structure(stat)),
                [repr(x) for x in jax.tree_util.tree_leaves(stat)],
                [(tuple(x.shape), str(x.dtype)) for x in leaves], jax.__version__, _source_hash(),
                jax.config.jax_enable_x64, jax.default_backend(), _deps_signature()))
    return hashlib.sha256(sig.encode()).hexdigest()[:32]


def cached_program(name: str, fn, args, *, static: str = ""):
    """``fn(args)`` through a ``jax.export`` artefact kept in the cache folder (or plainly when disabled).

    ``args`` is a pytree (equinox modules allowed): its arrays are the program's inputs, the rest
    (and ``static``, a string of host-side settings) goes into the key with the shapes, dtypes,
    the jax version, a hash of tendon_jax's source, the versions of equinox, diffrax, optimistix,
    lineax and jaxlib, and equinox's error mode (:func:`_deps_signature`). ``fn`` must return builtin containers
    (dict/tuple/list) of arrays. The first call traces and exports; a later process loads the
    artefact, so only the (persistently cached) XLA compilation of the loaded module remains.
    """
    import equinox as eqx
    import jax
    from jax._src import compilation_cache as cc

    folder = cache_dir()
    enabled = _CLI_CACHE_ON[0] and folder is not None and cc.is_persistent_cache_enabled()
    dyn, stat = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(dyn)

    def flat(*lv):
        return fn(eqx.combine(jax.tree_util.tree_unflatten(treedef, list(lv)), stat))

    options = compile_options(name)
    base = _key(name, static, treedef, stat, leaves)  # the traced program's key (its artefact's name)
    key = base + ("-quick" if options else "")  # + how it is compiled (one callable each)
    if key in _LOADED:
        return _LOADED[key](*leaves)
    # one thread builds (traces, compiles, first runs) a program; another that wants it meanwhile
    # (identify's prewarm beside its fit, prewarm_programs) waits for it instead of compiling it twice
    with _key_lock(key):
        if key in _LOADED:
            return _LOADED[key](*leaves)
        return _build(key, base, name, options, flat, leaves, enabled, folder)


def _key_lock(key: str):
    with _LOCKS_LOCK:
        return _LOCKS.setdefault(key, threading.RLock())


def _first_call(fn, leaves, options: dict):
    # jax.jit(fn) with the compile options, called once: (the jitted callable, its output, whether
    # the options were used). An XLA that does not know an option refuses it at compile time ("No
    # such compile option"), a jax without ``compiler_options`` at jit time (TypeError): then the
    # options stay off for the rest of the process and the program compiles with the defaults.
    import jax

    if options and _QUICK_ON[0]:
        try:
            call = jax.jit(fn, compiler_options=options)
            return call, call(*leaves), True
        except TypeError as e:  # a jax.jit without the keyword; any other TypeError is re-raised
            if "compiler_options" not in str(e):
                raise
        except Exception as e:  # noqa: BLE001 -- jax's JaxRuntimeError; anything else is re-raised
            if "compile option" not in str(e):
                raise
        _QUICK_ON[0] = False
        _QUICK_REFUSED[0] = True
    call = jax.jit(fn)
    return call, call(*leaves), False


def _file(key, base, call, used: bool):
    # the callable under its key and, when the options were refused (the key has the "-quick"
    # suffix, later calls compute the plain one), under the plain key too: built once either way
    _LOADED[key] = call
    if not used and key != base:
        _LOADED[base] = call


def _build(key, base, name, options, flat, leaves, enabled, folder):
    # cached_program's first call of a program in this process: loaded, or traced and exported,
    # then compiled with ``options`` (compile_options(name), read once for the key and the build)
    import jax

    # (each path files the program in _LOADED only after its first call: a thread that finds it
    # there outside the lock finds it built)
    if not enabled:
        call, out, used = _first_call(flat, leaves, options)
        _file(key, base, call, used)
        return out
    path = folder / "programs" / f"{name}-{base}.jaxexport"
    call = None
    if path.exists():
        try:
            call, out, used = _first_call(jax.export.deserialize(bytearray(path.read_bytes())).call, leaves, options)
        except Exception:  # noqa: BLE001 -- a damaged or incompatible artefact: rebuild it
            call = None
    if call is None:
        try:
            exp = jax.export.export(jax.jit(flat))(*leaves)
        except Exception:  # noqa: BLE001 -- not exportable (e.g. a host callback with EQX_ON_ERROR=raise)
            call, out, used = _first_call(flat, leaves, options)
            _file(key, base, call, used)
            return out
        from .io._atomic import write_bytes_atomic

        try:
            write_bytes_atomic(path, exp.serialize())
        except OSError:
            pass
        call, out, used = _first_call(exp.call, leaves, options)
    _file(key, base, call, used)
    return out
