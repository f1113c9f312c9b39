"""Start the firmware emulator (`firmware/build/tactoflow-emu`) on a pseudo-terminal.

The emulator runs the same portable C core as the ESP32 against a simulated ADC and
writes real frames at the real rate to a pty, so the host side reads it exactly as it
reads a USB serial port. This module finds the ``firmware/`` folder, builds the
emulator with make when the binary is missing or stale, and owns the child process.
"""

from __future__ import annotations

import collections
import shutil
import subprocess
import threading
from pathlib import Path

from tactoflow.errors import TactoflowError

BINARY = Path("build") / "tactoflow-emu"


def find_firmware_dir(hint: str = "") -> Path:
    """The ``firmware/`` folder: ``hint`` if given, else searched upward from the cwd and this package."""
    if hint:
        p = Path(hint).expanduser()
        if (p / "emulator" / "tf_emu.c").is_file():
            return p.resolve()
        raise TactoflowError(f"firmware_dir {p}: no emulator/tf_emu.c there; point it at the checkout's firmware/ folder")
    starts = [Path.cwd(), Path(__file__).resolve().parent]
    for start in starts:
        for d in (start, *start.parents):
            cand = d / "firmware"
            if (cand / "emulator" / "tf_emu.c").is_file():
                return cand.resolve()
    raise TactoflowError("emulate: no firmware/ folder (with emulator/tf_emu.c) above the working directory or the "
                         "plugin; run from a tactoflow checkout or set firmware_dir / emulator_binary")


def build_emulator(firmware_dir: Path) -> Path:
    """``make -C firmware emulator`` (a no-op when up to date); returns the binary."""
    binary = firmware_dir / BINARY
    missing = [t for t in ("make", "gcc") if shutil.which(t) is None]
    if missing:
        if binary.is_file():
            return binary  # prebuilt, and no toolchain to check it is current
        raise TactoflowError(f"emulate: {' and '.join(missing)} not installed, so {binary} cannot be built; "
                             "install them (apt-get install build-essential) or set emulator_binary to a prebuilt tactoflow-emu")
    r = subprocess.run(["make", "-C", str(firmware_dir), "emulator"], capture_output=True, text=True, timeout=300)
    if r.returncode != 0 or not binary.is_file():
        last = (r.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise TactoflowError(f"emulate: `make -C {firmware_dir} emulator` failed: {last}; fix the build or set emulator_binary")
    return binary


class EmulatorProcess:
    """One ``tactoflow-emu --pty`` child. :meth:`start` returns the pty path (or ``link``)."""

    def __init__(self, binary: Path, *, rate_hz: int, patch_id: int, baud: int, link: str = "",
                 extra_args: list[str] | tuple[str, ...] = ()):
        self.binary = Path(binary)
        self.args = ["--pty", "--rate", str(rate_hz), "--patch-id", str(patch_id), "--baud", str(baud)]
        if link:
            self.args += ["--link", link]
        self.args += [str(a) for a in extra_args]
        self.link = link
        self.proc: subprocess.Popen | None = None
        self.pty = ""
        self.stderr_tail: collections.deque[str] = collections.deque(maxlen=20)
        self._drain: threading.Thread | None = None

    def start(self, timeout_s: float = 10.0) -> str:
        try:
            self.proc = subprocess.Popen([str(self.binary), *self.args], stdin=subprocess.DEVNULL,
                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        except OSError as e:
            raise TactoflowError(f"emulate: cannot run {self.binary}: {e.strerror}; rebuild it with `make -C firmware emulator`") from None
        line = [""]
        t = threading.Thread(target=lambda: line.__setitem__(0, self.proc.stdout.readline()), daemon=True)
        t.start()
        t.join(timeout_s)
        self.pty = line[0].strip()
        if not self.pty.startswith("/"):
            err = self._stop_and_read()
            raise TactoflowError(f"emulate: {self.binary.name} {' '.join(self.args)} did not report a pty "
                                 f"({err or 'no output'}); check the emulator_args")
        self._drain = threading.Thread(target=self._drain_stderr, name="tf-emu-stderr", daemon=True)
        self._drain.start()
        return self.link or self.pty

    def _drain_stderr(self) -> None:
        stream = self.proc.stderr if self.proc is not None else None
        for ln in stream or ():
            self.stderr_tail.append(ln.rstrip())

    def _stop_and_read(self) -> str:
        if self.proc is None:
            return ""
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            _, err = self.proc.communicate(timeout=5)
        except (subprocess.TimeoutExpired, ValueError):
            err = ""
        return " ".join((err or "").split())[:300]

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> str:
        """SIGTERM, wait; returns the emulator's last stderr line (its summary)."""
        if self.proc is None:
            return ""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self._drain is not None:
            self._drain.join(2)
        return self.stderr_tail[-1] if self.stderr_tail else ""
