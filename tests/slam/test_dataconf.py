"""slam.dataconf: typed dataclasses from plain mappings, the config reader of every layer."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import pytest

from slam.dataconf import from_dict, to_dict
from slam.errors import ConfigError


@dataclass(frozen=True)
class Inner:
    size_m: float = 1.0
    hue_deg: tuple[float, float] = (0.0, 30.0)
    labels: tuple[str, ...] = ("a",)

    def __post_init__(self) -> None:
        if not self.size_m > 0:
            raise ConfigError(f"inner.size_m must be > 0, got {self.size_m}")


@dataclass(frozen=True)
class Outer:
    mode: Literal["fast", "slow"] = "fast"
    count: int = 3
    scale: float | None = None
    flag: bool = False
    inner: Inner = field(default_factory=Inner)


def test_values_are_checked_and_coerced() -> None:
    cfg = from_dict(Outer, {"mode": "slow", "count": 5, "scale": 2, "inner": {"hue_deg": [10, 20], "labels": ["x", "y"]}})
    assert cfg == Outer("slow", 5, 2.0, False, Inner(1.0, (10.0, 20.0), ("x", "y")))
    assert isinstance(cfg.scale, float)
    assert from_dict(Outer, to_dict(cfg)) == cfg  # the way back and forth


@pytest.mark.parametrize(("doc", "message"), [
    ({"bogus": 1}, r"cfg: unknown key\(s\) bogus; known: mode, count, scale, flag, inner"),
    ({"mode": "medium"}, r"cfg.mode: must be one of fast\|slow, got 'medium'"),
    ({"count": 2.5}, r"cfg.count: expected an integer"),
    ({"count": True}, r"cfg.count: expected an integer"),
    ({"flag": "yes"}, r"cfg.flag: expected true or false"),
    ({"inner": {"hue_deg": [1, "x"]}}, r"cfg.inner.hue_deg\[1\]: expected a number"),
    ({"inner": {"hue_deg": [1, 2, 3]}}, r"cfg.inner.hue_deg: expected a list of 2"),
    ({"inner": {"size_m": -1}}, r"cfg.inner.size_m must be > 0"),  # the dataclass's own check, located once
    ({"inner": 3}, r"cfg.inner: expected a mapping of Inner fields"),
])  # fmt: skip
def test_bad_values_name_the_key_path(doc: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        from_dict(Outer, doc, "cfg")


def test_base_keeps_what_the_mapping_does_not_set() -> None:
    base = Outer(mode="slow", count=9, inner=Inner(size_m=4.0, labels=("p",)))
    cfg = from_dict(Outer, {"count": 1, "inner": {"hue_deg": [5, 6]}}, base=base)
    assert cfg == Outer(mode="slow", count=1, inner=Inner(size_m=4.0, hue_deg=(5.0, 6.0), labels=("p",)))


@dataclass(frozen=True)
class Tuned:
    """A nested field whose default is not its class's default."""

    inner: Inner = field(default_factory=lambda: Inner(size_m=7.0, labels=("t",)))


def test_a_partial_section_keeps_the_fields_own_default() -> None:
    cfg = from_dict(Tuned, {"inner": {"hue_deg": [1, 2]}})
    assert cfg.inner == Inner(size_m=7.0, hue_deg=(1.0, 2.0), labels=("t",))  # not Inner()'s 1.0 and ("a",)
    from slam.build import GraphConfig

    floor = from_dict(GraphConfig, {"vo_measured_floor": {"trans_frac": 0.01}}).vo_measured_floor
    assert floor == replace(GraphConfig().vo_measured_floor, trans_frac=0.01)


def test_not_a_mapping() -> None:
    with pytest.raises(ConfigError, match="grapes: expected a mapping of Outer fields, got list"):
        from_dict(Outer, [1, 2], "grapes")
