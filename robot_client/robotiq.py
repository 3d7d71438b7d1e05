"""The Robotiq 2F gripper over the UR controller's gripper socket (URCap, port 63352).

The Robotiq URCap on the controller serves a plain ASCII protocol on TCP port
63352: ``SET <VAR> <value> [<VAR> <value> ...]\\n`` answers ``ack``;
``GET <VAR>\\n`` answers ``<VAR> <value>``. The variables used here:

- ``ACT`` activate (1), ``GTO`` go to the requested position (1);
- ``POS`` requested position 0 (open) .. 255 (closed), ``SPE`` speed and
  ``FOR`` force, both 0 .. 255;
- read only: ``STA`` status (0 reset, 1 activating, 3 active), ``PRE`` echo of
  the requested position, ``OBJ`` object detection (0 moving, 1 stopped on an
  object while opening, 2 stopped on an object while closing, 3 at the
  requested position, no object), ``FLT`` fault code (0 none).

A move is done when ``PRE`` echoes the request and ``OBJ`` is no longer 0;
after a close, ``OBJ`` 2 means something is between the fingers.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

PORT = 63352
"""The Robotiq URCap's gripper socket on the UR controller."""

OBJ_MOVING, OBJ_OUTER, OBJ_INNER, OBJ_AT_REQUEST = 0, 1, 2, 3
POS_OPEN, POS_CLOSED = 0, 255
"""The requested positions of an open (fully) and a close (until the fingers stop)."""
STA_ACTIVE = 3


class GripperError(RuntimeError):
    """The gripper did not answer, refused a command or did not finish in time."""


@dataclass(frozen=True)
class FingerMotion:
    """What every open and close sets beside the position."""

    speed: int = 255
    """Finger speed 0..255 (SPE)."""
    force: int = 100
    """Grip force 0..255 (FOR)."""


@dataclass(frozen=True)
class RobotiqConfig:
    """Where the gripper socket is and how the gripper moves."""

    host: str
    """The UR controller's address (the URCap serves the socket there)."""
    port: int = PORT
    timeout: float = 2.0
    """Socket timeout in seconds for each reply."""
    fingers: FingerMotion = FingerMotion()
    """Finger speed and force."""
    poll_period: float = 0.02
    """Seconds between status reads while the fingers move."""
    motion_timeout: float = 5.0
    """Seconds an activation, open or close may take."""


class RobotiqGripper:
    """A Robotiq 2F-85/140 on a UR arm (a ``robot_client.cell.Gripper``)."""

    def __init__(self, cfg: RobotiqConfig) -> None:
        self.cfg = cfg
        self._sock: socket.socket | None = None

    # -- connection -----------------------------------------------------------------

    def connect(self) -> None:
        try:
            self._sock = socket.create_connection(
                (self.cfg.host, self.cfg.port), timeout=self.cfg.timeout
            )
        except OSError as err:
            raise GripperError(
                f"cannot reach the gripper socket {self.cfg.host}:{self.cfg.port}: {err}"
            ) from None

    def disconnect(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _ask(self, line: str) -> str:
        if self._sock is None:
            raise GripperError("gripper is not connected")
        try:
            self._sock.sendall(f"{line}\n".encode("ascii"))
            reply = self._sock.recv(1024)
        except OSError as err:
            raise GripperError(f"gripper socket failed on {line!r}: {err}") from None
        if not reply:
            raise GripperError(f"gripper socket closed on {line!r}")
        return reply.decode("ascii", errors="replace").strip()

    def set(self, **values: int) -> None:
        """``SET`` one or more variables in one command; raises unless acknowledged."""
        line = "SET " + " ".join(f"{k.upper()} {int(v)}" for k, v in values.items())
        reply = self._ask(line)
        if reply != "ack":
            raise GripperError(f"gripper answered {reply!r} to {line!r}")

    def get(self, var: str) -> int:
        """``GET`` one variable's integer value."""
        name = var.upper()
        reply = self._ask(f"GET {name}")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != name or not parts[1].lstrip("-").isdigit():
            raise GripperError(f"gripper answered {reply!r} to 'GET {name}'")
        return int(parts[1])

    # -- the gripper ------------------------------------------------------------------

    def activate(self) -> None:
        """Activate (once after power-up); a no-op if already active."""
        if self.get("STA") == STA_ACTIVE:
            return
        self.set(act=1)
        self._wait(lambda: self.get("STA") == STA_ACTIVE, "activation")

    def move(self, position: int) -> int:
        """Go to ``position`` (0..255) at the configured speed and force; returns OBJ."""
        pos = min(255, max(0, int(position)))
        f = self.cfg.fingers
        self.set(pos=pos, spe=f.speed, **{"for": f.force}, gto=1)
        self._wait(lambda: self.get("PRE") == pos, "position request")
        obj = OBJ_MOVING

        def stopped() -> bool:
            nonlocal obj
            obj = self.get("OBJ")
            return obj != OBJ_MOVING

        self._wait(stopped, f"move to {pos}")
        fault = self.get("FLT")
        if fault != 0:
            raise GripperError(f"gripper fault {fault} after a move to {pos}")
        return obj

    def open(self) -> None:
        self.move(POS_OPEN)

    def close(self) -> None:
        self.move(POS_CLOSED)

    def holding(self) -> bool:
        """True when the fingers stopped on an object while closing (OBJ 2)."""
        return self.get("OBJ") == OBJ_INNER

    def position(self) -> int:
        """Measured finger position 0 (open) .. 255 (closed)."""
        return self.get("POS")

    def _wait(self, done: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + self.cfg.motion_timeout
        while not done():
            if time.monotonic() > deadline:
                raise GripperError(f"gripper {what} did not finish in {self.cfg.motion_timeout} s")
            time.sleep(self.cfg.poll_period)
