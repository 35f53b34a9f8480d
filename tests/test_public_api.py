"""The public API: every exported function and class is documented, and the lazy package
re-exports resolve (a stale name in an export table fails here, not in a user's import)."""

import inspect

import pytest

import tendon_jax
import tendon_jax.device
import tendon_jax.io


@pytest.mark.parametrize("module", [tendon_jax, tendon_jax.io, tendon_jax.device], ids=lambda m: m.__name__)
def test_every_public_function_and_class_has_a_docstring(module):
    names = getattr(module, "__all__", None) or [n for n in dir(module) if not n.startswith("_")]
    missing = []
    for name in names:
        obj = getattr(module, name)  # resolves every lazy export
        if inspect.isclass(obj):
            doc = obj.__dict__.get("__doc__")  # its own, not a base class's
        elif inspect.isfunction(obj):
            doc = obj.__doc__
        else:
            continue
        if not (doc or "").strip():
            missing.append(name)
    assert not missing, f"{module.__name__}: undocumented public names: {missing}"
