"""Rig faults. Each carries the device and a reason a person can act on; the control loop turns any of them into a
controlled stop (hold the ropes, latch the fault, log why)."""

from __future__ import annotations


class RigError(Exception):
    """Base of every rig fault."""


class DeviceError(RigError):
    """A device cannot be opened, answers nonsense or reports an error of its own."""


class DeviceTimeout(DeviceError):
    """A device did not answer within its timeout (after its retries)."""


class ChecksumError(DeviceError):
    """A reply failed its checksum / CRC (after its retries)."""


class AxisError(DeviceError):
    """A drive axis reports an error code of its own (e.g. 0x800: its watchdog expired)."""

    def __init__(self, message: str, rope: int, board: int, axis: int, code: int) -> None:
        super().__init__(message)
        self.rope = rope
        self.board = board
        self.axis = axis
        self.code = code
