"""Taking, replacing and concatenating episodes of batched dataclasses, generically.

Every per-episode container of the tool (start states, trajectories, driver traits and
memory, the rollout state, reductions, replay inputs, ...) is a frozen dataclass whose
fields hold one entry per episode along axis 0: numpy arrays ``(B, ...)``, lists of length
``B``, tuples of such values (a fixed group, each of them per episode), nested per-episode
dataclasses, or ``None``. :func:`take`, :func:`put` and :func:`concat` work on any of them
field by field, so a new field is handled without touching them.

A field that is not per-episode (a time step, a table shared by all episodes) is marked
``dataclasses.field(metadata=SHARED)`` and passed through unchanged; a field whose episode
axis is not the first is marked ``metadata=axis(k)``.

A nested value whose type has its own ``take`` method (or ``concat`` static method) is taken
(concatenated) by it: a type that keeps derived arrays or views consistent (the paths of a
crossing with their precomputed segments, a crossing whose rows are all the same) says so
once, and every container holding it follows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any, Final, TypeVar

import numpy as np

__all__ = ["SHARED", "axis", "concat", "put", "take"]

T = TypeVar("T")

#: Field metadata: the value is shared by every episode (passed through as it is).
SHARED: Final[Mapping[str, Any]] = {"batch": "shared"}


def axis(k: int) -> Mapping[str, Any]:
    """Field metadata: the episode axis of this array field is ``k`` (default 0)."""
    return {"batch": "axis", "axis": k}


def _axis(f: dataclasses.Field[Any]) -> int | None:
    """The episode axis of a field (None: shared)."""
    kind = f.metadata.get("batch")
    if kind == "shared":
        return None
    return int(f.metadata["axis"]) if kind == "axis" else 0


_Layout = tuple[tuple[tuple[str, int], ...], tuple[str, ...]]
_LAYOUTS: dict[type, _Layout] = {}


def _layout(cls: type) -> _Layout:
    """The per-episode fields of a dataclass with their episode axes, and the names of its
    constructor's fields (computed once per class: the rollout takes sub-batches often)."""
    layout = _LAYOUTS.get(cls)
    if layout is None:
        fs = dataclasses.fields(cls)
        per_episode = tuple((f.name, ax) for f in fs if (ax := _axis(f)) is not None)
        layout = _LAYOUTS[cls] = (per_episode, tuple(f.name for f in fs if f.init))
    return layout


def _rebuilt(obj: T, changes: dict[str, Any]) -> T:
    """``dataclasses.replace(obj, **changes)``, without its per-call field checks."""
    cls = type(obj)
    kw = {name: getattr(obj, name) for name in _layout(cls)[1]}
    kw.update(changes)
    return cls(**kw)


def _take(value: Any, idx: Any, ax: int) -> Any:
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        return value[idx] if ax == 0 else value[(slice(None),) * ax + (idx,)]
    if isinstance(value, list):
        return [value[i] for i in np.arange(len(value))[idx]]
    if type(value) is tuple:
        return tuple(_take(v, idx, ax) for v in value)
    if callable(getattr(value, "take", None)):
        return value.take(idx)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return take(value, idx)
    raise TypeError(f"cannot take episodes of a {type(value).__name__}")


def take(obj: T, idx: Any) -> T:
    """``obj`` restricted to the episodes ``idx`` (an index array, mask or slice)."""
    per_episode = _layout(type(obj))[0]
    return _rebuilt(obj, {name: _take(getattr(obj, name), idx, ax) for name, ax in per_episode})


def _put(value: Any, idx: Any, sub: Any, ax: int) -> Any:
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        out = value.copy()
        if ax == 0:
            out[idx] = sub
        else:
            index: list[Any] = [slice(None)] * value.ndim
            index[ax] = idx
            out[tuple(index)] = sub
        return out
    if isinstance(value, list):
        out_list = list(value)
        for i, v in zip(np.arange(len(value))[idx], sub, strict=True):
            out_list[i] = v
        return out_list
    if type(value) is tuple:
        return tuple(_put(v, idx, s, ax) for v, s in zip(value, sub, strict=True))
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return put(value, idx, sub)
    raise TypeError(f"cannot put episodes into a {type(value).__name__}")


def put(obj: T, idx: Any, sub: T) -> T:
    """A copy of ``obj`` whose episodes ``idx`` are those of ``sub`` (``take``'s inverse)."""
    per_episode = _layout(type(obj))[0]
    return _rebuilt(
        obj,
        {name: _put(getattr(obj, name), idx, getattr(sub, name), ax) for name, ax in per_episode},
    )


def _concat(values: Sequence[Any], ax: int) -> Any:
    first = values[0]
    if all(v is None for v in values):
        return None
    if any(v is None for v in values):
        raise ValueError("cannot concatenate a field that is None in some parts only")
    if isinstance(first, np.ndarray):
        return np.concatenate(values, axis=ax)
    if isinstance(first, list):
        return [x for v in values for x in v]
    if type(first) is tuple:
        return tuple(_concat(group, ax) for group in zip(*values, strict=True))
    if callable(getattr(type(first), "concat", None)):
        return type(first).concat(list(values))
    if dataclasses.is_dataclass(first) and not isinstance(first, type):
        return concat(values)
    raise TypeError(f"cannot concatenate a {type(first).__name__}")


def concat(parts: Sequence[T]) -> T:
    """The episodes of every part, in order (shared fields from the first part)."""
    if not parts:
        raise ValueError("concat needs at least one part")
    if len(parts) == 1:
        return parts[0]
    per_episode = _layout(type(parts[0]))[0]
    return _rebuilt(
        parts[0], {name: _concat([getattr(p, name) for p in parts], ax) for name, ax in per_episode}
    )
