"""Shared DDS set-up for the Unitree controllers (the SDK allows one domain per process)."""

from __future__ import annotations

import threading

_lock = threading.Lock()
_initialized: tuple[int, str | None] | None = None


def init_dds(domain_id: int, network_interface: str | None) -> None:
    """``ChannelFactoryInitialize`` once; asking for another domain/interface later is an error
    (the SDK would silently keep the first one)."""
    global _initialized
    from unitree_sdk2py.core.channel import ChannelFactoryInitialize

    with _lock:
        want = (int(domain_id), network_interface)
        if _initialized is None:
            ChannelFactoryInitialize(want[0], network_interface)
            _initialized = want
        elif _initialized != want:
            raise RuntimeError(
                f"DDS already initialised on domain {_initialized[0]} interface {_initialized[1]!r} in this process; "
                f"cannot switch to domain {want[0]} interface {want[1]!r}"
            )


class StateSubscriber:
    """Latest ``SportModeState_`` from a topic (``rt/sportmodestate`` on the Go2)."""

    def __init__(self, topic: str):
        from unitree_sdk2py.core.channel import ChannelSubscriber
        from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_

        self.latest = None
        self.count = 0
        self._sub = ChannelSubscriber(topic, SportModeState_)
        self._sub.Init(self._on, 10)

    def _on(self, msg) -> None:
        self.latest = msg
        self.count += 1

    def pose(self):
        from ...types import Pose2D

        m = self.latest
        if m is None:
            return None
        return Pose2D(float(m.position[0]), float(m.position[1]), float(m.imu_state.rpy[2]))

    def close(self) -> None:
        try:
            self._sub.Close()
        except Exception:
            pass
