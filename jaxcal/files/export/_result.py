"""The result of an export: the file's text, the values by the target's names, and what
the target could not represent."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Loss:
    """One thing a target drops, as a number: `value` in `unit`, and a sentence."""

    what: str
    value: float
    unit: str
    text: str


@dataclasses.dataclass(frozen=True)
class Export:
    """`text`: the file; `values`: {target name: number} as written; `losses`: empty when
    the target applies the calibration exactly; `notes`: conventions to tell the user
    (units, the g used, the sign of offsets)."""

    format: str
    text: str
    values: dict
    losses: tuple[Loss, ...] = ()
    notes: tuple[str, ...] = ()

    @property
    def exact(self) -> bool:
        return not self.losses
