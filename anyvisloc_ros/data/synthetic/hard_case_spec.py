"""The hard cases ``anyvisloc synth --hard-case`` knows, their amounts, and the option's parser (no
numpy here: the CLI parser imports it).  What each case does: ``hard_cases.py``."""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class CaseKind:
    default: float | None    # None: the case takes no amount
    unit: str | None
    lo: float = 0.0          # valid amounts: lo < amount <= hi
    hi: float = 0.0
    per_view: bool = False   # applies only to views that see what it changed


CASES = {
    'season': CaseKind(None, None),
    'shadows': CaseKind(120.0, 'deg', 0.0, 359.0),
    'buildings': CaseKind(0.2, 'fraction', 0.0, 1.0, per_view=True),
    'cars': CaseKind(0.5, 'fraction', 0.0, 1.0, per_view=True),
    'repetitive': CaseKind(None, None),
    'water': CaseKind(0.15, 'fraction', 0.0, 0.5, per_view=True),
    'shift': CaseKind(3.0, 'm', 0.0, 100.0),
    'rotate': CaseKind(1.5, 'deg', 0.0, 45.0),
}


@dataclass(frozen=True)
class HardCase:
    name: str
    amount: float | None = None

    def to_json(self) -> dict:
        return {'name': self.name, 'amount': self.amount, 'unit': CASES[self.name].unit}


def parse_hard_cases(text: str) -> tuple[HardCase, ...]:
    """``'season,shift:3,rotate'`` -> cases with their amounts (defaults filled in).  ValueError names
    the bad item."""
    out = []
    for item in (s.strip() for s in str(text).split(',')):
        if not item:
            continue
        name, _, amount = item.partition(':')
        kind = CASES.get(name)
        if kind is None:
            raise ValueError(f"hard case {item!r}: unknown case {name!r}; known: {', '.join(CASES)}")
        if kind.default is None:
            if amount:
                raise ValueError(f"hard case {item!r}: {name} takes no amount")
            out.append(HardCase(name))
            continue
        try:
            value = float(amount) if amount else kind.default
        except ValueError:
            raise ValueError(f"hard case {item!r}: amount {amount!r} is not a number") from None
        if not (math.isfinite(value) and kind.lo < value <= kind.hi):
            raise ValueError(f"hard case {item!r}: amount must be in ({kind.lo:g}, {kind.hi:g}] {kind.unit}")
        out.append(HardCase(name, value))
    names = [c.name for c in out]
    if not out or len(set(names)) != len(names):
        raise ValueError(f"hard cases {text!r}: give each case once, at least one")
    return tuple(out)


def describe_cases() -> str:
    """``season, shadows[:deg=120], ...`` for the option's help."""
    return ', '.join(name if k.default is None else f"{name}[:{k.unit}={k.default:g}]" for name, k in CASES.items())


__all__ = ['CaseKind', 'CASES', 'HardCase', 'parse_hard_cases', 'describe_cases']
