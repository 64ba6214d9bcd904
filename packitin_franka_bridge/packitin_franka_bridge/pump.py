"""Our pump interface over a vacuum backend, without a node: what /pump/state says.

The backend is what a real install offers: services in the style of Franka's vacuum gripper
actions (vacuum, dropoff, stop), optionally a part-present signal and the vacuum level. Every
backend failure (refused, unavailable, timed out) becomes STATE_ERROR with its message; losing
the part while holding becomes STATE_DETACHED, which ends a packing goal as OBJECT_DETACHED.
"""

from __future__ import annotations

from dataclasses import dataclass

from packitin_msgs.msg import PumpState
from packitin_msgs.srv import SetPump

VACUUM = SetPump.Request.COMMAND_VACUUM
DROP_OFF = SetPump.Request.COMMAND_DROP_OFF
STOP = SetPump.Request.COMMAND_STOP
COMMAND_NAMES = {VACUUM: "vacuum", DROP_OFF: "dropoff", STOP: "stop"}


@dataclass
class PumpTracker:
    """The pump's state from commands and their replies, and the backend's signals."""

    held_object: str = ""             # the object the pump holds when it grips (the scene's)
    part_sensor: bool = False         # a part-present signal exists: holding needs it
    min_vacuum: float = 0.0           # mbar; below it while holding = detached (0 = unused)
    state: int = PumpState.STATE_OFF
    attached_object: str = ""
    vacuum_level: float = 0.0
    error: str = ""
    part_present: bool | None = None

    def commanded(self, command: int, ok: bool, message: str, object_name: str = "") -> None:
        """A command's outcome from the backend (ok: it said success)."""
        if not ok:
            self.state, self.error = PumpState.STATE_ERROR, message or "the pump backend failed"
            return
        self.error = ""
        if command == VACUUM:
            self.attached_object = object_name or self.held_object
            sensed = not self.part_sensor or bool(self.part_present)
            self.state = PumpState.STATE_HOLDING if sensed else PumpState.STATE_VACUUM_NO_OBJECT
        else:
            self.state, self.attached_object = PumpState.STATE_OFF, ""

    def on_part_present(self, present: bool) -> None:
        self.part_present = bool(present)
        if self.state == PumpState.STATE_HOLDING and not present:
            self._detach("the part is no longer present at the cup")
        elif self.state == PumpState.STATE_VACUUM_NO_OBJECT and present:
            self.state = PumpState.STATE_HOLDING

    def on_vacuum(self, level: float) -> None:
        self.vacuum_level = float(level)
        if self.state == PumpState.STATE_HOLDING and 0 < self.min_vacuum and \
                self.vacuum_level < self.min_vacuum:
            self._detach(f"vacuum fell to {self.vacuum_level:.0f} mbar "
                         f"(holding needs {self.min_vacuum:.0f})")

    def _detach(self, why: str) -> None:
        self.state, self.error = PumpState.STATE_DETACHED, why

    def message(self) -> PumpState:
        return PumpState(state=self.state, attached_object=self.attached_object,
                         vacuum_level=self.vacuum_level, error=self.error)
