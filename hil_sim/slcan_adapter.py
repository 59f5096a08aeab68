"""The emulator's USB-CAN adapter: the device side of the slcan (Lawicel ASCII) protocol.

`SlcanAdapter` is the pure core: bytes from the host in, reply bytes out; the CAN frames the host
transmits go to a callback (the arm's CanDeviceAdapter) whose replies come back as `t...` lines.
It answers like a Lawicel CANUSB: CR for OK, BEL for an error (a command in the wrong channel
state, bad hex, wrong length), `z`/`Z` after a transmitted frame. python-can's slcan backend
sends `C`, `S8`, an empty line, `O`, `O` at open without reading any reply; with these rules the
first `C` (channel already closed) and the second `O` (already open) get BEL and the channel ends
open at 1 Mbit/s, which is what a real adapter does.

`SlcanPtyServer` / `SlcanTcpServer` run the core on a pty (host opens `/dev/pts/N`, python-can
channel `/dev/pts/N@1000000`) or on a TCP port (channel `socket://127.0.0.1:PORT`) in a thread.
`python -m hil_sim.slcan_adapter` serves the shipped profile's control tables that way.
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable

import can

from firmware_proto.pty_serve import Pty, Pump, serve_tcp, stop_event

OK = b"\r"
ERR = b"\a"
BITRATES = {0: 10_000, 1: 20_000, 2: 50_000, 3: 100_000, 4: 125_000, 5: 250_000, 6: 500_000, 7: 750_000,
            8: 1_000_000}
HW_VERSION = "10"
SW_VERSION = "13"
SERIAL_NUMBER = "CA01"
MAX_LINE = 64  # longest valid command is T + 8 id + 1 dlc + 16 data = 26 chars; beyond that is garbage
STATUS_OVERRUN = 0x08  # F flags bit 3: data overrun (we dropped frames to the host)

OnFrame = Callable[[can.Message], Iterable[can.Message]]


class SlcanAdapter:
    """Pure slcan adapter state machine: `feed(host_bytes) -> reply_bytes`."""

    def __init__(self, on_frame: OnFrame | None = None, default_bitrate: int = 1_000_000) -> None:
        self.on_frame = on_frame
        self.bitrate = default_bitrate  # a CANable remembers the last rate; O without S uses it
        self.is_open = False
        self.listen_only = False
        self.timestamps = False
        self.flags = 0
        self._line = bytearray()
        self._overlong = False
        self._t0 = time.monotonic()
        self.frames_from_host = 0
        self.frames_to_host = 0
        self.errors = 0  # commands answered with BEL

    # ---- host -> adapter -------------------------------------------------------------------
    def feed(self, data: bytes) -> bytes:
        """Consume host bytes (any chunking); return everything the adapter sends back."""
        out = bytearray()
        for b in data:
            if b == 0x0D:
                if self._overlong:
                    self._overlong = False
                    out += self._bel()
                else:
                    out += self._command(bytes(self._line))
                self._line.clear()
            elif b == 0x0A:
                continue  # tolerate CRLF from terminal programs
            elif len(self._line) >= MAX_LINE:
                self._overlong = True  # garbage: drop until the next CR, then answer BEL once
                self._line.clear()
            elif not self._overlong:
                self._line.append(b)
        return bytes(out)

    def _bel(self) -> bytes:
        self.errors += 1
        return ERR

    def _command(self, line: bytes) -> bytes:
        if not line:
            return OK
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            return self._bel()
        cmd, arg = text[0], text[1:]
        if cmd in "tTrR":
            return self._transmit(cmd, arg)
        handler = _COMMANDS.get(cmd)
        reply = handler(self, arg) if handler else None
        return self._bel() if reply is None else reply

    # one small method per adapter command: the reply, or None for BEL
    def _set_bitrate(self, arg: str) -> bytes | None:  # S<n>
        if self.is_open or len(arg) != 1 or not arg.isdigit() or int(arg) not in BITRATES:
            return None
        self.bitrate = BITRATES[int(arg)]
        return OK

    def _set_btr(self, arg: str) -> bytes | None:  # s<BTR0><BTR1>: accepted, rate unknown to us
        return None if self.is_open or len(arg) != 4 or not _is_hex(arg) else OK

    def _open(self, arg: str, listen_only: bool = False) -> bytes | None:  # O / L
        if self.is_open or arg:
            return None
        self.is_open, self.listen_only = True, listen_only
        return OK

    def _close_channel(self, arg: str) -> bytes | None:  # C
        if not self.is_open or arg:
            return None
        self.is_open = False
        return OK

    def _version(self, arg: str) -> bytes | None:  # V
        return None if arg else f"V{HW_VERSION}{SW_VERSION}\r".encode()

    def _serial(self, arg: str) -> bytes | None:  # N
        return None if arg else f"N{SERIAL_NUMBER}\r".encode()

    def _status_flags(self, arg: str) -> bytes | None:  # F: reading the flags clears them, as on a CANUSB
        if arg or not self.is_open:
            return None
        flags, self.flags = self.flags, 0
        return f"F{flags:02X}\r".encode()

    def _set_timestamps(self, arg: str) -> bytes | None:  # Z0 / Z1
        if arg not in ("0", "1") or self.is_open:
            return None
        self.timestamps = arg == "1"
        return OK

    def _transmit(self, cmd: str, arg: str) -> bytes:
        if not self.is_open or self.listen_only:
            return self._bel()
        extended = cmd in "TR"
        id_len = 8 if extended else 3
        if len(arg) < id_len + 1 or not _is_hex(arg[:id_len]) or not arg[id_len].isdigit():
            return self._bel()
        arb_id, dlc = int(arg[:id_len], 16), int(arg[id_len])
        payload = arg[id_len + 1:]
        remote = cmd in "rR"
        if dlc > 8 or arb_id > (0x1FFFFFFF if extended else 0x7FF):
            return self._bel()
        if remote:
            if payload:
                return self._bel()
            data = b""
        else:
            if len(payload) != 2 * dlc or (payload and not _is_hex(payload)):
                return self._bel()
            data = bytes.fromhex(payload)
        msg = can.Message(arbitration_id=arb_id, is_extended_id=extended, is_remote_frame=remote, dlc=dlc,
                          data=data, timestamp=time.time(), is_rx=True)
        self.frames_from_host += 1
        reply = bytearray(b"Z\r" if extended else b"z\r")
        if self.on_frame is not None:
            reply += self.to_host(self.on_frame(msg))
        return bytes(reply)

    # ---- bus -> host -----------------------------------------------------------------------
    def to_host(self, msgs: Iterable[can.Message]) -> bytes:
        """Encode frames the bus delivers to the host; dropped (not an error) while closed."""
        out = bytearray()
        for m in msgs:
            if self.is_open:
                out += self.encode_frame(m)
                self.frames_to_host += 1
        return bytes(out)

    def encode_frame(self, m: can.Message) -> bytes:
        if m.is_extended_id:
            head = f"{'R' if m.is_remote_frame else 'T'}{m.arbitration_id:08X}{m.dlc:d}"
        else:
            head = f"{'r' if m.is_remote_frame else 't'}{m.arbitration_id:03X}{m.dlc:d}"
        body = "" if m.is_remote_frame else bytes(m.data).hex().upper()
        stamp = f"{int((time.monotonic() - self._t0) * 1000) % 60000:04X}" if self.timestamps else ""
        return f"{head}{body}{stamp}\r".encode()

    def note_overrun(self) -> None:
        self.flags |= STATUS_OVERRUN


_COMMANDS: dict[str, Callable[[SlcanAdapter, str], bytes | None]] = {
    "S": SlcanAdapter._set_bitrate, "s": SlcanAdapter._set_btr, "O": SlcanAdapter._open,
    "L": lambda a, arg: a._open(arg, listen_only=True), "C": SlcanAdapter._close_channel,
    "V": SlcanAdapter._version, "N": SlcanAdapter._serial, "F": SlcanAdapter._status_flags,
    "Z": SlcanAdapter._set_timestamps,
}


def _is_hex(s: str) -> bool:
    return bool(s) and all(c in "0123456789abcdefABCDEF" for c in s)


Tick = Callable[[float], Iterable[can.Message]]


class _Server:
    """The adapter behind a transport: host bytes in, reply bytes out, `tick` frames every period.

    The serving loop is firmware_proto.pty_serve's, on a pty or on each TCP connection in turn.
    """

    def __init__(self, on_frame: OnFrame, tick: Tick | None = None, tick_period_s: float = 0.01,
                 lock: threading.Lock | None = None) -> None:
        self._on_frame = on_frame
        self._tick = tick
        self._period = tick_period_s
        self._lock = lock or threading.Lock()  # the device is shared with the emulator's control loop
        self.adapter = SlcanAdapter(self._locked_frame)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def _locked_frame(self, msg: can.Message) -> list[can.Message]:
        with self._lock:
            return list(self._on_frame(msg))

    def _ticked(self) -> bytes:
        with self._lock:
            msgs = list(self._tick(time.monotonic()))  # type: ignore[misc]
        return self.adapter.to_host(msgs)

    def _new_pump(self) -> Pump:
        return Pump(lambda data: self.adapter.feed(data), self._ticked if self._tick else None, self._period,
                    lambda: self.adapter.note_overrun())

    def start(self) -> _Server:
        self._thread = threading.Thread(target=self._run_guarded, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as e:  # surfaced to the owner through .error / stop()
            self.error = e

    def _run(self) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._close()
        if self.error is not None:
            raise RuntimeError(f"slcan server failed: {self.error}") from self.error

    def _close(self) -> None:
        pass

    def __enter__(self) -> _Server:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class SlcanPtyServer(_Server):
    """slcan adapter on a pseudo-terminal; the host opens `self.path` (e.g. `/dev/pts/7`)."""

    def __init__(self, on_frame: OnFrame, tick: Tick | None = None, tick_period_s: float = 0.01,
                 lock: threading.Lock | None = None) -> None:
        super().__init__(on_frame, tick, tick_period_s, lock)
        self._pty = Pty()  # opened now, so the path is known before start(); hosts can reconnect
        self.path = self._pty.path

    @property
    def channel(self) -> str:
        """python-can slcan channel string for this pty."""
        return f"{self.path}@1000000"

    def _run(self) -> None:
        pump = self._new_pump()
        while not self._stop.is_set():
            if not pump.round(self._pty.master):
                time.sleep(self._period)

    def _close(self) -> None:
        self._pty.close()


class SlcanTcpServer(_Server):
    """slcan adapter on a TCP port (python-can channel `socket://HOST:PORT`), one host at a time."""

    def __init__(self, on_frame: OnFrame, tick: Tick | None = None, tick_period_s: float = 0.01,
                 lock: threading.Lock | None = None, host: str = "127.0.0.1", port: int = 0) -> None:
        super().__init__(on_frame, tick, tick_period_s, lock)
        self._sock = socket.create_server((host, port))
        self._sock.settimeout(0.1)
        self.host, self.port = self._sock.getsockname()[:2]

    @property
    def channel(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def _run(self) -> None:
        serve_tcp(self._sock, self._stop, self._new_connection)

    def _new_connection(self) -> Pump:
        self.adapter = SlcanAdapter(self._locked_frame)  # a new USB plug-in: fresh adapter state
        return self._new_pump()

    def _close(self) -> None:
        self._sock.close()


class BusServer:
    """Serve frames on any python-can bus (e.g. `virtual`, in-process) with the same callbacks, in a thread."""

    def __init__(self, bus: can.BusABC, on_frame: OnFrame, tick: Tick | None = None, tick_period_s: float = 0.01,
                 lock: threading.Lock | None = None) -> None:
        self.bus = bus
        self._on_frame = on_frame
        self._tick = tick
        self._period = tick_period_s
        self._lock = lock or threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def _run(self) -> None:
        next_tick = time.monotonic()
        try:
            while not self._stop.is_set():
                msg = self.bus.recv(timeout=max(0.0, min(self._period, next_tick - time.monotonic())))
                out: list[can.Message] = []
                with self._lock:
                    if msg is not None:
                        out += self._on_frame(msg)
                    if self._tick and time.monotonic() >= next_tick:
                        out += self._tick(time.monotonic())
                        next_tick = time.monotonic() + self._period
                for m in out:
                    self.bus.send(m)
        except BaseException as e:  # surfaced by stop()
            self.error = e

    def start(self) -> BusServer:
        self._thread = threading.Thread(target=self._run, name="can-bus-server", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.error is not None:
            raise RuntimeError(f"CAN bus server failed: {self.error}") from self.error

    def __enter__(self) -> BusServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    """Serve the profile's control tables as an slcan USB-CAN adapter until SIGINT/SIGTERM."""
    from firmware_proto.can_device import CanDeviceAdapter
    from firmware_proto.device import ControlTableDevice
    from firmware_proto.profile import ProfileError, load_profile

    ap = argparse.ArgumentParser(prog="python -m hil_sim.slcan_adapter", description=main.__doc__)
    ap.add_argument("--profile", help="device profile TOML (default: the shipped hobby SCARA)")
    ap.add_argument("--node", type=int, default=1, help="CAN node id of the arm, 1..15 (default 1)")
    ap.add_argument("--tcp", type=int, metavar="PORT", help="serve on TCP PORT (socket://) instead of a pty")
    args = ap.parse_args(argv)
    try:
        profile = load_profile(args.profile)
        adapter = CanDeviceAdapter(ControlTableDevice(profile), node=args.node)
        if args.tcp is not None:
            server: _Server = SlcanTcpServer(adapter.handle, adapter.poll, port=args.tcp)
        else:
            server = SlcanPtyServer(adapter.handle, adapter.poll)
    except (ProfileError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    done = stop_event()
    with server:
        print(f"slcan channel: {server.channel}", flush=True)  # type: ignore[attr-defined]
        while not done.wait(0.2):
            if server.error is not None:
                break
    return 0


if __name__ == "__main__":
    sys.exit(main())
