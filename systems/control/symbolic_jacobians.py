"""Compiled Euler Jacobians of a ``DynamicsModel``, derived by Drake's symbolic differentiation.

``EulerDiscretization.jacobians`` takes ``A = I + dt df/dx`` and ``B = dt df/du`` along a horizon
from one ``AutoDiffXd`` evaluation of the model: object arrays through numpy, most of a DDP
iteration's time. ``compile_jacobians`` derives the same matrices once per model instead:

1. ``model.dynamics`` is evaluated on ``pydrake.symbolic`` variables for the state, the control
   *and the parameters* (so the kernel reads the parameter array at every call, as the model's
   ``compiled_dynamics`` does: the expert changes it in place when a disturbance tells it);
2. ``pydrake.symbolic.Jacobian`` differentiates it with respect to ``[x; u]``;
3. ``pydrake.symbolic.to_sympy`` converts the entries, ``sympy.cse`` shares their common
   subexpressions, and sympy's ``PythonCodePrinter`` writes them as scalar Python (``math.``
   functions; floats printed with ``repr``, so no constant loses a bit);
4. the printed code becomes the body of a ``numba.njit`` kernel looping over the knots.

The kernel's type is ``(states (N, n), controls (N, m), parameters (p,), time_step,
a_out (N, n, n), b_out (N, n, m)) -> None`` (C-contiguous float64 arrays, written in place). It
computes the derivatives the autodiff path does, in a different order of floating-point
operations, so the two agree to rounding (a few ``1e-15`` relative on the cart-pole; the tests
require ``1e-12``), not bit for bit.
Subexpressions of the parameters alone are computed once per call, before the loop.

Any model whose ``dynamics(x, u, parameters)`` is written generically over the scalar type
(``np.sin`` on ``Expression`` arrays and the like) qualifies; one that is not (it converts to
float, branches on a value, or calls something without a symbolic form) raises
``SymbolicJacobianError`` naming the model. Kernels are cached per model class and sizes within
a process, so building many controllers compiles once: this assumes a class's dynamics are one
formula for all its instances (their differences live in the parameter vector).
"""

import math
import threading
import time
from collections.abc import Callable

import numba
import numpy as np
from pydrake import symbolic

__all__ = ["JACOBIANS_SIGNATURE", "SymbolicJacobianError", "compile_jacobians", "build_times"]

JACOBIANS_SIGNATURE = numba.void(
    numba.float64[:, ::1],
    numba.float64[:, ::1],
    numba.float64[::1],
    numba.float64,
    numba.float64[:, :, ::1],
    numba.float64[:, :, ::1],
)
"""``(states (N, n), controls (N, m), parameters (p,), time_step, a_out (N, n, n),
b_out (N, n, m)) -> None``, all arrays C-contiguous float64."""


class SymbolicJacobianError(TypeError):
    """A model's dynamics cannot be evaluated or differentiated on symbolic variables."""


def _printer():
    """sympy's Python printer with floats written exactly (``repr``) and ``math.`` functions."""
    from sympy.printing.pycode import PythonCodePrinter

    class Printer(PythonCodePrinter):
        def _print_Float(self, expr) -> str:  # noqa: N802 (sympy's printer naming)
            return repr(float(expr))

    return Printer({"fully_qualified_modules": True, "standard": "python3"})


_CACHE: dict[tuple, Callable[..., None]] = {}
_CACHE_LOCK = threading.Lock()
_BUILD_SECONDS: dict[tuple, float] = {}


def build_times() -> dict[tuple, float]:
    """``(model class, n, m, p) -> seconds`` its kernel took to derive and compile, for every
    kernel built in this process."""
    return dict(_BUILD_SECONDS)


def compile_jacobians(model, parameters: np.ndarray | None = None) -> Callable[..., None]:
    """The model's compiled Euler Jacobian kernel (``JACOBIANS_SIGNATURE``), built once per
    process for each model class and sizes.

    Args:
        model: A ``systems.plants.model.DynamicsModel`` whose ``dynamics`` accepts object arrays
            of ``pydrake.symbolic.Expression``.
        parameters: Only its length is used (default the model's ``default_parameters()``).

    Returns:
        ``kernel(states, controls, parameters, time_step, a_out, b_out)`` writing
        ``A = I + dt df/dx`` into ``a_out`` and ``B = dt df/du`` into ``b_out`` at each knot.

    Raises:
        SymbolicJacobianError: the dynamics fail on symbolic variables, return something that
            is not ``n`` expressions, or have entries sympy cannot take.
    """
    if parameters is None:
        parameters = model.default_parameters()
    key = (type(model), int(model.num_states), int(model.num_controls), len(parameters))
    with _CACHE_LOCK:
        kernel = _CACHE.get(key)
        if kernel is None:
            start = time.perf_counter()
            kernel = _build_kernel(model, *key[1:])
            _BUILD_SECONDS[key] = time.perf_counter() - start
            _CACHE[key] = kernel
    return kernel


def _build_kernel(model, n: int, m: int, p: int) -> Callable[..., None]:
    """Derives, prints and compiles one kernel (no caching)."""
    import sympy  # imported on the first build only: about 0.3 s

    name = type(model).__name__
    x = [symbolic.Variable(f"x_{i}") for i in range(n)]
    u = [symbolic.Variable(f"u_{i}") for i in range(m)]
    q = [symbolic.Variable(f"p_{i}") for i in range(p)]
    jacobian = _symbolic_jacobian(model, name, x, u, q)
    memo: dict = {}
    for group in (x, u, q):
        for variable in group:
            symbol = sympy.Symbol(variable.get_name(), real=True)
            memo[variable.get_id()] = symbol
            memo[symbol] = variable
    # 1.0 * y and -1.0 * y are y and -y exactly: the printed code is shorter, the values equal.
    units = {sympy.Float(1.0): sympy.Integer(1), sympy.Float(-1.0): sympy.Integer(-1)}
    try:
        entries = [
            sympy.sympify(symbolic.to_sympy(e, memo=memo)).xreplace(units) for e in jacobian.flat
        ]
    except (NotImplementedError, TypeError, ValueError) as error:
        raise SymbolicJacobianError(
            f"{name}.dynamics: its symbolic Jacobian has an entry sympy cannot take ({error})"
        ) from error
    try:
        source = _kernel_source(entries, n, m, p)
        namespace: dict = {"math": math}
        exec(compile(source, f"<{name} symbolic Jacobians>", "exec"), namespace)  # noqa: S102
        # error_model="numpy": a division by zero gives inf or nan, as autodiff does.
        return numba.njit(JACOBIANS_SIGNATURE, error_model="numpy")(namespace["jacobians"])
    except Exception as error:  # sympy's printer or numba met a function they cannot take
        raise SymbolicJacobianError(
            f"{name}.dynamics: its symbolic Jacobian could not be printed or compiled "
            f"({type(error).__name__}: {error})"
        ) from error


def _symbolic_jacobian(model, name: str, x, u, q) -> np.ndarray:
    """``d model.dynamics / d[x; u]`` on symbolic variables, ``(n, n + m)`` Expressions."""
    n = len(x)

    def expressions(variables):
        return np.array([symbolic.Expression(v) for v in variables], dtype=object)

    try:
        # numpy's object sin/cos on an Expression raise a floating-point status flag, not a
        # value error; the flag is meaningless here.
        with np.errstate(all="ignore"):
            xdot = model.dynamics(expressions(x), expressions(u), expressions(q))
        xdot = np.asarray(xdot, dtype=object).reshape(-1)
        if xdot.shape != (n,):
            raise ValueError(f"returned {xdot.shape[0]} entries for {n} states")
        xdot = np.array([_expression(e) for e in xdot], dtype=object)
        return symbolic.Jacobian(xdot, np.array(x + u, dtype=object))
    except Exception as error:  # the model's own code: anything it raises means "not symbolic"
        raise SymbolicJacobianError(
            f"{name}.dynamics cannot be differentiated symbolically: write it generically over "
            f"the scalar type (pydrake.symbolic.Expression arrays) or leave compiled_jacobians "
            f"unset ({type(error).__name__}: {error})"
        ) from error


def _expression(value) -> symbolic.Expression:
    """``value`` as an Expression (Expression has no copy constructor)."""
    return value if isinstance(value, symbolic.Expression) else symbolic.Expression(value)


def _kernel_source(entries: list, n: int, m: int, p: int) -> str:
    """The kernel's Python source: parameters read once, then one loop over the knots."""
    import sympy

    printer = _printer()
    replacements, reduced = sympy.cse(entries, symbols=sympy.numbered_symbols("t_"))
    parameter_symbols = {sympy.Symbol(f"p_{i}", real=True) for i in range(p)}
    invariant = set(parameter_symbols)  # symbols whose value is the same at every knot
    before, inside = [], []
    for symbol, expression in replacements:
        line = f"{symbol} = {printer.doprint(expression)}"
        if expression.free_symbols <= invariant:
            invariant.add(symbol)
            before.append(line)
        else:
            inside.append(line)
    lines = [
        "def jacobians(states, controls, parameters, time_step, a_out, b_out):",
        "    count = states.shape[0]",
        f"    if (states.shape[1] != {n} or controls.shape[0] != count"
        f" or controls.shape[1] != {m} or parameters.shape[0] != {p}"
        f" or a_out.shape != (count, {n}, {n}) or b_out.shape != (count, {n}, {m})):",
        f"        raise ValueError('the Jacobian kernel of n = {n}, m = {m}, p = {p} takes "
        f"states (N, {n}), controls (N, {m}), parameters ({p},), a_out (N, {n}, {n}) and "
        f"b_out (N, {n}, {m})')",
    ]
    lines += [f"    p_{i} = parameters[{i}]" for i in range(p)]
    lines += [f"    {line}" for line in before]
    lines.append("    for k in range(count):")
    lines += [f"        x_{i} = states[k, {i}]" for i in range(n)]
    lines += [f"        u_{j} = controls[k, {j}]" for j in range(m)]
    lines += [f"        {line}" for line in inside]
    for index, expression in enumerate(reduced):
        row, column = divmod(index, n + m)
        target = f"a_out[k, {row}, {column}]" if column < n else f"b_out[k, {row}, {column - n}]"
        value = f"time_step * ({printer.doprint(expression)})"
        if expression.is_zero:
            value = "1.0" if column == row else "0.0"
        elif column == row:
            value = f"{value} + 1.0"
        lines.append(f"        {target} = {value}")
    return "\n".join(lines) + "\n"
