"""Runtime parameter dataclasses (TrackerParams, RegistrationParams, ...) without defaults of their own.

A params field named like a key of a config section takes that key's default from `schema.py`, the
one source of defaults (`schema_defaults`), and a factory fills it from the section by the same
name (`from_section`). A params field with a default of its own that shadows a config key is a
TypeError at import time, so the two cannot drift apart again.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from pydantic import BaseModel

T = TypeVar("T")


def schema_default(section: type[BaseModel], key: str) -> Any:
    """The schema's default of `section.key` (for a params field whose name carries its section)."""
    return section.model_fields[key].get_default(call_default_factory=True)


def schema_defaults(*sections: type[BaseModel]):
    """Class decorator, written under `@dataclass`: every annotated field named like a key of one of
    `sections` gets that key's schema default (a name in two sections is refused)."""

    def wrap(cls: type[T]) -> type[T]:
        for name in cls.__dict__.get("__annotations__", {}):
            owners = [s for s in sections if name in s.model_fields]
            if not owners:
                continue
            if len(owners) > 1:
                raise TypeError(f"{cls.__name__}.{name}: a key of {', '.join(s.__name__ for s in owners)}: name the section")
            if name in cls.__dict__:
                raise TypeError(f"{cls.__name__}.{name}: its default lives in config/schema.py ({owners[0].__name__})")
            info = owners[0].model_fields[name]
            if info.default_factory is not None:
                setattr(cls, name, dataclasses.field(default_factory=info.default_factory))
            else:
                setattr(cls, name, info.default)
        return cls

    return wrap


def from_section(cls: type[T], section: BaseModel, **values: Any) -> T:
    """`cls` with every field named like a key of `section` taken from it, then `values`."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    data = {k: getattr(section, k) for k in type(section).model_fields if k in names}
    return cls(**{**data, **values})
