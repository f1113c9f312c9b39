# Baseline: no deformation predicted (the static deformer), so every table has a floor.
# mlp.yaml and direct.yaml are this file with the lines between the "variant" markers swapped
# (tests/test_ablation_pipelines.py diffs them). Runs on a fresh clone from checked-in files:
#   tactoflow run pipelines/ablation/full.yaml --duration 10
# Input: a held-out fabric sequence (bend, 15 deg), raw frames with its rest segment first; the
# trained deformers' body_axis_deg is that clamp orientation (`tactoflow eval` sets each test sequence's own).
name: ablation
stages:
  - id: replay
    plugin: mcap_replay
    params: {path: checkpoints/fabric_bend015_raw.mcap, rate: 1, topics: [raw]}
    outputs: {raw: raw}

  - id: calib
    plugin: calibrate
    params: {r_ref_ohm: 10000, baseline_frames: 40}
    inputs: {raw: {topic: raw, queue: 64, policy: block}}
    outputs: {out: calibrated}

  - id: lowpass
    plugin: iir_lowpass
    params: {cutoff_hz: 10, sample_rate_hz: 200}
    inputs: {in: {topic: calibrated, queue: 64, policy: block}}
    outputs: {out: lowpassed}

  - id: median
    plugin: median
    params: {size: 3}
    inputs: {in: {topic: lowpassed, queue: 64, policy: block}}
    outputs: {out: tactile}

  # ---- variant: deformer -------------------------------------------------------------
  - id: deformer
    plugin: static
    params: {cage: checkpoints/fabric_cage.json}
    inputs: {tactile: {topic: tactile, queue: 64, policy: block}}
    outputs: {cage: cage}

  - id: propagate
    plugin: idw
    params: {object: checkpoints/fabric_object.ply, cage: checkpoints/fabric_cage.json, k: 8}
    inputs: {cage: {topic: cage, queue: 64, policy: block}}
    outputs: {gaussians: gaussians}
  # ---- end variant ---------------------------------------------------------------------

  - id: render
    plugin: render_splat
    params: {backend: auto, width: 320, height: 200, distance: 160, elevation: 35, max_fps: 20, threads: 1}
    inputs: {gaussians: gaussians}
    outputs: {image: image, camera: camera}

  - id: rec
    plugin: record
    params: {path: ablation.mcap}
    inputs: [tactile, gaussians, image]
