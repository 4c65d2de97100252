"""Generic take / put / concat over per-episode dataclasses (scpipeline.core.batch)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import pytest

from scpipeline.core import batch


@dataclass(frozen=True)
class Inner:
    x: np.ndarray


@dataclass(frozen=True)
class Box:
    a: np.ndarray
    names: list[str]
    inner: Inner
    hist: np.ndarray = field(metadata=batch.axis(1))
    dt: float = field(default=0.1, metadata=batch.SHARED)
    maybe: np.ndarray | None = None


def _box(n: int, offset: int = 0) -> Box:
    i = np.arange(offset, offset + n)
    return Box(
        a=i * 1.5,
        names=[f"e{k}" for k in i],
        inner=Inner(i * 10),
        hist=np.stack([i, -i]),
        dt=0.1,
    )


def test_take_indexes_every_per_episode_field_and_keeps_the_shared_ones() -> None:
    b = _box(5)
    t = batch.take(b, np.array([4, 0, 2]))
    assert t.a.tolist() == [6.0, 0.0, 3.0]
    assert t.names == ["e4", "e0", "e2"]
    assert t.inner.x.tolist() == [40, 0, 20]
    assert t.hist.tolist() == [[4, 0, 2], [-4, 0, -2]]
    assert t.dt == 0.1 and t.maybe is None
    m = batch.take(b, np.array([True, False, True, False, False]))
    assert m.names == ["e0", "e2"] and m.hist.shape == (2, 2)
    s = batch.take(b, slice(1, 3))
    assert s.names == ["e1", "e2"] and s.inner.x.tolist() == [10, 20]


def test_put_is_the_inverse_of_take_and_copies() -> None:
    b = _box(5)
    idx = np.array([1, 3])
    sub = batch.take(_box(5, offset=100), idx)
    out = batch.put(b, idx, sub)
    assert out.a.tolist() == [0.0, 151.5, 3.0, 154.5, 6.0]
    assert out.names == ["e0", "e101", "e2", "e103", "e4"]
    assert out.inner.x.tolist() == [0, 1010, 20, 1030, 40]
    assert out.hist[:, 1].tolist() == [101, -101]
    assert b.a.tolist() == [0.0, 1.5, 3.0, 4.5, 6.0]  # the original is untouched
    np.testing.assert_array_equal(batch.take(out, idx).a, sub.a)


def test_concat_joins_parts_in_order() -> None:
    c = batch.concat([_box(2), _box(3, offset=2)])
    ref = _box(5)
    np.testing.assert_array_equal(c.a, ref.a)
    np.testing.assert_array_equal(c.hist, ref.hist)
    np.testing.assert_array_equal(c.inner.x, ref.inner.x)
    assert c.names == ref.names and c.dt == 0.1
    one = _box(2)
    assert batch.concat([one]) is one
    with pytest.raises(ValueError, match="at least one part"):
        batch.concat([])
    with pytest.raises(ValueError, match="None in some parts"):
        batch.concat([_box(1), dataclasses.replace(_box(1), maybe=np.zeros(1))])


def test_take_refuses_a_field_it_does_not_know() -> None:
    @dataclass(frozen=True)
    class Odd:
        d: dict[str, int]

    with pytest.raises(TypeError, match="dict"):
        batch.take(Odd({"a": 1}), np.array([0]))


@dataclass(frozen=True)
class Grouped:
    pair: tuple[np.ndarray, np.ndarray]
    hist: tuple[np.ndarray, ...] = field(default=(), metadata=batch.axis(1))


def test_a_tuple_is_a_group_of_per_episode_values() -> None:
    i = np.arange(4)
    g = Grouped(pair=(i * 1.0, -i), hist=(np.stack([i, i + 10]),))
    t = batch.take(g, np.array([3, 1]))
    assert isinstance(t.pair, tuple) and len(t.pair) == 2
    assert t.pair[0].tolist() == [3.0, 1.0] and t.pair[1].tolist() == [-3, -1]
    assert t.hist[0].tolist() == [[3, 1], [13, 11]]
    p = batch.put(g, np.array([0]), batch.take(g, np.array([2])))
    assert p.pair[0].tolist() == [2.0, 1.0, 2.0, 3.0] and p.hist[0][:, 0].tolist() == [2, 12]
    c = batch.concat([batch.take(g, slice(0, 1)), batch.take(g, slice(1, 4))])
    assert c.pair[1].tolist() == [0, -1, -2, -3] and c.hist[0].tolist() == g.hist[0].tolist()


class Rows:
    """A per-episode type with its own take and concat (here: it counts the calls)."""

    calls: ClassVar[list[str]] = []

    def __init__(self, x: np.ndarray) -> None:
        self.x = x

    def take(self, idx: object) -> Rows:
        Rows.calls.append("take")
        return Rows(self.x[idx])  # type: ignore[index]

    @staticmethod
    def concat(parts: list[Rows]) -> Rows:
        Rows.calls.append("concat")
        return Rows(np.concatenate([p.x for p in parts]))


@dataclass(frozen=True)
class Holder:
    rows: Rows
    a: np.ndarray


def test_a_nested_type_with_its_own_take_and_concat_is_taken_by_them() -> None:
    Rows.calls.clear()
    h = Holder(Rows(np.arange(5)), np.arange(5) * 2)
    t = batch.take(h, np.array([4, 1]))
    assert t.rows.x.tolist() == [4, 1] and t.a.tolist() == [8, 2]
    c = batch.concat([h, t])
    assert c.rows.x.tolist() == [0, 1, 2, 3, 4, 4, 1]
    assert Rows.calls == ["take", "concat"]
