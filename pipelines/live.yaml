# The real patch: an ESP32 on /dev/ttyUSB0 (2 Mbaud) through calibration and the paper's
# filters, into an MCAP recording and a Rerun view. pipelines/emulated.yaml is this file
# with `emulate: true`: the firmware emulator on a pty instead of the USB port.
#   tactoflow run pipelines/live.yaml --set patch.port=/dev/ttyACM0
#   tactoflow calibrate pipelines/live.yaml -o calib.json     # resting R0, then:
#   tactoflow run pipelines/live.yaml --set calib.calibration_file=calib.json
name: sensor
stages:
  - id: patch
    plugin: sensor_esp32
    params:
      port: /dev/ttyUSB0
      baud: 2000000
      patch_id: 0
      rate_hz: 200
    outputs: {raw: raw}

  - id: calib
    plugin: calibrate
    params: {r_ref_ohm: 10000, baseline_frames: 50}
    inputs: {raw: {topic: raw, queue: 64}}
    outputs: {out: calibrated}

  - id: lowpass
    plugin: iir_lowpass
    params: {cutoff_hz: 10, sample_rate_hz: 200, measure_rate: true}
    inputs: {in: {topic: calibrated, queue: 64}}
    outputs: {out: lowpassed}

  - id: median
    plugin: median
    inputs: {in: {topic: lowpassed, queue: 64}}
    outputs: {out: tactile}

  - id: rec
    plugin: record
    params: {path: sensor.mcap}
    inputs: {raw: {topic: raw, queue: 1024, policy: block}, tactile: {topic: tactile, queue: 1024, policy: block}}

  - id: viewer
    plugin: rerun
    params: {mode: rrd, path: sensor.rrd}
    inputs: [tactile]
