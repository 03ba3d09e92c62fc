"""Call ``module:function`` by name, importing the module only then.

The ``bris`` command builds its whole parser at start (every package's ``commands`` module);
the work of a subcommand lives in modules that import heavy things (torch, MuJoCo, Zenoh),
loaded only when that subcommand runs. Standard library only.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def call(target: str, **kwargs: Any) -> int:
    """Import ``module:function`` and call it; its return value is the exit code."""
    module_name, _, function_name = target.partition(":")
    function: Callable[..., int] = getattr(importlib.import_module(module_name), function_name)
    return function(**kwargs)
