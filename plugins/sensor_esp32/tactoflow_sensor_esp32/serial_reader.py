"""Read decoded frames from one tactile patch over a serial port, surviving unplug/replug.

Runtime-independent: no threads of its own. A caller (the source stage, a script, a
test) calls :meth:`SerialFrameReader.poll` in a loop, or iterates :meth:`frames`.
On a SerialException/OSError the port is closed, `connected` turns False, and it is
reopened with exponential backoff; the path (or VID/PID) is resolved again each time,
so a device that comes back as /dev/ttyUSB1 is still found.
"""

from __future__ import annotations

import errno
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import serial
import serial.tools.list_ports

from tactoflow.errors import TactoflowError

from .clock import DeviceClock
from .protocol import BROADCAST, DecoderStats, Frame, FrameDecoder, PacketType, encode_command

log = logging.getLogger(__name__)

DEFAULT_BAUD = 2_000_000


@dataclass
class ReaderStats:
    """Connection counters; decoder counters are in `decoder`."""

    connects: int = 0
    disconnects: int = 0
    reconnect_attempts: int = 0
    bytes_read: int = 0
    commands_sent: int = 0
    last_error: str = ""


@dataclass(frozen=True)
class TimedFrame:
    """A frame plus when it arrived and the drift-corrected host time of its scan."""

    frame: Frame
    host_rx_s: float  # time.monotonic() when its bytes were read
    host_s: float  # device timestamp mapped to the time.monotonic() timebase


def _is_permission_error(e: BaseException) -> bool:
    if isinstance(e, PermissionError):
        return True
    err = getattr(e, "errno", None)
    if err in (errno.EACCES, errno.EPERM):
        return True
    return "Permission denied" in str(e) or "[Errno 13]" in str(e)


def _is_missing_error(e: BaseException) -> bool:
    if isinstance(e, FileNotFoundError):
        return True
    err = getattr(e, "errno", None)
    return err in (errno.ENOENT, errno.ENODEV, errno.ENXIO) or "No such file" in str(e)


class SerialFrameReader:
    """Frames from one ESP32 patch: port by path, or by USB `vid`/`pid` (and `serial_number`).

    The first :meth:`open` raises TactoflowError when the port is missing, ambiguous or
    not permitted; after that, losing the port is never an error: the reader reconnects
    with backoff (`backoff_initial_s` doubling up to `backoff_max_s`) and keeps counting.
    """

    def __init__(
        self,
        port: str | None = None,
        *,
        vid: int | None = None,
        pid: int | None = None,
        serial_number: str | None = None,
        baud: int = DEFAULT_BAUD,
        patch_id: int | None = None,
        rate_hz: int | None = None,
        send_start: bool = True,
        read_timeout_s: float = 0.05,
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 5.0,
        on_state: Callable[[bool, str], None] | None = None,
        clock: DeviceClock | None = None,
    ):
        if (port is None) == (vid is None or pid is None):
            raise TactoflowError("serial reader: give either port=PATH or both vid= and pid=, not both or neither")
        if baud <= 0:
            raise TactoflowError(f"serial reader: baud {baud} must be a positive integer, e.g. {DEFAULT_BAUD}")
        if rate_hz is not None and not 200 <= rate_hz <= 500:
            raise TactoflowError(f"serial reader: rate_hz {rate_hz} is outside 200..500 Hz; pick a rate in range")
        self.port = port
        self.vid, self.pid, self.serial_number = vid, pid, serial_number
        self.baud = baud
        self.patch_id = patch_id
        self.rate_hz = rate_hz
        self.send_start = send_start
        self.read_timeout_s = read_timeout_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.on_state = on_state
        self.decoder = FrameDecoder(patch_ids=None if patch_id is None else frozenset({patch_id}))
        self.clock = clock if clock is not None else DeviceClock()
        self.stats = ReaderStats()
        self._ser: serial.Serial | None = None
        self._path: str | None = None
        self._backoff = backoff_initial_s
        self._next_attempt = 0.0
        self._opened_once = False
        self._closed = False
        self._stop = threading.Event()
        self._cmd_seq = 0
        self._lock = threading.Lock()

    # -- state ---------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._ser is not None

    @property
    def decoder_stats(self) -> DecoderStats:
        return self.decoder.stats

    def counters(self) -> dict[str, int | str | bool]:
        """All counters in one flat dict (for logs, status messages, tests)."""
        d: dict[str, int | str | bool] = dict(self.decoder.stats.as_dict())
        d.update(self.stats.__dict__)
        d["connected"] = self.connected
        d["clock_resets"] = self.clock.resets
        return d

    # -- port ----------------------------------------------------------------------

    def resolve_port(self) -> str:
        """The device path: `port` itself, or the one port matching vid/pid(/serial_number)."""
        if self.port is not None:
            return self.port
        ports = [p for p in serial.tools.list_ports.comports()
                 if p.vid == self.vid and p.pid == self.pid
                 and (self.serial_number is None or p.serial_number == self.serial_number)]
        want = f"USB {self.vid:04x}:{self.pid:04x}" + (f" serial {self.serial_number}" if self.serial_number else "")
        if not ports:
            seen = ", ".join(f"{p.device} ({p.vid or 0:04x}:{p.pid or 0:04x})" for p in serial.tools.list_ports.comports())
            raise TactoflowError(f"serial port {want}: no such device is plugged in (seen: {seen or 'none'}); "
                                 "check the cable or give port=PATH")
        if len(ports) > 1:
            raise TactoflowError(f"serial port {want}: {len(ports)} devices match "
                                 f"({', '.join(p.device for p in ports)}); add serial_number= or give port=PATH")
        return ports[0].device

    def open(self) -> None:
        """Open the port now; raises TactoflowError with the fix if it cannot be opened."""
        self._closed = False
        self._stop.clear()
        path = self.resolve_port()
        try:
            self._connect(path)
        except (serial.SerialException, OSError) as e:
            raise self._user_error(path, e) from e
        self._opened_once = True

    def _user_error(self, path: str, e: BaseException) -> TactoflowError:
        if _is_permission_error(e):
            return TactoflowError(f"serial port {path}: permission denied; add your user to the dialout group "
                                  "(sudo usermod -aG dialout $USER) and log in again")
        if _is_missing_error(e):
            return TactoflowError(f"serial port {path}: not found; plug the patch in, or list ports with "
                                  "`python -m serial.tools.list_ports`")
        return TactoflowError(f"serial port {path}: cannot open ({e}); check that no other program holds it")

    def _connect(self, path: str) -> None:
        ser = serial.Serial(path, self.baud, timeout=self.read_timeout_s, write_timeout=1.0, exclusive=True)
        try:
            ser.reset_input_buffer()  # bytes queued before we looked are stale
            self._ser = ser
            self._path = path
            self.decoder.reset_sequence()
            self.stats.connects += 1
            self._backoff = self.backoff_initial_s
            if self.rate_hz is not None:
                self.send_command(PacketType.SET_RATE, rate_hz=self.rate_hz)
            if self.send_start:
                self.send_command(PacketType.START)
        except (serial.SerialException, OSError):
            self._ser = None
            ser.close()
            raise
        log.info("serial port %s: connected at %d baud", path, self.baud)
        if self.on_state:
            self.on_state(True, f"serial port {path}: connected")

    def _drop(self, e: BaseException) -> None:
        path = self._path or self.port or "?"
        self.stats.disconnects += 1
        self.stats.last_error = f"{type(e).__name__}: {e}"
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError) as close_err:  # already gone; nothing to flush
                log.debug("serial port %s: close after loss failed: %s", path, close_err)
        self._next_attempt = time.monotonic() + self._backoff
        msg = f"serial port {path}: lost ({e}); reconnecting in {self._backoff:.2f} s"
        log.warning(msg)
        if self.on_state:
            self.on_state(False, msg)

    def _try_reconnect(self) -> None:
        if time.monotonic() < self._next_attempt:
            return
        self.stats.reconnect_attempts += 1
        try:
            self._connect(self.resolve_port())
        except (TactoflowError, serial.SerialException, OSError) as e:
            self.stats.last_error = f"{type(e).__name__}: {e}"
            self._backoff = min(self._backoff * 2.0, self.backoff_max_s)
            self._next_attempt = time.monotonic() + self._backoff

    def close(self) -> None:
        """Close the port and make :meth:`frames` return; safe from another thread."""
        self._closed = True
        self._stop.set()
        with self._lock:
            ser, self._ser = self._ser, None
            if ser is not None:
                ser.close()

    def __enter__(self) -> SerialFrameReader:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- data ----------------------------------------------------------------------

    def send_command(self, command: PacketType, *, rate_hz: int | None = None, patch_id: int | None = None) -> int:
        """Send one host command; returns its command sequence (echoed in the device's ACK)."""
        if self._ser is None:
            raise TactoflowError(f"serial port {self._path or self.port}: not connected; wait for `connected`")
        self._cmd_seq = (self._cmd_seq + 1) & 0xFFFFFFFF
        target = patch_id if patch_id is not None else (self.patch_id if self.patch_id is not None else BROADCAST)
        self._ser.write(encode_command(command, patch_id=target, sequence=self._cmd_seq, rate_hz=rate_hz))
        self.stats.commands_sent += 1
        return self._cmd_seq

    def poll(self, max_data: int | None = None) -> list[TimedFrame]:
        """Read what is available (waiting at most read_timeout_s) and return decoded frames.

        While disconnected it sleeps until the next reconnect attempt is due (bounded by
        read_timeout_s) and returns []; it never raises for a lost port. ``max_data``: return at most
        that many DATA frames; what follows them stays buffered, not yet decoded or counted, and the
        next poll returns it first.
        """
        if self._closed:
            return []
        if self.decoder.pending():  # packets left by a max_data poll: no read
            return self._timed(self.decoder.feed(b"", max_data), time.monotonic())
        if self._ser is None:
            if not self._opened_once:
                self.open()
            else:
                wait = max(0.0, min(self._next_attempt - time.monotonic(), self.read_timeout_s))
                if self._stop.wait(wait):
                    return []
                self._try_reconnect()
            if self._ser is None:
                return []
        try:
            with self._lock:
                ser = self._ser
                if ser is None:
                    return []
                data = ser.read(max(1, ser.in_waiting))
        except (serial.SerialException, OSError, TypeError) as e:
            # TypeError: pyserial reading from a port closed under it by close().
            if self._closed:
                return []
            self._drop(e)
            return []
        if not data:
            return []
        now = time.monotonic()
        self.stats.bytes_read += len(data)
        return self._timed(self.decoder.feed(data, max_data), now)

    def _timed(self, frames, now: float) -> list[TimedFrame]:
        out = []
        for f in frames:
            host_s = self.clock.update(f.timestamp_us, now) if f.type == PacketType.DATA else now
            out.append(TimedFrame(f, now, host_s))
        return out

    def frames(self) -> Iterator[TimedFrame]:
        """Yield frames until :meth:`close` (opens the port first if needed)."""
        if self._ser is None and not self._opened_once:
            self.open()
        while not self._closed:
            yield from self.poll()
