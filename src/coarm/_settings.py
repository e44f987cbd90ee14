"""Settings as explicit, validated, serializable dataclasses.

Each component (database, recognizer, DMPs, follower) declares its settings as
a frozen dataclass whose fields are made with :func:`setting`: a default, a
unit, the allowed range and a one-line help. From that single declaration come
validation at construction, the JSON stored in a model file, and the command
line options of ``coarm fit`` / ``coarm follow``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers

import numpy as np

from .errors import SettingsError

#: The largest whole-number setting without a bound of its own: each such is a count (samples, nodes,
#: demonstrations, iterations) that indexes arrays, and the compiled kernels index with 64-bit integers;
#: 2**31 - 1 is already far more than any machine holds.
COUNT_LIMIT = 2**31 - 1


def setting(default, help, unit="", low=None, high=None, choices=None, low_open=False):
    """Declare a settings field.

    Parameters
    ----------
    default
        Default value (its type is the field's type: bool, int, float or str).
    help : str
        One line for ``--help``.
    unit : str
        Physical unit, shown in ``--help`` (``"m"``, ``"rad"``, ``"s"``...).
    low, high : float, optional
        Inclusive bounds (``low`` exclusive when ``low_open``). A whole-number
        setting without ``high`` is bounded by :data:`COUNT_LIMIT`.
    choices : sequence, optional
        Allowed values for a string setting.
    """
    meta = {"help": help, "unit": unit, "low": low, "high": high, "choices": choices, "low_open": low_open}
    return dataclasses.field(default=default, metadata=meta)


class SettingsBase:
    """Mixin for frozen settings dataclasses: validation, dict/JSON round trip."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            kind = type(f.default)
            meta = f.metadata
            if kind is bool:
                if not isinstance(value, (bool, np.bool_)):
                    raise SettingsError(f"setting {f.name} must be true or false, got {value!r}")
                object.__setattr__(self, f.name, bool(value))
                continue
            if kind in (int, float):
                # any real number, a NumPy scalar too (stored as a plain int or float, so the JSON stays plain);
                # never a bool, which is a number to Python but not to a person
                if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
                    raise SettingsError(f"setting {f.name} must be a number, got {value!r}")
                try:
                    number = float(value)
                except OverflowError:  # an int beyond the floats
                    number = math.inf
                # every setting is a physical quantity: inf would turn into nan downstream (inf - inf, 0 * inf)
                if not math.isfinite(number):
                    raise SettingsError(f"setting {f.name} must be a finite number, got {value!r}")
                if kind is int:
                    if number != int(number):
                        raise SettingsError(f"setting {f.name} must be a whole number, got {value!r}")
                    value = int(number) if not isinstance(value, numbers.Integral) else int(value)
                else:
                    value = number
                low, high = meta.get("low"), meta.get("high")
                if kind is int and high is None:
                    high = COUNT_LIMIT
                if low is not None and (value < low or (meta.get("low_open") and value == low)):
                    op = ">" if meta.get("low_open") else ">="
                    raise SettingsError(f"setting {f.name} must be {op} {low}, got {value!r}")
                if high is not None and value > high:
                    raise SettingsError(f"setting {f.name} must be <= {high}, got {value!r}")
                object.__setattr__(self, f.name, value)
            elif kind is str:
                if not isinstance(value, str):
                    raise SettingsError(f"setting {f.name} must be text, got {value!r}")
                value = str(value)  # a NumPy string is stored as a plain one
                object.__setattr__(self, f.name, value)
                choices = meta.get("choices")
                if choices and value not in choices:
                    raise SettingsError(f"setting {f.name} must be one of {', '.join(choices)}, got {value!r}")
        self._check()

    def _check(self):
        """Cross-field checks; override in subclasses."""

    def to_dict(self):
        """Plain ``{name: value}``."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values):
        """Build from a dict, refusing unknown names.

        Parameters
        ----------
        values : dict
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise SettingsError(f"unknown setting {unknown[0]!r} for {cls.__name__}")
        return cls(**values)

    def replace(self, **changes):
        """A copy with some settings changed (validated)."""
        return self.from_dict({**self.to_dict(), **changes})

    def to_json(self):
        """Canonical JSON (sorted keys), as stored in model files."""
        return json.dumps(self.to_dict(), sort_keys=True)


def describe(cls):
    """``[(name, default, help with unit and range)]`` for ``--help`` texts."""
    out = []
    for f in dataclasses.fields(cls):
        m = f.metadata
        extra = []
        if m.get("unit"):
            extra.append(m["unit"])
        if m.get("choices"):
            extra.append("|".join(m["choices"]))
        text = m.get("help", "")
        if extra:
            text += f" [{', '.join(extra)}]"
        out.append((f.name, f.default, text))
    return out
