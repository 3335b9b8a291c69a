"""The ``[uncertainty]`` table: one description of what the controller does not know about the real arm.

Monte-Carlo sweeps, the robust tuner, ``simulate --plant-sample`` and the
robustness report all draw their plants from it (through
:func:`fjm_codegen.model.plant.sample_plants`). Keys, all optional:

- ``mass``, ``com``, ``inertia``, ``motor_inertia``, ``stiffness``: relative
  bounds ``b`` in ``[0, 1)``, one number for every link or a list with one per
  link; the plant's parameter is the configured one times a factor uniform in
  ``[1 - b, 1 + b]``;
- ``motor_viscous`` (N m s/rad), ``motor_coulomb`` (N m): ranges ``[lo, hi]``
  (``0 <= lo <= hi``) of motor friction that the controller does not know, on
  top of the arm's own; one range for every joint, or a list of ranges, one per
  joint (``[[0, 1], [0, 0.5]]``);
- ``payload``: range ``[lo, hi]`` (kg) of an unknown point mass at the tip;
- ``encoder_noise``: standard deviation (rad) of white noise on every measured
  angle, added to the loop's own noise (before its quantisation).

``--uncertainty U`` on the command line is the shorthand for "every relative
bound U" (:meth:`Uncertainty.with_relative`); friction, payload and noise stay
as the table gives them (none without it).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, replace

#: The relative bounds, one per link each, in the order of :data:`fjm_codegen.model.plant.UNCERTAIN`.
RELATIVE = ("mass", "com", "inertia", "motor_inertia", "stiffness")
#: Unknown motor friction ranges, one ``(lo, hi)`` per joint each.
FRICTION = ("motor_viscous", "motor_coulomb")
#: Every key of ``[uncertainty]``.
KEYS = (*RELATIVE, *FRICTION, "payload", "encoder_noise")
_UNITS = {"motor_viscous": "N m s/rad", "motor_coulomb": "N m", "payload": "kg"}


class UncertaintyError(ValueError):
    """A bad ``[uncertainty]`` value; ``where`` names the field, ``reason`` says what is wrong."""

    def __init__(self, where: str, reason: str):
        super().__init__(f"{where}: {reason}")
        self.where, self.reason = where, reason


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UncertaintyError(where, f"must be a number, got {value!r}")
    try:
        value = float(value)
    except OverflowError:
        raise UncertaintyError(where, "must be finite") from None
    if not math.isfinite(value):
        raise UncertaintyError(where, "must be finite")
    return value


@dataclass(frozen=True)
class Uncertainty:
    """Relative bounds per link, friction ranges per joint, a payload range and encoder noise."""

    n: int
    mass: tuple[float, ...] = ()
    com: tuple[float, ...] = ()
    inertia: tuple[float, ...] = ()
    motor_inertia: tuple[float, ...] = ()
    stiffness: tuple[float, ...] = ()
    motor_viscous: tuple[tuple[float, float], ...] = ()
    motor_coulomb: tuple[tuple[float, float], ...] = ()
    payload: tuple[float, float] = (0.0, 0.0)
    encoder_noise: float = 0.0

    def __post_init__(self):
        for key in RELATIVE:
            values = tuple(float(v) for v in getattr(self, key)) or (0.0,) * self.n
            object.__setattr__(self, key, values)
        for key in FRICTION:
            values = tuple((float(lo), float(hi)) for lo, hi in getattr(self, key)) or ((0.0, 0.0),) * self.n
            object.__setattr__(self, key, values)
        object.__setattr__(self, "payload", (float(self.payload[0]), float(self.payload[1])))
        object.__setattr__(self, "encoder_noise", float(self.encoder_noise))

    @classmethod
    def relative(cls, n: int, bound: float) -> "Uncertainty":
        """Every parameter of every link within ``±bound`` (the meaning of ``--uncertainty U``)."""
        return cls(n).with_relative(bound)

    def with_relative(self, bound: float) -> "Uncertainty":
        """A copy with every relative bound set to ``bound`` (friction, payload and noise kept)."""
        bound = check_relative(bound, "--uncertainty")
        return replace(self, **{key: (bound,) * self.n for key in RELATIVE})

    @property
    def largest_relative(self) -> float:
        """The widest relative bound (for labels)."""
        return max(max(getattr(self, key)) for key in RELATIVE)

    def describe(self) -> str:
        """One line for summaries and plot titles."""
        parts = []
        rel = {key: getattr(self, key) for key in RELATIVE}
        if len({v for vals in rel.values() for v in vals}) == 1:
            parts.append(f"every parameter +/-{100 * self.mass[0]:g} %")
        else:
            parts += [f"{key} +/-{'/'.join(f'{100 * v:g}' for v in dict.fromkeys(vals))} %"
                      for key, vals in rel.items() if any(vals)]
        for key in FRICTION:
            ranges = getattr(self, key)
            if any(hi > 0 for _, hi in ranges):
                text = (f"[{ranges[0][0]:g}, {ranges[0][1]:g}]" if len(set(ranges)) == 1
                        else ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in ranges))
                parts.append(f"{key.replace('_', ' ')} {text} {_UNITS[key]}")
        if self.payload[1] > 0:
            parts.append(f"tip payload [{self.payload[0]:g}, {self.payload[1]:g}] kg")
        if self.encoder_noise > 0:
            parts.append(f"encoder noise {self.encoder_noise:g} rad")
        return ", ".join(parts)


def check_relative(value, where: str) -> float:
    """A relative bound: a finite number in ``[0, 1)``; an :class:`UncertaintyError` naming ``where`` otherwise."""
    value = _number(value, where)
    if value < 0:
        raise UncertaintyError(where, f"must be >= 0 (a relative bound), got {value:g}")
    if value >= 1:
        raise UncertaintyError(where, f"must be below 1 (100 %), got {value:g}")
    return value


def _range(value, where: str, unit: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise UncertaintyError(where, f"must be a range [lo, hi] ({unit}), got {value!r}")
    lo, hi = _number(value[0], f"{where}[0]"), _number(value[1], f"{where}[1]")
    if lo < 0:
        raise UncertaintyError(where, f"must be >= 0 ({unit}), got low end {lo:g}")
    if lo > hi:
        raise UncertaintyError(where, f"low end {lo:g} is above high end {hi:g}")
    return lo, hi


def parse_uncertainty(table, n: int, where: str = "uncertainty") -> Uncertainty:
    """Validate an ``[uncertainty]`` table for an arm of ``n`` links.

    Raises
    ------
    UncertaintyError
        Naming the field (the config loader passes it on as a ConfigError):
        an unknown key, a bound that is negative, 1 or more or not finite, a
        list with the wrong number of entries, a friction or
        payload range that is not ``[lo, hi]`` with ``0 <= lo <= hi``, or
        negative noise.
    """
    if not isinstance(table, dict):
        raise UncertaintyError(where, "must be a table")
    for key in table:
        if key not in KEYS:
            close = difflib.get_close_matches(key, KEYS, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else f" (known: {', '.join(KEYS)})"
            raise UncertaintyError(f"{where}.{key}", f"unknown parameter '{key}'{hint}")
    values: dict = {}
    for key in RELATIVE:
        if key not in table:
            continue
        value, at = table[key], f"{where}.{key}"
        if isinstance(value, list):
            if len(value) != n:
                raise UncertaintyError(at, f"has {len(value)} values but the arm has {n} links "
                                      f"(give one number for every link, or one per link)")
            values[key] = tuple(check_relative(v, f"{at}[{i}]") for i, v in enumerate(value))
        else:
            values[key] = (check_relative(value, at),) * n
    for key in FRICTION:
        if key not in table:
            continue
        value, at = table[key], f"{where}.{key}"
        if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
            if len(value) != n:
                raise UncertaintyError(at, f"has {len(value)} ranges but the arm has {n} joints "
                                      f"(give one range [lo, hi] for every joint, or one per joint)")
            values[key] = tuple(_range(v, f"{at}[{i}]", _UNITS[key]) for i, v in enumerate(value))
        else:
            values[key] = (_range(value, at, _UNITS[key]),) * n
    if "payload" in table:
        values["payload"] = _range(table["payload"], f"{where}.payload", "kg")
    if "encoder_noise" in table:
        noise = _number(table["encoder_noise"], f"{where}.encoder_noise")
        if noise < 0:
            raise UncertaintyError(f"{where}.encoder_noise", f"must be >= 0 (standard deviation, rad), got {noise:g}")
        values["encoder_noise"] = noise
    return Uncertainty(n, **values)

