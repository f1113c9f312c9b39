# The no-hardware demo: a simulated patch through calibration and the paper's filters,
# into an MCAP recording and a Rerun view. Swap `plugin: sim_patch` for `sensor_esp32`
# to run the real patch (see pipelines/live.yaml).
name: demo
stages:
  - id: patch
    plugin: sim_patch
    # the physical model: the fabric rig bending at 30 deg through the Velostat patch model
    # (R_ref 10 kOhm, as the firmware board and calibrate's default); model: simple is the old field
    params: {rate_hz: 200, model: physical, scene: fabric, motion: bend, orientation_deg: 30, period_s: 4, r_ref_ohm: 10000}
    outputs: {raw: raw}

  - id: calib
    plugin: calibrate
    inputs: {raw: raw}
    outputs: {out: calibrated}

  - id: lowpass
    plugin: iir_lowpass
    params: {cutoff_hz: 10, sample_rate_hz: 200}
    inputs: {in: calibrated}
    outputs: {out: lowpassed}

  - id: median
    plugin: median
    inputs: {in: lowpassed}
    outputs: {out: tactile}

  - id: rec
    plugin: record
    params: {path: demo.mcap}
    inputs: [raw, tactile]

  - id: viewer
    plugin: rerun
    params: {mode: rrd, path: demo.rrd}
    inputs: [tactile]
