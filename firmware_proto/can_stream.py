"""The arm's own channel on a CanLink: the sequenced setpoint stream, e-stop, and what the arm reports.

send_setpoint / send_pen are one SETPOINT / PEN frame with an 8-bit sequence counter, answered by the
arm's STATUS (which echoes the sequence number) or by an ERROR frame (a refusal, raised by the next
send or at the end of stream_setpoints); with confirm=True a lost frame or answer is sent again under
a new number (setpoints are idempotent). The e-stop is confirmed by a STATUS showing it.

`ArmChannel` is a mixin of firmware_proto.link_can.CanLink: it uses the link's `_send`, `_wait_for`,
its condition variable `_cv` and the state its receive thread keeps (`_status`, `_heartbeat`,
`_errors`, `_refused`), plus Link's `retries`, `timeout_s`, `attempt_timeout` and `backoff`.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

from firmware_proto import can_codec as cc
from firmware_proto.can_link_parts import ArmHeartbeat, ArmStatus
from firmware_proto.link import DeviceStatusError, LinkTimeout

# At most this many streamed setpoints unanswered (well inside half the 8-bit sequence space, so answers stay
# unambiguous); small, so that a slow arm's backlog, which the host must wait out, stays short.
STREAM_WINDOW = 32


class ArmChannel:
    """Setpoints, e-stop and the arm's reports over CAN (mixed into CanLink)."""

    def send_setpoint(self, shoulder_ticks: int, elbow_ticks: int, pen_ticks: int, confirm: bool = False) -> int:
        """One SETPOINT frame; returns its sequence number.

        Raises DeviceStatusError first if the arm refused an earlier setpoint. With confirm=True,
        waits for this setpoint's STATUS (or ERROR) and raises LinkTimeout if neither comes.
        """
        return self._setpoint_frame("SETPOINT", {"ShoulderGoal": int(shoulder_ticks), "ElbowGoal": int(elbow_ticks),
                                                 "PenGoal": int(pen_ticks)}, confirm)

    def send_pen(self, pen_ticks: int, confirm: bool = False) -> int:
        """One PEN frame (goal of the pen servo only); returns its sequence number."""
        return self._setpoint_frame("PEN", {"PenGoal": int(pen_ticks)}, confirm)

    def _setpoint_frame(self, name: str, goals: dict[str, int], confirm: bool) -> int:
        self.raise_refusals()
        seq, sent = self._send_seq(name, goals)
        if confirm:
            seq = self._confirm(name, goals, seq, sent)
        return seq

    def _send_seq(self, name: str, goals: dict[str, int]) -> tuple[int, float]:
        seq = self._seq
        sent = time.monotonic()
        self._send(name, {**goals, "Seq": seq})
        self._seq = (seq + 1) % cc.SEQ_MODULO
        self._last_sent = (seq, sent)
        self._last_goals = (name, goals)
        return seq, sent

    def _confirm(self, name: str, goals: dict[str, int], seq: int, sent: float) -> int:
        """Wait for setpoint `seq`'s answer; when the frame or its STATUS was lost, send the same goals
        again under a new sequence number (idempotent) up to `retries` times. Returns the answered seq."""
        for attempt in range(self.retries + 1):
            # Every setpoint is answered, each answer may take a reply latency, and an adapter may hand a
            # backlog over in one batch: allow one timeout per setpoint still unanswered, plus two.
            with self._cv:
                echoed = self._status.seq if self._status is not None else seq
            backlog = min((seq - echoed) % cc.SEQ_MODULO, STREAM_WINDOW)
            try:
                self.await_setpoint(seq, since_s=sent, timeout_s=(2 + backlog) * self.attempt_timeout(attempt))
                return seq
            except LinkTimeout:
                if attempt == self.retries:
                    raise
            self.retries_used += 1
            time.sleep(self.backoff(attempt + 1))
            seq, sent = self._send_seq(name, goals)
        return seq

    def await_setpoint(self, seq: int, since_s: float | None = None, timeout_s: float | None = None) -> ArmStatus:
        """Wait for the answer to setpoint `seq` (sent at monotonic `since_s`): its STATUS, or raise its refusal."""
        if since_s is None:
            since_s = self._last_sent[1] if self._last_sent and self._last_sent[0] == seq else 0.0

        def answered() -> bool:
            st = self._status
            return (st is not None and st.seq == seq and st.received_s >= since_s) or any(
                f.signals["Seq"] == seq for f in self._refused)

        # Silence, not slowness, is a timeout: while STATUS frames keep coming (a backlog of streamed
        # setpoints being worked through), keep waiting.
        limit = self.timeout_s if timeout_s is None else timeout_s
        while True:
            before = self._status

            def progress(before: ArmStatus | None = before) -> bool:
                return answered() or self._status is not before

            if not self._wait_for(progress, limit):
                raise LinkTimeout(f"setpoint {seq}: no STATUS or ERROR from node {self.node} on '{self.channel}' "
                                  f"within {limit:g} s; is the arm powered and on this node id?")
            with self._cv:
                done = answered()
            if done:
                break
        self.raise_refusals()
        assert self._status is not None
        return self._status

    def stream_setpoints(self, setpoints: Iterable[tuple[int, int, int]], period_s: float) -> int:
        """Send triples on a fixed period; confirm the last one so a late refusal is not missed.

        The sequence number is 8 bits, so an answer names its setpoint unambiguously only while fewer than
        256 are unanswered: every STREAM_WINDOW setpoints the stream waits for the latest one's answer.
        """
        n = 0
        batch: list[tuple[int, int, int]] = []
        for sp in setpoints:
            batch.append(sp)
            if len(batch) == STREAM_WINDOW:
                n += super().stream_setpoints(batch, period_s)
                self._confirm_last()
                batch = []
        if batch:
            n += super().stream_setpoints(batch, period_s)
            self._confirm_last()
        return n

    def _confirm_last(self) -> None:
        assert self._last_sent is not None and self._last_goals is not None
        self._confirm(*self._last_goals, *self._last_sent)

    def raise_refusals(self) -> None:
        """Raise DeviceStatusError for the oldest setpoint refusal not yet raised (and forget it)."""
        with self._cv:
            if not self._refused:
                return
            f = self._refused.popleft()
        s = f.signals
        kind = cc.ErrorKind(s["Kind"]).name
        raise DeviceStatusError(s["ServoId"], s["ErrorBits"], f"setpoint seq {s['Seq']} ({kind})")

    def estop(self) -> None:
        """ESTOP (engage) to this node; confirmed by a STATUS with EstopActive, re-sent until then."""
        self._estop_frame(engage=True)

    def release_estop(self) -> None:
        """ESTOP with Engage=0: clears the latch (torque stays off until the host enables it)."""
        self._estop_frame(engage=False)

    def _estop_frame(self, engage: bool) -> None:
        sent = time.monotonic()

        def confirmed() -> bool:
            st = self._status
            return st is not None and st.received_s >= sent and st.estop == engage

        for attempt in range(self.retries + 1):
            if attempt:
                self.retries_used += 1
                time.sleep(self.backoff(attempt))
            self._send("ESTOP", {"Engage": int(engage)})
            if self._wait_for(confirmed, self.attempt_timeout(attempt)):
                return
        raise LinkTimeout(f"e-stop {'engage' if engage else 'release'}: node {self.node} on '{self.channel}' did "
                          f"not confirm after {self.retries + 1} attempts; cut the arm's power")

    # ---- what the arm reported ---------------------------------------------------------------
    @property
    def status(self) -> ArmStatus | None:
        """The latest STATUS (None before the first)."""
        return self._status

    @property
    def heartbeat(self) -> ArmHeartbeat | None:
        """The latest DEVICE_HEARTBEAT (None before the first)."""
        return self._heartbeat

    def errors(self) -> list[cc.CanFrame]:
        """Every ERROR frame received so far (up to the last 256), oldest first."""
        with self._cv:
            return list(self._errors)

    def wait_heartbeat(self, timeout_s: float = 1.0) -> ArmHeartbeat:
        """Wait for the next DEVICE_HEARTBEAT (the arm sends one every 100 ms)."""
        before = self._heartbeat

        def fresh() -> bool:
            return self._heartbeat is not None and self._heartbeat is not before

        if not self._wait_for(fresh, timeout_s):
            raise LinkTimeout(f"no DEVICE_HEARTBEAT from node {self.node} on '{self.channel}' within {timeout_s:g} s "
                              "(heartbeat period 100 ms); is the arm powered and on this node id?")
        assert self._heartbeat is not None
        return self._heartbeat
