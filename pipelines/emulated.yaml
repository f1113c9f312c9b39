# pipelines/live.yaml with the patch replaced by the firmware emulator on a pty, read
# through the same serial reader: runnable without hardware. The only difference from
# live.yaml is the `emulate: true` line (port is then ignored).
#   make -C firmware emulator        # optional: the stage runs make itself
#   tactoflow run pipelines/emulated.yaml --duration 5
name: sensor
stages:
  - id: patch
    plugin: sensor_esp32
    params:
      port: /dev/ttyUSB0
      baud: 2000000
      patch_id: 0
      rate_hz: 200
      emulate: true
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
