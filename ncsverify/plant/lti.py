"""User LTI plants: from matrices (continuous or discrete) or a python-control ``StateSpace``.

Every plant here is a :class:`~ncsverify.plant.linear.LinearPlant` (one affine piece, one
tracked output row), so it is simulated, discretised and designed for exactly like the shipped
DC servo (docs/method.md §3, §6.1); a plant with several inputs (``B`` with m > 1 columns) is
designed for with the several-input method (docs/method.md §6.1.2).

**Discrete models.** The simulator propagates the plant in continuous time, because the
actuator applies a delayed input *inside* a sample (docs/method.md §4); a discrete model
``x⁺ = Ad x + Bd u`` with period ``dt`` is therefore turned into the continuous model whose ZOH at
``dt`` it is: the real matrix logarithm of ``[[Ad, Bd], [0, 1]]`` divided by ``dt``. It exists
and is unique when no eigenvalue of ``Ad`` lies on the closed negative real axis (a zero or
negative real eigenvalue has no real continuous-time equivalent: such a plant is refused).
The conversion is checked by re-discretising (``expm``) to 1e-9 of the largest entry.

**Campaign tables** (``[plant.model]``, :func:`lti_from_config`): ``A``, ``B`` (a flat list:
one input; a list of n rows of m entries: m inputs), ``C`` (one row) or ``statespace =
"module:attribute"`` (a python-control object, read once when the campaign is parsed and stored
as its matrices), optional ``dt_s``, the input
box ``u_min``/``u_max``, ``du_max_per_s``, state bounds ``x_min``/``x_max`` and names/units
(``state_units``: the margin of the state bounds, I2, is shown in the unit the bounded states
share).
``plant.parameters`` may perturb the entries of the given ``A`` and ``B``, named ``"A[i,j]"``
and ``"B[i]"`` (``"B[i,j]"`` with several inputs; 0-based, in the matrices as given, i.e. of
``Ad``/``Bd`` for a discrete model). With several inputs ``u_min``, ``u_max`` and
``du_max_per_s`` are numbers (every input) or lists of m, and ``input_names``/``input_units``
list one entry per input.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
import scipy.linalg

from ncsverify._validation import _fmt, check_array, check_finite, check_known_keys, check_positive
from ncsverify.errors import ConfigError
from ncsverify.plant.affine import AffinePiece
from ncsverify.plant.base import Constraints
from ncsverify.plant.linear import LinearPlant

__all__ = [
    "COMMON_KEYS",
    "INPUT_KEYS",
    "MODEL_KEYS",
    "continuous_from_discrete",
    "from_statespace",
    "lti_from_config",
    "lti_nominal",
    "lti_plant",
    "model_bounds",
    "resolve_statespace",
]

#: Keys of the model table shared by the LTI and the PWA table plants (bounds, names, units).
COMMON_KEYS = (
    "C", "u_min", "u_max", "du_max_per_s", "x_min", "x_max", "state_names", "input_name",
    "output_name", "output_unit", "input_unit", "label", "state_units",
)  # fmt: skip
#: Per-input names and units of an LTI plant with several inputs (docs/method.md §6.1.2).
INPUT_KEYS = ("input_names", "input_units")
MODEL_KEYS = ("A", "B", "dt_s", "statespace", *COMMON_KEYS, *INPUT_KEYS)

_ENTRY = re.compile(r"^(A)\[(\d+),(\d+)\]$|^(B)\[(\d+)\]$|^(B)\[(\d+),(\d+)\]$")


def continuous_from_discrete(
    Ad: np.ndarray, Bd: np.ndarray, dt_s: float, *, where: str = "plant.model"
) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` whose exact ZOH at ``dt_s`` is ``(Ad, Bd)`` (module docstring); ``Bd``
    (n,) or (n, m), ``B`` of the same shape: the logarithm of ``[[Ad, Bd], [0, I]]``.

    Raises ConfigError naming ``where`` when ``Ad`` has an eigenvalue on the closed negative
    real axis (no real logarithm) or the round trip does not reproduce the model.
    """
    dt = check_positive(f"{where}.dt_s", dt_s)
    n = Ad.shape[0]
    eig = np.linalg.eigvals(Ad)
    bad = eig[(np.abs(eig.imag) <= 1e-12 * max(1.0, float(np.abs(eig).max()))) & (eig.real <= 0)]
    if bad.size:
        raise ConfigError(
            f"{where}.A: the discrete model has the eigenvalue {bad[0].real:.6g} on the closed "
            f"negative real axis, so no continuous-time plant has it as its ZOH; the simulator "
            f"needs one (delayed inputs act inside a sample): give the continuous model instead"
        )
    Bm = np.asarray(Bd, dtype=float).reshape(n, -1)
    m = Bm.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = Ad
    M[:n, n:] = Bm
    M[n:, n:] = np.eye(m)
    with warnings.catch_warnings():
        # scipy warns when its error estimate is loose; the round trip below is the check.
        warnings.simplefilter("ignore")
        L = scipy.linalg.logm(M)
    L = np.asarray(L)
    scale = max(1.0, float(np.abs(L).max()))
    if np.iscomplexobj(L):
        if float(np.abs(L.imag).max()) > 1e-9 * scale:
            raise ConfigError(f"{where}: the discrete model has no real continuous-time equivalent")
        L = L.real
    back = scipy.linalg.expm(L)
    if float(np.abs(back - M).max()) > 1e-9 * max(1.0, float(np.abs(M).max())):
        raise ConfigError(
            f"{where}: the continuous-time equivalent of the discrete model is inaccurate "
            f"(ZOH round trip off by {float(np.abs(back - M).max()):.3g})"
        )
    B = L[:n, n:] / dt
    return L[:n, :n] / dt, B[:, 0] if np.ndim(Bd) == 1 else B


def _inputs(where: str, B: Any, n: int) -> np.ndarray:
    """``B`` as (n,) for one input (a flat list or one column) or (n, m), m > 1, for several
    (a list of rows)."""
    arr = check_array(f"{where}.B", B)
    if arr.ndim == 2 and arr.shape[0] == n and arr.shape[1] > 1:
        return arr
    return _one_input(where, B, n)


def _one_input(where: str, B: Any, n: int) -> np.ndarray:
    arr = check_array(f"{where}.B", B)
    if arr.ndim == 2 and arr.shape[0] == n and arr.shape[1] != 1:
        raise ConfigError(
            f"{where}.B has {arr.shape[1]} input columns; a PWA table plant has one input "
            f"(the method for several inputs is derived for one affine piece, an LTI plant, "
            f"docs/method.md §6.1.2)"
        )
    if arr.shape not in ((n,), (n, 1)):
        raise ConfigError(f"{where}.B must have shape ({n},) or ({n}, 1), got {arr.shape}")
    return arr.reshape(n)


def _one_output(where: str, C: Any, n: int) -> np.ndarray:
    arr = check_array(f"{where}.C", C)
    if arr.ndim == 2 and arr.shape[1] == n and arr.shape[0] != 1:
        raise ConfigError(
            f"{where}.C has {arr.shape[0]} rows; give the one tracked output as a row (the "
            f"reference and the steady state (docs/method.md §6.3) are for one output)"
        )
    if arr.shape not in ((n,), (1, n)):
        raise ConfigError(f"{where}.C must have shape ({n},) or (1, {n}), got {arr.shape}")
    return arr.reshape(n)


def _input_bound(where: str, key: str, value: Any, m: int) -> Any:
    """An input bound as given: a number for one input (or a one-entry list), a number
    (broadcast) or a list of ``m`` numbers for several."""
    if np.ndim(value) == 0:
        # Several inputs: a number bounds every input (checked by Constraints).
        return value if m == 1 else np.full(m, check_array(f"{where}.{key}", value, finite=False))
    arr = check_array(f"{where}.{key}", value, shape=(None,), finite=False)
    if arr.shape != (m,):
        raise ConfigError(f"{where}.{key} must be a number or a list of {m} entries (one per "
                          f"input), got {_fmt(value)}")  # fmt: skip
    return float(arr[0]) if m == 1 else arr


def model_bounds(where: str, n: int, model: Mapping[str, Any], *, m: int = 1) -> Constraints:
    """The input box, rate bound and state bounds of a model table (states unbounded where
    ``x_min``/``x_max`` are not given); with ``m`` > 1 inputs each input bound is a number
    (broadcast) or a list of ``m``."""
    for key in ("u_min", "u_max"):
        if key not in model:
            raise ConfigError(f"{where}.{key} is required (the input box (30) of Problem 2)")
    inputs = {key: _input_bound(where, key, model.get(key, np.inf), m)
              for key in ("u_min", "u_max", "du_max_per_s")}  # fmt: skip
    bounds = {}
    for key, default in (("x_min", -np.inf), ("x_max", np.inf)):
        value = model.get(key, default)
        arr = check_array(f"{where}.{key}", value, finite=False)
        if arr.ndim == 0:
            arr = np.full(n, float(arr))
        if arr.shape != (n,):
            raise ConfigError(f"{where}.{key} must have {n} entries, got {_fmt(value)}")
        bounds[key] = arr
    try:
        return Constraints(**inputs, **bounds)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _names(where: str, model: Mapping[str, Any], n: int) -> dict[str, Any]:
    names = model.get("state_names", [f"x{i + 1}" for i in range(n)])
    if not isinstance(names, (list, tuple)) or len(names) != n:
        raise ConfigError(f"{where}.state_names must list {n} names, got {_fmt(names)}")
    out: dict[str, Any] = {"state_names": tuple(str(s) for s in names)}
    units = model.get("state_units", [])
    if not isinstance(units, (list, tuple)) or (units and len(units) != n) or not all(
        isinstance(u, str) for u in units
    ):
        raise ConfigError(f"{where}.state_units must list {n} unit strings, got {_fmt(units)}")
    out["state_units"] = tuple(units)
    for key, default in (("input_name", "u"), ("output_name", "y"), ("output_unit", ""),
                         ("input_unit", ""), ("label", "user LTI plant")):  # fmt: skip
        value = model.get(key, default)
        if not isinstance(value, str):
            raise ConfigError(f"{where}.{key} must be a string, got {_fmt(value)}")
        out[key] = value
    return out


def _input_names(where: str, model: Mapping[str, Any], m: int) -> dict[str, Any]:
    """``input_names``/``input_units`` of a plant with ``m`` > 1 inputs (defaults: ``u1..um``
    and ``input_unit`` for each); refused for one input (``input_name``, ``input_unit``)."""
    if m == 1:
        for key in INPUT_KEYS:
            if key in model:
                raise ConfigError(f"{where}.{key} is for several inputs; B has one column (use "
                                  f"{key[:-1]})")  # fmt: skip
        return {}
    out = {}
    defaults = {"input_names": [f"u{i + 1}" for i in range(m)],
                "input_units": [str(model.get("input_unit", ""))] * m}  # fmt: skip
    for key in INPUT_KEYS:
        value = model.get(key, defaults[key])
        if not isinstance(value, (list, tuple)) or len(value) != m or not all(
            isinstance(v, str) for v in value
        ):
            raise ConfigError(f"{where}.{key} must list {m} strings (one per column of B), got "
                              f"{_fmt(value)}")  # fmt: skip
        out[key] = tuple(value)
    return out


def lti_plant(
    A: Any,
    B: Any,
    C: Any,
    *,
    dt_s: float | None = None,
    where: str = "plant.model",
    **options: Any,
) -> LinearPlant:
    """A :class:`LinearPlant` from matrices.

    Parameters
    ----------
    A : (n, n); B : (n,) or (n, 1), or (n, m) for m inputs; C : (n,) or (1, n)
        Continuous-time ``ẋ = A x + B u``, or discrete ``x⁺ = A x + B u`` when ``dt_s`` is
        given (converted, module docstring); output ``y = C x``.
    dt_s : float, optional
        Sampling period of a discrete model, seconds (any value: the campaign's ``Ts`` is the
        controller's, the model is resampled at it).
    options
        ``u_min``, ``u_max`` (required), ``du_max_per_s``, ``x_min``, ``x_max``,
        ``state_names``, ``state_units``, ``input_name``, ``output_name``, ``output_unit``,
        ``input_unit``, ``label``.
    """
    check_known_keys(where, options, (*COMMON_KEYS, *INPUT_KEYS))
    A_arr = check_array(f"{where}.A", A, shape=(None, None))
    n = A_arr.shape[0]
    if A_arr.shape != (n, n) or n == 0:
        raise ConfigError(f"{where}.A must be square, got shape {A_arr.shape}")
    B_arr = _inputs(where, B, n)
    C_vec = _one_output(where, C, n)
    if dt_s is not None:
        A_arr, B_arr = continuous_from_discrete(A_arr, B_arr, dt_s, where=where)
    m = 1 if B_arr.ndim == 1 else B_arr.shape[1]
    names = {**_names(where, options, n), **_input_names(where, options, m)}
    piece = AffinePiece(A=A_arr, B=B_arr.reshape(n, m), f=np.zeros(n), name=names["label"])
    return LinearPlant(piece=piece, C=C_vec, constraints=model_bounds(where, n, options, m=m),
                       **names)  # fmt: skip


def from_statespace(sys: Any, *, where: str = "plant.model", **options: Any) -> LinearPlant:
    """A :class:`LinearPlant` from a python-control ``StateSpace`` (or anything with ``A``,
    ``B``, ``C``, ``D`` and ``dt``: 0 continuous, a number of seconds discrete).

    ``D`` must be zero (no feedthrough: the controller's measurement is the state); its
    state, input and output labels are the default names (several inputs: ``input_names``).
    """
    try:
        A, B, C, D = (np.asarray(getattr(sys, k), dtype=float) for k in ("A", "B", "C", "D"))
        dt = sys.dt
    except (AttributeError, TypeError, ValueError) as exc:
        raise ConfigError(
            f"{where}: expected a python-control StateSpace (A, B, C, D, dt), got "
            f"{type(sys).__name__}"
        ) from exc
    if np.any(D != 0.0):
        raise ConfigError(
            f"{where}: D must be zero (no direct feedthrough), got {_fmt(D.tolist())}"
        )
    if dt is True or dt is None:
        raise ConfigError(f"{where}: the StateSpace has an unspecified sampling time (dt={dt})")
    labels: dict[str, Any] = {}
    several = B.ndim == 2 and B.shape[1] > 1
    for attr, key in (("state_labels", "state_names"),
                      ("input_labels", "input_names" if several else "input_name"),
                      ("output_labels", "output_name")):  # fmt: skip
        value = getattr(sys, attr, None)
        if value is not None and key not in options:
            labels[key] = list(value) if key in ("state_names", "input_names") else str(value[0])
    dt_s = None if float(dt) == 0.0 else float(dt)
    return lti_plant(A, B, C, dt_s=dt_s, where=where, **{**labels, **options})


def _matrices(where: str, model: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    if "A" not in model or "B" not in model or "C" not in model:
        raise ConfigError(f"{where} needs A, B and C (or statespace = 'module:attribute')")
    A = check_array(f"{where}.A", model["A"], shape=(None, None))
    return A, _inputs(where, model["B"], A.shape[0])


def lti_nominal(model: Mapping[str, Any], *, where: str = "plant.model") -> dict[str, float]:
    """The entries ``plant.parameters`` may perturb: ``"A[i,j]"`` and ``"B[i]"`` (one input)
    or ``"B[i,j]"`` (several) -> value."""
    A, B = _matrices(where, model)
    out = {f"A[{i},{j}]": float(A[i, j]) for i in range(A.shape[0]) for j in range(A.shape[1])}
    if B.ndim == 2:
        out.update({f"B[{i},{j}]": float(B[i, j]) for i in range(B.shape[0])
                    for j in range(B.shape[1])})  # fmt: skip
    else:
        out.update({f"B[{i}]": float(B[i]) for i in range(B.shape[0])})
    return out


def lti_from_config(
    model: Mapping[str, Any], overrides: Mapping[str, float] | None = None, *,
    where: str = "plant.model",
) -> LinearPlant:  # fmt: skip
    """The plant of a ``[plant.model]`` table with matrix entries replaced by ``overrides``
    (absolute values, names as :func:`lti_nominal`). A ``statespace`` reference must have been
    resolved into matrices first (:func:`resolve_statespace`)."""
    check_known_keys(where, model, MODEL_KEYS)
    if "statespace" in model:
        raise ConfigError(f"{where}.statespace must be resolved before building the plant")
    A, B = _matrices(where, model)
    A, B = A.copy(), B.copy()
    for name, value in (overrides or {}).items():
        m = _ENTRY.match(name)
        if m is None or (m.group(4) and B.ndim == 2) or (m.group(6) and B.ndim == 1):
            want = "'B[i,j]'" if B.ndim == 2 else "'B[i]'"
            raise ConfigError(f"plant.parameters.{name}: expected 'A[i,j]' or {want}")
        v = check_finite(f"plant.parameters.{name}", value)
        if m.group(1):
            i, j = int(m.group(2)), int(m.group(3))
            if i >= A.shape[0] or j >= A.shape[1]:
                raise ConfigError(f"plant.parameters.{name}: A is {A.shape[0]}x{A.shape[1]}")
            A[i, j] = v
        elif m.group(6):
            i, j = int(m.group(7)), int(m.group(8))
            if i >= B.shape[0] or j >= B.shape[1]:
                raise ConfigError(f"plant.parameters.{name}: B is {B.shape[0]}x{B.shape[1]}")
            B[i, j] = v
        else:
            i = int(m.group(5))
            if i >= B.shape[0]:
                raise ConfigError(f"plant.parameters.{name}: B has {B.shape[0]} entries")
            B[i] = v
    options = {k: v for k, v in model.items() if k in (*COMMON_KEYS, *INPUT_KEYS) and k != "C"}
    dt = model.get("dt_s")
    return lti_plant(A, B, model["C"], dt_s=None if dt is None else float(dt), where=where,
                     **options)  # fmt: skip


def resolve_statespace(model: Mapping[str, Any], *, where: str = "plant.model") -> dict[str, Any]:
    """A model table with ``statespace = "module:attribute"`` replaced by the object's
    matrices (``A``, ``B``, ``C``, ``dt_s``) and default names, so the campaign's runs need no
    user code (the reference is imported here, once: ``ncsverify.usercode``)."""
    if "statespace" not in model:
        return dict(model)
    from ncsverify.usercode import load_object

    for key in ("A", "B", "C", "dt_s"):
        if key in model:
            raise ConfigError(f"{where}.{key} conflicts with {where}.statespace (give one)")
    obj = load_object(f"{where}.statespace", model["statespace"])
    if callable(obj) and not hasattr(obj, "A"):
        obj = obj()
    rest = {k: v for k, v in model.items() if k != "statespace"}
    plant = from_statespace(obj, where=f"{where}.statespace", **rest)
    A, B = np.asarray(obj.A, dtype=float), np.asarray(obj.B, dtype=float)
    B = B.reshape(-1) if plant.n_u == 1 else B
    out: dict[str, Any] = {"A": A.tolist(), "B": B.tolist(), "C": plant.C.tolist(), **rest}
    if float(obj.dt) != 0.0:
        out["dt_s"] = float(obj.dt)
    out.setdefault("state_names", list(plant.state_names))
    if plant.n_u == 1:
        out.setdefault("input_name", plant.input_name)
    else:
        out.setdefault("input_names", list(plant.input_names))
    out.setdefault("output_name", plant.output_name)
    return out
