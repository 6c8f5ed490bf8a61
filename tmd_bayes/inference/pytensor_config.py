"""PyTensor settings for the PyMC model, made once before anything is compiled.

PyTensor looks for a BLAS library the first time it compiles C code and, on a pip install (numpy's
and scipy's own OpenBLAS export their symbols under a ``scipy_`` prefix that PyTensor's C code cannot
link to), prints a five-line "could not link to a BLAS installation" warning. The PyMC model here is
three scalar parameters and a black-box likelihood Op (the numba RK4 path): its graph has no matrix
product for BLAS to speed up, so :func:`configure_pytensor` tells PyTensor plainly that there is no
BLAS to link (``blas__ldflags = ""``), and the warning, which a user could not act on, is not printed.
A value the user gave (``PYTENSOR_FLAGS=blas__ldflags=...`` or a ``.pytensorrc``) is kept.
"""

from __future__ import annotations

__all__ = ["configure_pytensor"]


def configure_pytensor() -> str:
    """Set ``pytensor.config.blas__ldflags = ""`` unless the user chose a value or PyTensor already did.

    Returns
    -------
    str
        What was done: ``"set"``, ``"user"`` (the user's value kept) or ``"resolved"`` (PyTensor had
        already resolved it in this process; left alone).
    """
    import pytensor

    param = pytensor.config._config_var_dict.get("blas__ldflags")
    if param is None:
        return "resolved"  # a PyTensor without this flag: nothing to do
    if hasattr(param, "val"):  # already read (PyTensor reads flags given by the user at import)
        return "resolved" if getattr(param, "is_default", True) else "user"
    try:
        pytensor.config.fetch_val_for_key("blas__ldflags")
        return "user"
    except KeyError:
        pass
    pytensor.config.blas__ldflags = ""
    return "set"
