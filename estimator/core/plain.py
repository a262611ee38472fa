"""Plain data for YAML and JSON: numpy, dataclasses, paths and enums as Python builtins."""

from __future__ import annotations

import dataclasses
import math
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np


def to_plain(value: Any, *, nonfinite_as_none: bool = False) -> Any:
    """``value`` as dicts (string keys), lists, bools, ints, floats, strings and None.

    Args:
        value: nested dicts, lists, tuples, numpy arrays and scalars, dataclasses,
            paths, enums.
        nonfinite_as_none: NaN and infinities become None (JSON has no NaN;
            YAML keeps ``.nan`` otherwise).
    """
    if isinstance(value, dict):
        return {str(k): to_plain(v, nonfinite_as_none=nonfinite_as_none) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v, nonfinite_as_none=nonfinite_as_none) for v in value]
    if isinstance(value, np.ndarray):
        return to_plain(value.tolist(), nonfinite_as_none=nonfinite_as_none)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name), nonfinite_as_none=nonfinite_as_none)
                for f in dataclasses.fields(value)}
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return None if nonfinite_as_none and not math.isfinite(v) else v
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    return value


__all__ = ["to_plain"]
