"""tactoflow plugin for the ESP32 tactile patch.

``protocol`` (wire format), ``serial_reader`` (pyserial, reconnects), ``clock`` (device
clock -> host time), ``emulator`` (the firmware emulator on a pty) and ``plugin`` (the
``sensor_esp32`` source stage, registered through the ``tactoflow`` entry point).
"""

__version__ = "0.1.0"
