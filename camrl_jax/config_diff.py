"""How two configurations compare: as flat dotted fields with JSON values (`config_fields`),
under today's names (`renamed_fields`), and field by field (`config_differences`), for a
checkpoint's resume, `make compare`'s run reuse and the seed groups of `make figures`."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Mapping
from typing import Any


def config_fields(config: Mapping | Any) -> dict[str, Any]:
    """A config (a dataclass, or the dict `config.json` or a checkpoint holds) as flat dotted
    fields (`sac.batch_size`) with JSON values: tuples as lists, inf and NaN as None (as
    `config.json` writes them)."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    if not isinstance(config, Mapping):
        raise TypeError(f"a config must be a dict or a dataclass, not {type(config).__name__}")

    def plain(value):
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, Mapping):
            return {str(k): plain(v) for k, v in value.items()}
        return value

    flat = {}

    def walk(node, prefix):
        for key, value in node.items():
            if isinstance(value, dict) and value:
                walk(value, f"{prefix}{key}.")
            else:
                flat[f"{prefix}{key}"] = value

    walk(json.loads(json.dumps(plain(config))), "")
    return renamed_fields(flat)


def renamed_fields(flat: dict[str, Any]) -> dict[str, Any]:
    """Dotted fields of a config written before a field was renamed, under today's names:
    `sac.independent_init` (a bool) became `init` ('independent' / 'shared')."""
    if "sac.independent_init" in flat:
        flat = dict(flat)
        independent = flat.pop("sac.independent_init")
        flat.setdefault("init", "independent" if independent else "shared")
    return flat


def config_differences(
    first: Mapping | Any,
    second: Mapping | Any,
    ignore: Iterable[str] = (),
    defaults: Mapping | Any | None = None,
) -> list[tuple[str, Any, Any]]:
    """`(field, first's value, second's value)` of every dotted field whose values differ
    (`config_fields`), sorted by name; a field absent from one side has `ABSENT` there, or its
    value in `defaults` if given (a run written before a field existed ran with its default:
    fields are only added with today's behaviour as their default). A name in `ignore` ignores
    its sub-fields too. 1 and 1.0 count as equal, True and 1 do not."""
    a, b, ignore = config_fields(first), config_fields(second), tuple(ignore)
    if defaults is not None:
        base = config_fields(defaults)
        a, b = {**base, **a}, {**base, **b}

    def same(x, y):
        number = lambda v: isinstance(v, int | float) and not isinstance(v, bool)
        return (type(x) is type(y) and x == y) or (number(x) and number(y) and x == y)

    return [
        (name, a.get(name, ABSENT), b.get(name, ABSENT))
        for name in sorted(a.keys() | b.keys())
        if not any(name == i or name.startswith(f"{i}.") for i in ignore)
        and not same(a.get(name, ABSENT), b.get(name, ABSENT))
    ]


class _Absent:
    def __repr__(self) -> str:
        return "(absent)"


ABSENT = _Absent()
"""The value `config_differences` shows for a field one config does not have."""
