"""numpy over Drake's scalar types (``AutoDiffXd``, ``symbolic.Expression``, ``Variable``).

numpy checks the processor's floating-point status after every ufunc loop, object loops
included. Drake's C++ scalar code can leave ``FE_INVALID`` raised (``DirectTranscription``'s
symbolic set-up does), so a later ``np.sin`` or ``-`` over Expressions would report an "invalid
value" that no value has; the objects carry their own NaNs. ``drake_scalar_arithmetic`` turns
numpy's check off for arrays of objects only: float arithmetic keeps every warning.
"""

import contextlib

import numpy as np


def drake_scalar_arithmetic(*values) -> contextlib.AbstractContextManager:
    """``np.errstate(all="ignore")`` if any of ``values`` is an object array (or a Drake
    scalar), else a context that changes nothing."""
    for value in values:
        if isinstance(value, np.ndarray) and value.dtype == object:
            return np.errstate(all="ignore")
        if type(value).__module__.startswith("pydrake"):
            return np.errstate(all="ignore")
    return contextlib.nullcontext()
