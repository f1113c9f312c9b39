"""The ``sensor_esp32`` source stage: one ESP32 patch over pyserial -> ``tactoflow.RawFrame``.

Frames are read by :class:`~tactoflow_sensor_esp32.serial_reader.SerialFrameReader`
(CRC check, resync on garbage, reconnect with backoff); every counter it keeps goes
into ``ctx.count`` as it changes, so `tactoflow run` prints CRC failures, resyncs and
sequence gaps beside the stage. Each frame's device timestamp is mapped to host wall
time by the reader's drift-corrected :class:`~tactoflow_sensor_esp32.clock.DeviceClock`.

``emulate: true`` starts the firmware emulator on a pseudo-terminal (building it first
if needed) and reads it through the very same reader, so the emulated pipeline differs
from the real one in that one parameter.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import tactoflow
from tactoflow.errors import TactoflowError
from tactoflow.messages import RawFrame
from tactoflow.stage import Kind, Port, Stage, param

from .protocol import PacketType, StatusCode

log = logging.getLogger(__name__)

#: reader/decoder counters mirrored into ctx.count (name -> counter name)
_COUNTERS = ("crc_failures", "resyncs", "cobs_errors", "bad_version", "bad_length", "bad_magic", "bytes_dropped",
             "sequence_gaps", "frames_lost", "device_resets", "unknown_patch", "connects", "disconnects",
             "reconnect_attempts", "clock_resets")


class SensorESP32(Stage):
    name = "sensor_esp32"
    kind = Kind.SOURCE
    summary = "ESP32 tactile patch over USB serial (or the firmware emulator on a pty): raw 12-bit frames"
    outputs = (Port("raw", RawFrame.type_name, "raw 12-bit ADC frames; host_time_ns = drift-corrected device clock"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        port: str = param("", "serial device path, e.g. /dev/ttyUSB0 (or give vid and pid); ignored with emulate")
        vid: int = param(0, "USB vendor id to find the port by (with pid), e.g. 0x10c4; 0 = use port", minimum=0, maximum=0xFFFF)
        pid: int = param(0, "USB product id (with vid), e.g. 0xea60", minimum=0, maximum=0xFFFF)
        serial_number: str = param("", "USB serial number, when several patches share vid:pid")
        baud: int = param(2_000_000, "UART rate; 2 Mbaud carries 500 Hz (921600 tops out near 400 Hz)", minimum=1)
        patch_id: int = param(0, "patch id to accept; frames of other patches are counted as unknown_patch", minimum=0, maximum=254)
        rate_hz: int = param(200, "frame rate sent to the device with SET_RATE on every (re)connect", minimum=200, maximum=500)
        send_start: bool = param(True, "send START on every (re)connect")
        frames: int = param(0, "stop after this many DATA frames (0 = run until stopped)", minimum=0)
        backoff_max_s: float = param(5.0, "longest wait between reconnect attempts after an unplug (s)", minimum=0.01)
        emulate: bool = param(False, "run the firmware emulator on a pty instead of opening a real port")
        emulator_args: list[str] = param([], "extra tactoflow-emu arguments, e.g. ['--field', 'rest.txt', '--noise', '0']")
        emulator_binary: str = param("", "prebuilt tactoflow-emu to run (default: build firmware/ with make)")
        firmware_dir: str = param("", "the firmware/ folder to build the emulator from (default: found above the cwd)")

        def __post_init__(self) -> None:
            if self.emulate:
                return
            if bool(self.vid) != bool(self.pid):
                raise ValueError("sensor_esp32: give both vid and pid (USB ids), or neither and a port path")
            if self.vid and self.port:
                raise ValueError("sensor_esp32: give either port or vid/pid, not both")
            if not self.vid and not self.port:
                raise ValueError("sensor_esp32: no port; set port: /dev/ttyUSB0 (or vid/pid), or emulate: true")

    def start(self, ctx) -> None:
        from .serial_reader import SerialFrameReader

        p = self.params
        self._emu = None
        self._ctx = ctx
        port = p.port or None
        vid = pid = None
        if p.emulate:
            from .emulator import EmulatorProcess, build_emulator, find_firmware_dir

            binary = p.emulator_binary or str(build_emulator(find_firmware_dir(p.firmware_dir)))
            self._emu = EmulatorProcess(binary, rate_hz=p.rate_hz, patch_id=p.patch_id, baud=p.baud,
                                        extra_args=p.emulator_args)
            port = self._emu.start()
            ctx.log(f"emulate: {binary} on {port} at {p.rate_hz} Hz, patch {p.patch_id}")
        elif p.vid:
            port, vid, pid = None, p.vid, p.pid
        self._reader = SerialFrameReader(port, vid=vid, pid=pid, serial_number=p.serial_number or None, baud=p.baud,
                                         patch_id=p.patch_id, rate_hz=p.rate_hz, send_start=p.send_start,
                                         backoff_max_s=p.backoff_max_s, on_state=self._on_state)
        self._seen = {k: 0 for k in _COUNTERS}  # before open(): stop() syncs them even when open() failed
        try:
            self._reader.open()
        except TactoflowError:
            self._stop_emulator(ctx)
            raise
        # host_s from the reader is on the time.monotonic() timebase; RawFrame wants wall time
        self._wall_minus_mono_ns = time.time_ns() - time.monotonic_ns()

    def _on_state(self, up: bool, message: str) -> None:
        if not up:
            message += "; the pipeline stays up and keeps retrying"
        elif self._reader.stats.connects > 1:
            message = message.replace("connected", "reconnected") + f" (reconnect {self._reader.stats.connects - 1})"
            log.warning("%s", message)  # the loss was a warning (serial_reader); so is the recovery
        self._ctx.log(message)

    def _sync_counters(self, ctx) -> None:
        now = self._reader.counters()
        for k in _COUNTERS:
            v = int(now.get(k, 0))
            if v != self._seen[k]:
                ctx.count(k, v - self._seen[k])
                self._seen[k] = v

    def run(self, ctx) -> None:
        p = self.params
        n = 0
        last_sync = 0.0
        while not ctx.stopping.is_set() and (p.frames == 0 or n < p.frames):
            # with a frame limit, the reader decodes (and counts gaps and CRC failures) no frame past it
            for tf in self._reader.poll(max_data=p.frames - n if p.frames else None):
                f = tf.frame
                if f.type == PacketType.DATA:
                    ctx.emit("raw", RawFrame(patch_id=f.patch_id, seq=f.sequence, device_time_us=f.timestamp_us,
                                             host_time_ns=int(round(tf.host_s * 1e9)) + self._wall_minus_mono_ns,
                                             adc=f.values().copy(), flags=f.flags))
                    n += 1
                    if p.frames and n >= p.frames:
                        break
                elif f.type == PacketType.STATUS:
                    st = f.status()
                    name = StatusCode(st.code).name.lower() if st.code in StatusCode._value2member_map_ else str(st.code)
                    ctx.count(f"status_{name}")
                    if st.code == StatusCode.DEAD_CHANNEL:
                        cells = [(int(r), int(c)) for r, c in zip(*st.mask.nonzero())]
                        ctx.log(f"patch {f.patch_id}: {st.count} dead channel(s) {cells}; mask them with the dead_channel stage")
                elif f.type == PacketType.ACK and f.ack().result != 0:
                    ack = f.ack()
                    ctx.count("commands_refused")
                    ctx.log(f"patch {f.patch_id}: device refused command {ack.command:#x} (result {ack.result})")
            now = time.monotonic()
            if now - last_sync > 0.05:
                self._sync_counters(ctx)
                last_sync = now
        self._sync_counters(ctx)

    def _stop_emulator(self, ctx) -> None:
        if self._emu is not None:
            summary = self._emu.stop()
            if summary:
                ctx.log(f"emulator: {summary}")
            self._emu = None

    def stop(self, ctx) -> None:
        reader = getattr(self, "_reader", None)
        if reader is not None:
            reader.close()
            self._sync_counters(ctx)
        self._stop_emulator(ctx)


@tactoflow.hookimpl
def tactoflow_register_stages(registry) -> None:
    registry.add(SensorESP32)
