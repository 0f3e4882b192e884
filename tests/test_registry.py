"""Registry contract over every kind and every entry."""

from __future__ import annotations

import dataclasses

import pytest

from avatarkit import registry
from avatarkit.errors import AvatarkitError
from avatarkit.registry import Registry

registry.load_all()
ENTRIES = [(kind, name) for kind, reg in sorted(registry.ALL.items()) for name in reg.names()]


def test_every_component_kind_has_a_registry():
    assert {"body_model", "deformer", "densifier", "rasterizer", "dataset"} <= set(registry.ALL)


@pytest.mark.parametrize("kind, name", ENTRIES)
def test_entry_subclasses_its_base_and_has_a_dataclass_config(kind, name):
    reg = registry.ALL[kind]
    cls = reg.get(name)
    assert issubclass(cls, reg.base) and cls.registry_name == name
    assert dataclasses.is_dataclass(cls.Config)
    for field in dataclasses.fields(cls.Config):
        assert field.default is not dataclasses.MISSING or field.default_factory is not dataclasses.MISSING, (
            f"{kind} '{name}': Config.{field.name} has no default"
        )


@pytest.mark.parametrize("kind", sorted(registry.ALL))
def test_unknown_names_and_keys_fail_with_the_accepted_ones(kind):
    reg = registry.ALL[kind]
    with pytest.raises(AvatarkitError, match=f"unknown {kind} 'nope'; registered: {reg.names()[0]}"):
        reg.get("nope")
    with pytest.raises(AvatarkitError, match="unknown key"):
        reg.build({"name": reg.names()[0], "not_a_key": 1})


def test_register_checks_the_base_and_duplicates():
    class Base:
        pass

    reg = Registry("test-kind-contract", Base)
    try:

        @reg.register("a")
        class A(Base):
            pass

        with pytest.raises(TypeError, match="does not subclass"):
            reg.register("b")(int)
        with pytest.raises(KeyError, match="registered already"):

            @reg.register("a")
            class A2(Base):
                pass

    finally:
        del registry.ALL["test-kind-contract"]
