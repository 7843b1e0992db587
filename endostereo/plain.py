"""Convert nested results to the builtin types JSON and YAML writers accept."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def to_builtin(obj: Any) -> Any:
    """Dicts (keys as str), lists/tuples, numpy arrays and scalars and paths, recursively, as
    dict / list / int / float / str; anything else is returned unchanged."""
    if isinstance(obj, dict):
        return {str(k): to_builtin(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_builtin(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj
