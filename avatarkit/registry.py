"""Typed registries: one per component kind, looked up by short name.

Saved run configs name components (``name: triangle_binding``), not import paths, so
they survive module moves. Outside packages add entries through the entry-point group
``avatarkit.plugins``: each entry point names a module whose import registers its parts.
"""

from __future__ import annotations

import dataclasses
import importlib
from importlib.metadata import entry_points
from typing import Any, Callable, Generic, Mapping, TypeVar

from avatarkit.errors import AvatarkitError

T = TypeVar("T")

PLUGIN_GROUP = "avatarkit.plugins"

#: Every registry ever created, by kind, so ``avatarkit list`` and contract tests find them.
ALL: dict[str, "Registry[Any]"] = {}

# Modules whose import registers the built-in entries of every kind.
_BUILTIN_MODULES = (
    "avatarkit.body_models",
    "avatarkit.deformers",
    "avatarkit.densifiers",
    "avatarkit.rasterizers",
    "avatarkit.data",
)
_loaded = False


class Registry(Generic[T]):
    """Maps short names to implementations of one component kind.

    Args:
        kind: what the entries are, used in messages ("deformer").
        base: the class every entry must subclass.
    """

    def __init__(self, kind: str, base: type[T]):
        if kind in ALL:
            raise RuntimeError(f"a registry for {kind!r} exists already")
        self.kind = kind
        self.base = base
        self._entries: dict[str, type[T]] = {}
        ALL[kind] = self

    def register(self, name: str) -> Callable[[type[T]], type[T]]:
        """Class decorator that adds ``cls`` under ``name``."""

        def add(cls: type[T]) -> type[T]:
            if not (isinstance(cls, type) and issubclass(cls, self.base)):
                raise TypeError(f"{cls!r} registered as {self.kind} '{name}' does not subclass {self.base.__name__}")
            if name in self._entries and self._entries[name] is not cls:
                first = self._entries[name].__module__
                raise KeyError(f"{self.kind} '{name}' is registered already by {first}")
            cls.registry_name = name  # type: ignore[attr-defined]
            self._entries[name] = cls
            return cls

        return add

    def get(self, name: str) -> type[T]:
        load_all()
        if name not in self._entries:
            raise AvatarkitError(f"unknown {self.kind} '{name}'; registered: {', '.join(sorted(self._entries))}")
        return self._entries[name]

    def build(self, cfg: Mapping[str, Any], **deps: Any) -> T:
        """Builds the entry named by ``cfg['name']`` from the rest of ``cfg``.

        Unknown keys fail here, naming the key and the accepted ones.
        """
        cls, config = self.parse(cfg)
        return cls(config, **deps)  # type: ignore[call-arg]

    def parse(self, cfg: Mapping[str, Any]) -> tuple[type[T], Any]:
        """The entry named by ``cfg['name']`` and its ``Config`` built from the rest of ``cfg``.

        A config saved before a key moved is brought up to date by the entry's
        ``upgrade_config`` (when it has one); unknown keys then fail, naming the key and the
        accepted ones.
        """
        cfg = dict(cfg)
        if "name" not in cfg:
            raise AvatarkitError(f"{self.kind} config has no 'name'; registered: {', '.join(self.names())}")
        cls = self.get(cfg.pop("name"))
        upgrade = getattr(cls, "upgrade_config", None)
        if upgrade is not None:
            cfg = upgrade(cfg)
        config_cls = getattr(cls, "Config")
        known = {f.name for f in dataclasses.fields(config_cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise AvatarkitError(
                f"{self.kind} '{cls.registry_name}': unknown key(s) {unknown}; accepted: {sorted(known)}"  # type: ignore[attr-defined]
            )
        return cls, config_cls(**cfg)

    def names(self) -> list[str]:
        load_all()
        return sorted(self._entries)

    def __contains__(self, name: str) -> bool:
        load_all()
        return name in self._entries


def load_all() -> None:
    """Imports the built-in component packages and every installed plugin, once."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    for module in _BUILTIN_MODULES:
        importlib.import_module(module)
    for ep in entry_points(group=PLUGIN_GROUP):
        try:
            ep.load()
        except Exception as exc:  # a broken plugin must say which one it is
            raise AvatarkitError(f"plugin '{ep.name}' ({ep.value}) failed to load: {exc}") from exc
