"""Controllers behind one interface (``base.Controller``): the simulator twin, Go2, G1."""

from __future__ import annotations

from .base import Camera, Controller

ROBOTS = ("sim", "go2", "g1")


def make_controller(kind: str, **kwargs) -> Controller:
    """``sim`` | ``go2`` | ``g1``; kwargs go to the controller's constructor."""
    if kind == "sim":
        from .sim import SimController

        return SimController(**kwargs)
    if kind == "go2":
        from .go2 import Go2Controller

        return Go2Controller(**kwargs)
    if kind == "g1":
        from .g1 import G1Controller

        return G1Controller(**kwargs)
    raise ValueError(f"unknown robot {kind!r}; choose one of {', '.join(ROBOTS)}")


__all__ = ["Camera", "Controller", "ROBOTS", "make_controller"]
