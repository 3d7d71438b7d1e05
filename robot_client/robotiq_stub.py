"""A stand-in for the Robotiq URCap's gripper socket: the ASCII protocol without a gripper.

For the tests, and for runs against URSim, whose controller has no gripper to
answer on port 63352. It speaks the protocol of ``robot_client.robotiq``:
``SET`` of writable variables answers ``ack`` (anything else ``?``), ``GET``
answers ``<VAR> <value>``. Activation takes two status reads; a move takes
``move_polls`` object-status reads, and a close stops at ``object_at`` (OBJ 2,
an object between the fingers) when that is short of the request.

    python -m robot_client.robotiq_stub --port 63352 [--object-at 227 | --empty]
"""

from __future__ import annotations

import argparse
import socketserver
import threading
from collections.abc import Sequence

WRITABLE = frozenset({"ACT", "GTO", "ATR", "ADR", "FOR", "SPE", "POS"})
"""Variables the URCap lets a client SET."""


class RobotiqStub(socketserver.ThreadingTCPServer):
    """The gripper socket, simulated: finger position 0 (open) .. 255 (closed)."""

    allow_reuse_address = True
    daemon_threads = True

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        object_at: int | None = 227,
        move_polls: int = 2,
    ) -> None:
        super().__init__((host, port), _Handler)
        self.object_at = object_at
        """Finger position where an object stops a close (None: nothing in the hand)."""
        self.move_polls = move_polls
        self.lines: list[str] = []
        """Every command received, in order."""
        self.vars = {"ACT": 0, "GTO": 0, "POS": 0, "SPE": 0, "FOR": 0, "STA": 0, "PRE": 0}
        self.actual = 0
        self.obj = 3
        self._busy = 0
        self._activating = 0
        self._lock = threading.Lock()

    @property
    def port(self) -> int:
        return int(self.server_address[1])

    def handle_line(self, line: str) -> str:
        """The reply to one command line."""
        with self._lock:
            self.lines.append(line)
            words = line.split()
            names = words[1::2]
            if words and words[0] == "SET" and len(words) % 2 == 1 and set(names) <= WRITABLE:
                for name, value in zip(names, words[2::2], strict=True):
                    self.vars[name] = int(value)
                if self.vars["ACT"] == 1 and self.vars["STA"] == 0:
                    self.vars["STA"], self._activating = 1, 2
                if "GTO" in names and self.vars["GTO"] == 1:
                    self.vars["PRE"] = self.vars["POS"]
                    self.obj, self._busy = 0, self.move_polls
                return "ack"
            if len(words) == 2 and words[0] == "GET":
                return f"{words[1]} {self._get(words[1])}\n"
            return "?"

    def _get(self, name: str) -> int:
        if name == "STA" and self._activating:
            self._activating -= 1
            if self._activating == 0:
                self.vars["STA"] = 3
        if name == "OBJ" and self._busy:
            self._busy -= 1
            if self._busy == 0:
                self._finish()
        if name == "POS":
            return self.actual
        if name == "OBJ":
            return self.obj
        if name == "FLT":
            return 0
        return self.vars.get(name, 0)

    def _finish(self) -> None:
        want = self.vars["PRE"]
        if want > self.actual and self.object_at is not None and self.object_at < want:
            self.actual, self.obj = self.object_at, 2  # stopped on an object while closing
        else:
            self.actual, self.obj = want, 3


class _Handler(socketserver.StreamRequestHandler):
    server: RobotiqStub

    def handle(self) -> None:
        for raw in self.rfile:
            reply = self.server.handle_line(raw.decode("ascii", errors="replace").strip())
            self.wfile.write(reply.encode("ascii"))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m robot_client.robotiq_stub", description=__doc__)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=63352)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--object-at", type=int, default=227, help="where a close stops (0-255)")
    g.add_argument("--empty", action="store_true", help="closes never meet an object")
    a = p.parse_args(argv)
    stub = RobotiqStub(a.host, a.port, None if a.empty else a.object_at)
    print(f"robotiq stub on {a.host}:{stub.port}", flush=True)
    try:
        stub.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        stub.server_close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
