"""``"module:attribute"`` references, the way hjverify's extension points are named (as Gymnasium names entry points).

A system names its environment and its certification strategy this way, the kernel registry its kernels, the
command line accepts ``hjverify solve mypkg.dubins:Dubins``, and installed packages declare their systems in the
entry-point group ``hjverify.systems``. Nothing is imported until :func:`load` is called.
"""

from __future__ import annotations

import importlib
import os
import sys

from .errors import InputError


def is_reference(text) -> bool:
    """Whether ``text`` looks like ``"module:attribute"`` (a dotted module path and a dotted attribute path)."""
    if not isinstance(text, str) or text.count(":") != 1:
        return False
    module, attr = text.split(":")
    return bool(module) and bool(attr) and all(p.isidentifier() for p in (*module.split("."), *attr.split(".")))


def load(reference: str, what: str = "object", param: str | None = None):
    """The object ``reference`` (``"package.module:Name"``) names, importing its module; the current folder is
    searched too, so a user's own file ``dubins.py`` is found as ``dubins:Dubins``."""
    if not is_reference(reference):
        raise InputError(f"{what} {reference!r} is not a 'module:Name' reference", param=param)
    module_name, attr = reference.split(":")
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.append(cwd)  # after everything installed: a file here never shadows a package
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise InputError(f"{what} {reference!r}: cannot import module {module_name!r} ({exc}); it must be importable "
                         "from the current folder or the Python environment", param=param) from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise InputError(f"{what} {reference!r}: module {module_name!r} has no attribute {attr!r}", param=param)
        obj = getattr(obj, part)
    return obj


def reference_of(obj) -> str:
    """``"module:qualname"`` of a class or function (what :func:`load` reads back)."""
    return f"{obj.__module__}:{obj.__qualname__}"


__all__ = ["is_reference", "load", "reference_of"]
