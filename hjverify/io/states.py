"""States handed to ``hjverify certify --states FILE.npy``: a plain numeric ``.npy`` array, never unpickled."""

from __future__ import annotations

import os

import numpy as np

from ..errors import InputError
from ..safeio import check_npy_header, regular_file


def load_states(path: str | os.PathLike) -> np.ndarray:
    """States ``[N, d]`` from a ``.npy`` file (a plain numeric array; never unpickled; one state ``[d]`` is read as
    ``[1, d]``)."""
    path = regular_file(path, "states file", "states", error=InputError)
    try:
        with open(path, "rb") as f:
            if f.read(6) != b"\x93NUMPY":
                raise InputError(f"{path}: not a .npy array; give an array of shape [N, d] saved with numpy.save",
                                 param="states")
            f.seek(0)
            check_npy_header(f, path.stat().st_size, str(path), "states", InputError)
    except OSError as exc:
        raise InputError(f"states file {str(path)!r} cannot be read ({exc.strerror})", param="states") from None
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npy array of states ({str(exc)[:160]})", param="states") from None
    if arr.ndim not in (1, 2):
        raise InputError(f"{path}: holds an array of shape {list(arr.shape)}; states are an array of shape [N, d] "
                         "(or one state of shape [d])", param="states")
    return arr.reshape(1, -1) if arr.ndim == 1 else arr


__all__ = ["load_states"]
