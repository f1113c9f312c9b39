# The no-hardware demo, the full chain: a simulated patch on the fabric rig (physics + the
# Velostat sensor model), the paper's calibration and filters, the GAT cage deformer (a small
# checkpoint trained on the simulated rig, checkpoints/gat_small), EMA smoothing, IDW
# propagation to the Gaussians, the splat renderer, into an MCAP recording and a Rerun view.
# Swap `plugin: sim_patch` for `sensor_esp32` to run the real patch (see pipelines/live.yaml).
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

  # body_axis_deg: the body's axis in the patch frame, here the rig's clamp orientation above
  # (on a robot: 0 with the patch's rows along the body; docs/training.md, "The body axis as an input")
  - id: deformer
    plugin: deformer_gat
    params: {checkpoint: checkpoints/gat_small, threads: 1, body_axis_deg: 30}
    inputs: {tactile: tactile}
    outputs: {cage: cage_raw}

  - id: smooth
    plugin: ema
    params: {alpha: 0.5}
    inputs: {in: cage_raw}
    outputs: {out: cage}

  - id: propagate
    plugin: idw
    params: {object: checkpoints/fabric_object.ply, cage: checkpoints/fabric_cage.json, k: 8}
    inputs: {cage: {topic: cage, queue: 2}}
    outputs: {gaussians: gaussians}

  - id: render
    plugin: render_splat
    params: {width: 480, height: 300, distance: 170, elevation: 35, max_fps: 10, threads: 1}
    inputs: {gaussians: {topic: gaussians, queue: 1}}
    outputs: {image: image, camera: camera}

  - id: rec
    plugin: record
    params: {path: demo.mcap}
    inputs: [raw, tactile, cage, image, camera]

  - id: viewer
    plugin: rerun
    params: {mode: rrd, path: demo.rrd, max_hz: 10}
    inputs: [tactile, cage, gaussians, image]
