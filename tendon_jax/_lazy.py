"""Lazy re-exports for a package ``__init__`` (PEP 562): a name's module is imported on first use.

``import tendon_jax`` then costs nothing beyond the interpreter, and each command imports only
the modules (and the libraries behind them: diffrax, optimistix, optax, scipy) it runs.
"""

from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, tuple[str, ...]], submodules: tuple[str, ...] = ()):
    """``(__getattr__, __dir__, __all__)`` for ``package`` re-exporting ``exports``.

    ``exports`` maps a submodule (``"_robot"``) to the public names it provides, each
    ``"name"`` or ``"public=private"`` where the two differ; ``submodules`` are subpackages
    reachable as attributes (``tendon_jax.io``).
    """
    where = {pub: (mod, priv or pub) for mod, names in exports.items()
             for pub, _, priv in (n.partition("=") for n in names)}
    names = [*where, *submodules]

    def __getattr__(name: str):
        if name in submodules:
            return importlib.import_module(f".{name}", package)
        try:
            mod, attr = where[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        value = getattr(importlib.import_module(f".{mod}", package), attr)
        vars(importlib.import_module(package))[name] = value  # later look-ups skip __getattr__
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(importlib.import_module(package))) | set(names))

    return __getattr__, __dir__, names
