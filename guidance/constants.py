"""The constants the compiled kernels read (law and observer): one numpy record, fields by name.

``make_constants(params)`` builds it once, from ``LawParams`` and what ``derive`` computes from
it. The field list is generated from those two types, so a parameter added to ``LawParams`` is
readable in every kernel as ``c.<name>`` with no second list to keep in step. Two fields are
translated: ``w_av`` becomes ``w_av_x``, ``w_av_y`` (north, east), and ``speed_law`` becomes the
flag ``cooperative`` (True: eqs. 23-26, False: eqs. 39-41); ``safety_filter`` and ``liveness`` are bool fields.

The kernels take the one-element record array (``Constants.array``, read-only; numba passes it
by pointer) and start with ``c = load_constants(carr[0])``: every field loaded once into a
``ConstantsTuple`` (a named tuple of the same names), so the loops over neighbours read
registers. Read straight from the record, a field is a memory load that LLVM repeats after
calls it cannot see through: 5-14 % slower per neighbour, measured. The functions that take
``c`` are inlined into the kernel before typing (``inline="always"``), so no cached compiled
function has the tuple type in its signature: what keys the cache is the record type, whose
field names and offsets change with any change of the field list.

numba's disk cache keys a compiled function on its own file's time stamp, not on the files it
calls into: after editing ``ft_gain`` or ``load_constants`` here (not the field list, which the
record type carries), delete ``guidance/__pycache__/*.nbi`` so the kernels recompile.

From Python, ``Constants.record`` (a ``numpy.record``, what ``Law.c`` is) gives ``c.d_s`` and is
accepted by the compiled scalar functions too (``bump(d, law.c)``).

Also here, because both kernels apply it: ``ft_gain``, the finite-time power of Theorem 3.
Pure: numpy, numba, math.
"""

from __future__ import annotations

import math
from collections import namedtuple
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Protocol, cast

import numpy as np
from numba import njit, types
from numba.extending import intrinsic
from numpy.typing import NDArray

from .params import Derived, LawParams, derive

# LawParams fields that are not a float, and the record fields that stand for them.
_TRANSLATED: dict[str, tuple[tuple[str, Any], ...]] = {
    "w_av": (("w_av_x", np.float64), ("w_av_y", np.float64)),
    "speed_law": (("cooperative", np.bool_),),
    "safety_filter": (("safety_filter", np.bool_),),  # D18 on/off
    "liveness": (("liveness", np.bool_),),  # D21 on/off
}


def _fields() -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for f in fields(LawParams):
        if f.name in _TRANSLATED:
            out.extend(_TRANSLATED[f.name])
        elif f.type in ("float", float):
            out.append((f.name, np.float64))
        else:  # a new non-float parameter needs a decision here, not a silent omission
            raise TypeError(f"LawParams.{f.name}: no record field for type {f.type!r}")
    out.extend((name, np.float64) for name in Derived._fields)
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise TypeError(f"constants: duplicate field names in {names}")
    return out


_FIELDS = _fields()
FIELD_NAMES: tuple[str, ...] = tuple(n for n, _ in _FIELDS)

CONSTANTS_DTYPE = np.dtype((np.record, np.dtype(_FIELDS, align=True)))
"""One field per float of LawParams and of Derived (same names), plus w_av_x, w_av_y and
cooperative."""

ConstantsArray = NDArray[np.void]

ConstantsTuple: Any = namedtuple("ConstantsTuple", FIELD_NAMES)  # type: ignore[misc]
"""What the kernels hold (``load_constants``): the record's fields, same names, as values."""


class KernelConstants:
    """The static type of ``c`` in the compiled functions (a ``ConstantsTuple``, or the record
    when called from Python): to mypy every field reads as a float."""

    def __getattr__(self, name: str) -> float:
        raise AttributeError(name)


@dataclass(frozen=True)
class Constants:
    """The kernels' constants of one parameter set: ``array`` (1,) read-only record array (what
    the kernels take), ``record`` its element (attribute access: ``record.d_s``)."""

    array: ConstantsArray

    @property
    def record(self) -> Any:
        return self.array[0]


def make_constants(params: LawParams, derived: Derived | None = None) -> Constants:
    """The record for ``params``; ``derived`` is ``derive(params)`` when not given."""
    d = derive(params) if derived is None else derived
    arr = np.zeros(1, CONSTANTS_DTYPE)
    rec = arr[0]
    for name in FIELD_NAMES:
        if name in ("w_av_x", "w_av_y"):
            rec[name] = params.w_av[0 if name == "w_av_x" else 1]
        elif name == "cooperative":
            rec[name] = params.speed_law == "eq24"
        elif name in Derived._fields:
            rec[name] = getattr(d, name)
        else:
            rec[name] = getattr(params, name)
    arr.flags.writeable = False
    return Constants(arr)


class HasConstants(Protocol):
    """Anything bound to a parameter set (a ``guidance.law.Law``): its constants."""

    @property
    def constants(self) -> Constants: ...


ConstantsLike = HasConstants | Constants | ConstantsArray | np.record


def constants_of(c: ConstantsLike) -> ConstantsArray:
    """The record array the kernels take, from a ``Law``, a ``Constants``, the array itself or
    its record (``Law.c``). An array of another dtype is refused by the kernels' typing
    (``load_constants`` types only a record), so it is passed on unchecked: this is per tick."""
    if type(c) is np.ndarray:  # the fast checks first: this runs every tick
        return c
    held = getattr(c, "constants", None)  # a Law
    if isinstance(held, Constants):
        return held.array
    if isinstance(c, Constants):
        return c.array
    if isinstance(c, np.record) and isinstance(c.base, np.ndarray):
        return c.base
    if isinstance(c, np.ndarray):
        return c
    raise TypeError(f"constants: want a Law, Constants or a constants record (array), got {c!r}")


def _load_constants(typingctx: Any, rec: Any) -> Any:
    if not isinstance(rec, types.Record):
        return None
    members = list(rec.members)
    tup = types.NamedTuple([t for _, t in members], ConstantsTuple)  # type: ignore[no-untyped-call]

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        vals = [context.get_getattr(rec, n)(context, builder, rec, args[0], n) for n, _ in members]
        return context.make_tuple(builder, tup, vals)

    return tup(rec), codegen


load_constants = cast("Callable[[Any], KernelConstants]", intrinsic(_load_constants))
"""``ConstantsTuple`` of a constants record, in compiled code: one load per field."""


@njit(cache=True)
def ft_gain(norm: float, power: float) -> float:
    """|x|^(p-1), the scalar factor of the finite-time term x |x|^(p-1) (Theorem 3; eqs. 18, 22,
    27); 0 at x = 0 (docs/spec.md section 5)."""
    if norm <= 0.0:
        return 0.0
    return math.pow(norm, power - 1.0)
