"""Registration by name, shared by the shields and the tasks (``apf_envs.shield``,
``apf_envs.tasks``): one class per name, a protocol checked at registration, a read-only
live view, built-ins that cannot be removed."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from types import MappingProxyType


class Registry:
    """Classes of one ``kind`` ("shield", "task") by name.

    built_as: how a class is called ("cls(scene)"), for the error messages; check(name, cls):
    raises ``ValueError`` naming what ``cls`` lacks (the protocol); reserved: names that
    cannot be registered, with the reason.
    """

    def __init__(self, kind: str, built_as: str, check: Callable[[str, type], None],
                 reserved: dict[str, str] | None = None):
        self.kind, self.built_as, self._check = kind, built_as, check
        self._reserved = dict(reserved or {})
        self._classes: dict[str, type] = {}
        self._builtins: set[str] = set()
        self.view = MappingProxyType(self._classes)  # read-only, live

    def register(self, name: str, cls: type, builtin: bool = False) -> type:
        """Register ``cls`` as ``name``; returns ``cls``. Refuses (``ValueError``) a name that is
        not an identifier, a reserved or taken name, a non-class and a class ``check`` refuses."""
        kind = self.kind
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"a {kind} name must be an identifier string, got {name!r}")
        if name in self._reserved:
            raise ValueError(self._reserved[name])
        if name in self._classes:
            raise ValueError(f"{kind} {name!r} is already registered ({self._classes[name].__qualname__}); "
                             f"registered: {self.names()}")
        if not inspect.isclass(cls):
            raise ValueError(f"{kind} {name!r} must be a class built as {self.built_as}, got {cls!r}")
        self._check(name, cls)
        self._classes[name] = cls
        if builtin:
            self._builtins.add(name)
        return cls

    def unregister(self, name: str) -> None:
        """Remove a class added with ``register`` (the built-ins stay)."""
        if name in self._builtins:
            raise ValueError(f"the built-in {self.kind} {name!r} cannot be unregistered")
        if name not in self._classes:
            raise ValueError(f"{self.kind} {name!r} is not registered; registered: {self.names()}")
        del self._classes[name]

    def names(self) -> tuple[str, ...]:
        """The registered names, in registration order (the built-ins first)."""
        return tuple(self._classes)

    def __contains__(self, name) -> bool:
        return name in self._classes

    def __getitem__(self, name: str) -> type:
        return self._classes[name]
