"""COMMAND_LONG with COMMAND_ACK matching, timeouts and retries (MAVLink command protocol).

A command is resent (with ``confirmation`` incremented, as the protocol asks) when no ACK
arrives in time; an explicit refusal (DENIED, FAILED, ...) is final and not retried.
MAV_RESULT_IN_PROGRESS extends the wait.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cosfly_sim.mavlink.protocol import RESULT_NAMES, command_name

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CommandResult:
    command: int
    result: int | None  # MAV_RESULT, None when every attempt timed out
    attempts: int

    @property
    def accepted(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED

    def describe(self) -> str:
        outcome = (
            "no ACK" if self.result is None else RESULT_NAMES.get(self.result, str(self.result))
        )
        return f"{command_name(self.command)}: {outcome} after {self.attempts} attempt(s)"


class CommandClient:
    """Sends one command at a time and waits for its ACK. ``handle_ack`` is called by the
    link reader thread; ``run`` blocks the calling (sequencer) thread."""

    def __init__(self, send: Callable[[object], bool], timeout_s: float = 1.0, retries: int = 3):
        self._send = send
        self.timeout_s = timeout_s
        self.retries = retries
        self._cond = threading.Condition()
        self._waiting: int | None = None
        self._ack: int | None = None
        self._progress = False
        self._cancelled = False

    def cancel(self) -> None:
        """Abort a waiting ``run`` (link lost, shutdown)."""
        with self._cond:
            self._cancelled = True
            self._cond.notify_all()

    def handle_ack(self, msg) -> None:
        with self._cond:
            if self._waiting is None or msg.command != self._waiting:
                return  # a late ACK of an earlier attempt or someone else's command
            if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
                self._progress = True
            else:
                self._ack = int(msg.result)
            self._cond.notify_all()

    def run(
        self,
        target: tuple[int, int],
        command: int,
        params: tuple[float, ...] = (),
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> CommandResult:
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        retries = self.retries if retries is None else retries
        with self._cond:
            self._waiting, self._ack, self._cancelled = command, None, False
        attempts = 0
        try:
            for confirmation in range(retries + 1):
                attempts += 1
                msg = mavlink.MAVLink_command_long_message(
                    target[0], target[1], command, min(confirmation, 255), *p
                )
                self._send(msg)
                deadline = time.monotonic() + timeout_s
                with self._cond:
                    while self._ack is None and not self._cancelled:
                        if self._progress:  # the autopilot is working on it: wait longer
                            self._progress = False
                            deadline = time.monotonic() + timeout_s
                        left = deadline - time.monotonic()
                        if left <= 0:
                            break
                        self._cond.wait(left)
                    if self._ack is not None or self._cancelled:
                        break
                log.info(
                    "%s: no ACK within %.1f s (attempt %d)",
                    command_name(command),
                    timeout_s,
                    attempts,
                )
            with self._cond:
                return CommandResult(command, self._ack, attempts)
        finally:
            with self._cond:
                self._waiting = None
