"""``evolve``: ``dataclasses.replace`` for the step's frozen state, faster; ``build``: the
constructor, faster."""

from __future__ import annotations

import dataclasses
import pickle
from typing import ClassVar

import pytest

from drivers.frozen import build, evolve
from pipeline.guidance.rowlock import RowLock
from pipeline.step import State


@dataclasses.dataclass(frozen=True)
class Checked:
    x: float

    def __post_init__(self) -> None:
        if self.x < 0:
            raise ValueError("x must not be negative")


def test_evolve_gives_what_replace_gives() -> None:
    s = State(seq=3, course_ref_deg=12.5)
    changes = {"seq": 4, "tick": 9, "accel_mps2": -0.25, "course_ref_deg": None}
    a, b = evolve(s, **changes), dataclasses.replace(s, **changes)  # type: ignore[arg-type]
    assert a == b and type(a) is State
    assert pickle.dumps(a) == pickle.dumps(b)  # the same fields, in the same order
    assert s.seq == 3 and s.course_ref_deg == 12.5  # the original is untouched
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.seq = 5  # type: ignore[misc]


def test_evolve_refuses_a_name_that_is_no_field() -> None:
    with pytest.raises(TypeError, match="RowLock has no field"):
        evolve(RowLock(), e_mm=1.0)


def test_a_class_with_checks_or_slots_is_replaced_through_its_constructor() -> None:
    @dataclasses.dataclass(frozen=True, slots=True)
    class Slotted:
        x: float

    with pytest.raises(ValueError, match="negative"):
        evolve(Checked(1.0), x=-1.0)
    assert evolve(Slotted(1.0), x=2.0) == Slotted(2.0)


def test_a_class_with_fields_the_constructor_does_not_take_goes_through_replace() -> None:
    # a ClassVar, an init=False field: dataclasses.replace refuses to change them (an
    # instance attribute shadowing a ClassVar, a field the constructor resets); evolve
    # must not copy or set them behind its back
    @dataclasses.dataclass(frozen=True)
    class WithClassVar:
        LIMIT: ClassVar[int] = 3
        x: float = 0.0

    @dataclasses.dataclass(frozen=True)
    class WithDerived:
        x: float = 0.0
        n: int = dataclasses.field(init=False, default=0)

    with pytest.raises(TypeError):
        evolve(WithClassVar(1.0), LIMIT=5)
    assert WithClassVar.LIMIT == 3
    d = WithDerived(1.0)
    object.__setattr__(d, "n", 7)  # (what a computed field holds)
    with pytest.raises(ValueError, match="init=False"):
        evolve(d, n=1)
    assert evolve(d, x=2.0) == dataclasses.replace(d, x=2.0)
    # a subclass of a slotted class has a __dict__ but keeps the base's fields in slots
    @dataclasses.dataclass(frozen=True, slots=True)
    class Base:
        x: float = 0.0

    @dataclasses.dataclass(frozen=True)
    class Sub(Base):
        y: float = 0.0

    assert evolve(Sub(1.0, 2.0), y=3.0) == Sub(1.0, 3.0)


def test_build_gives_what_the_constructor_gives() -> None:
    from drivers.nmea import Decoded
    from drivers.samples import GnssFix

    fix = {"t_rx_ns": 5, "seq": 2, "time_utc": "12:00:00.000", "lat_deg": 52.5,
           "lon_deg": -5.25, "alt_m": None, "quality": 4, "satellites": 18, "hdop": 0.6,
           "age_s": 1.0, "speed_mps": 1.5, "course_deg": 90.0, "heading_deg": None,
           "sigma_lat_m": 0.01, "sigma_lon_m": 0.01, "sigma_alt_m": 0.02, "talker": "GN"}
    for cls, values in ((GnssFix, fix), (Decoded, {"kind": "GGA", "talker": "GP"}),
                        (State, {"seq": 3, "course_ref_deg": 12.5}), (RowLock, {})):
        a, b = build(cls, **values), cls(**values)  # type: ignore[arg-type]
        assert a == b and type(a) is cls
        assert list(vars(a).items()) == list(vars(b).items())  # the fields in order
        assert pickle.dumps(a) == pickle.dumps(b)
        with pytest.raises(dataclasses.FrozenInstanceError):
            a.seq = 5  # type: ignore[attr-defined]


def test_build_refuses_what_the_constructor_refuses() -> None:
    from drivers.nmea import Decoded

    with pytest.raises(TypeError, match="unexpected keyword argument 'lat'"):
        build(Decoded, talker="GP", kind="GGA", lat=1.0)
    with pytest.raises(TypeError, match="missing 1 required"):
        build(Decoded, talker="GP")


def test_build_runs_the_constructor_of_a_class_it_cannot_copy() -> None:
    @dataclasses.dataclass(frozen=True)
    class WithList:
        xs: list[int] = dataclasses.field(default_factory=list)

    with pytest.raises(ValueError, match="negative"):
        build(Checked, x=-1.0)
    a, b = build(WithList), build(WithList)
    assert a == WithList() and a.xs is not b.xs  # each its own list
