"""The registry of shape families: ``FAMILIES`` (drawn when a set names none, in registration
order) and ``OPT_IN`` (drawn only when named). ``shapes.py`` registers the default families and
``assemblies.py`` the opt-in ones, both with ``@family``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .geometry import Primitive

ParamsFn = Callable[[float, float, float, np.random.Generator], "dict | None"]
PrimsFn = Callable[[dict], list[Primitive]]


@dataclass(frozen=True)
class Family:
    name: str
    params: ParamsFn      # target (w, l, h), rng -> parameters, or None if it cannot come close
    primitives: PrimsFn   # parameters -> primitives (any frame)
    description: str


FAMILIES: dict[str, Family] = {}  # drawn by default
OPT_IN: dict[str, Family] = {}    # drawn only when a set names them


def family(name: str, description: str, primitives: PrimsFn, opt_in: bool = False):
    def register(params: ParamsFn) -> ParamsFn:
        (OPT_IN if opt_in else FAMILIES)[name] = Family(name, params, primitives, description)
        return params
    return register


def family_of(name: str) -> Family:
    """The family called ``name``, default or opt-in; ValueError listing them all otherwise."""
    found = FAMILIES.get(name) or OPT_IN.get(name)
    if found is None:
        raise ValueError(f"unknown shape family {name!r}; choose from "
                         f"{', '.join([*FAMILIES, *OPT_IN])}")
    return found


def _r(x: float) -> float:
    return round(float(x), 6)
