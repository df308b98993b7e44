"""A faster ``dataclasses.replace`` (and constructor) for the frozen dataclasses a 5 Hz
step and the 10 Hz GNSS parser carry.

``dataclasses.replace`` walks the class's fields and runs the constructor, which sets
each field through ``object.__setattr__``; :func:`evolve` copies the instance's
attributes and sets the changed ones: the same object (equal, and pickled to the same
bytes) at a fraction of the cost. For plain frozen dataclasses; a class with a
``__post_init__`` (its checks must run), ``__slots__`` (in it or a base), a ``ClassVar``
or ``InitVar`` or an ``init=False`` field (which ``replace`` refuses to change, or
resets) goes through ``dataclasses.replace``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


def evolve(obj: T, **changes: Any) -> T:
    """``obj`` with the fields in ``changes`` replaced.

    :raises TypeError: a name in ``changes`` is not one of the dataclass's fields.
    """
    cls = type(obj)
    if not changes.keys() <= cls.__dataclass_fields__.keys():  # type: ignore[attr-defined]
        unknown = sorted(set(changes) - set(cls.__dataclass_fields__))  # type: ignore[attr-defined]
        raise TypeError(f"{cls.__name__} has no field(s) {', '.join(unknown)}")
    plain = _PLAIN.get(cls)
    if plain is None:
        plain = _PLAIN[cls] = _is_plain(cls)
    if not plain:
        return dataclasses.replace(obj, **changes)  # type: ignore[type-var]
    new = object.__new__(cls)
    attrs = new.__dict__
    attrs.update(obj.__dict__)
    attrs.update(changes)
    return new


def build(cls: type[T], /, **values: Any) -> T:
    """``cls(**values)`` for a frozen dataclass, without its ``__init__`` setting each
    field through ``object.__setattr__``: the same object (equal, the same ``__dict__``
    in field order, pickled to the same bytes). A class :func:`evolve` would not copy,
    or one with a ``default_factory``, goes through its constructor.

    :raises TypeError: a name in ``values`` is not a field, or a field without a
        default is missing (as the constructor would).
    """
    template = _TEMPLATES.get(cls)
    if template is None:
        template = _TEMPLATES[cls] = _template(cls)
    if template is _NO_TEMPLATE:
        return cls(**values)
    defaults, required = template
    if not values.keys() <= defaults.keys() or not required <= values.keys():
        return cls(**values)  # (raises the constructor's TypeError)
    new = object.__new__(cls)
    attrs = new.__dict__
    attrs.update(defaults)
    attrs.update(values)
    return new


_PLAIN: dict[type, bool] = {}  # by class: whether evolve may copy an instance's __dict__


def _is_plain(cls: type) -> bool:
    """Every field of ``cls`` an ordinary constructor argument held in the instance's
    ``__dict__``, and no ``__post_init__``."""
    every = cls.__dataclass_fields__  # type: ignore[attr-defined]
    fields = dataclasses.fields(cls)  # (without the ClassVar and InitVar pseudo-fields)
    return (not hasattr(cls, "__post_init__") and len(fields) == len(every)
            and all(f.init for f in fields)
            and not any("__slots__" in vars(k) for k in cls.__mro__))


_Template = tuple[dict[str, Any], frozenset[str]]
_NO_TEMPLATE: _Template = ({}, frozenset())
#: by class: its fields in order with their defaults (a required one's: None, always
#: given), and the required ones; or _NO_TEMPLATE
_TEMPLATES: dict[type, _Template] = {}


def _template(cls: type) -> _Template:
    if not _is_plain(cls):
        return _NO_TEMPLATE
    defaults: dict[str, Any] = {}
    required = set()
    for f in dataclasses.fields(cls):
        if f.default_factory is not dataclasses.MISSING:
            return _NO_TEMPLATE
        if f.default is dataclasses.MISSING:
            required.add(f.name)
        defaults[f.name] = None if f.default is dataclasses.MISSING else f.default
    return defaults, frozenset(required)
