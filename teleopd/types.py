"""Array type aliases shared by the core, two hot-loop helpers (:func:`all_finite`, :func:`float_list`) and
:func:`fast_frozen_init`, the cheap constructor of the records built every tick."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
"""A float64 numpy array; shapes and units are given by the name and docstring of each use."""


def all_finite(a: FloatArray) -> bool:
    """True when every element of ``a`` (any shape; an empty array counts as finite) is finite.

    The same answer as ``bool(np.all(np.isfinite(a)))``, several times cheaper on small arrays (about
    0.5 us on a 3-vector where the numpy form costs about 5 us): the elements are summed as Python floats,
    and NaN or +-inf anywhere makes the sum non-finite. A non-finite sum of finite elements (an overflow,
    e.g. ``[1e308, 1e308]``) is then settled element by element, so the answer is exact, never
    conservative. Accepts anything ``np.asarray`` turns into a numeric array. Safe in the hot loop.
    """
    values = (a if isinstance(a, np.ndarray) else np.asarray(a, dtype=np.float64)).ravel().tolist()
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


def float_list(a: FloatArray) -> Any:
    """``a.tolist()``: the elements of ``a`` as (nested lists of) Python numbers, for plain-float math.

    For a float64 ndarray this is just ``tolist`` (about 0.2 us on a 3-vector, half the cost of
    ``np.asarray(a, dtype=np.float64).tolist()``); anything else goes through ``np.asarray`` as float64
    first. Safe in the hot loop.
    """
    return (a if isinstance(a, np.ndarray) else np.asarray(a, dtype=np.float64)).tolist()


_T = TypeVar("_T")


def fast_frozen_init(cls: type[_T]) -> type[_T]:
    """Give a frozen dataclass an ``__init__`` that fills ``self.__dict__`` directly (hot-loop records).

    The ``__init__`` that ``dataclass(frozen=True)`` generates sets each field through
    ``object.__setattr__`` (about 0.15 us a field on the development VM); records built every tick
    (law states and outputs, port readings) pay that several times per tick. This decorator, applied
    on top of ``@dataclass(frozen=True)``, replaces it by one with the same signature (same field
    order, same defaults) that stores the values in the instance dictionary. The record stays frozen
    (assignment still raises ``FrozenInstanceError``) and keeps the generated ``__eq__``, ``__repr__``
    and ``__hash__``; ``dataclasses.replace`` goes through the new ``__init__``.

    Refused (TypeError, at import): a class that is not a dataclass, has ``__slots__``, a
    ``__post_init__``, an ``init=False`` field or a ``default_factory`` (none of which this
    shortcut would honour).
    """
    if not dataclasses.is_dataclass(cls) or "__slots__" in cls.__dict__:
        raise TypeError(f"fast_frozen_init: {cls.__name__} must be a dataclass without __slots__")
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"fast_frozen_init: {cls.__name__} has a __post_init__, which would be skipped")
    fields = dataclasses.fields(cls)
    params: list[str] = []
    body: list[str] = []
    defaults: dict[str, Any] = {}
    for f in fields:
        if not f.init or f.default_factory is not dataclasses.MISSING:
            raise TypeError(f"fast_frozen_init: {cls.__name__}.{f.name} is init=False or has a factory")
        if f.default is dataclasses.MISSING:
            params.append(f.name)
        else:
            defaults[f"_default_{f.name}"] = f.default
            params.append(f"{f.name}=_default_{f.name}")
        body.append(f"    d[{f.name!r}] = {f.name}")
    src = f"def __init__(self, {', '.join(params)}):\n    d = self.__dict__\n" + "\n".join(body) + "\n"
    namespace: dict[str, Any] = {}
    exec(src, defaults, namespace)  # the source is built above from the field names only
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__module__ = cls.__module__
    init.__doc__ = f"Fields of {cls.__name__}, in order (see :func:`teleopd.types.fast_frozen_init`)."
    cls.__init__ = init  # type: ignore[method-assign]
    return cls
