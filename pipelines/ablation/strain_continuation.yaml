# Strain-readout ablation: propagator_continuation.yaml with the beyond-cage rates read straight
# from the patch (docs/training.md, "A strain readout"): the deformer's strain_readout
# (`tactoflow fit-strain` on the beam rig) stamps the bending and twist rates on each cage message
# and the continuation propagator carries them (strain: message) instead of reading them from the
# cage's end slabs, along the whole body from the cage's middle slab (carry: body), without the
# cage's shear (shear: none: its sideways shear dropped where the rates take over); carry and shear
# chosen on the validation robots, `tactoflow sim robot-val`: docs/training.md, "Validation robots"
# and "Dropping the cage's shear". Differs from propagator_continuation.yaml in those four params.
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
    plugin: deformer_gat
    params: {checkpoint: checkpoints/gat_small, threads: 1, body_axis_deg: 15, strain_readout: checkpoints/strain_beams12qr}
    inputs: {tactile: {topic: tactile, queue: 64, policy: block}}
    outputs: {cage: cage_raw}

  - id: smooth
    plugin: ema
    params: {alpha: 0.5}
    inputs: {in: {topic: cage_raw, queue: 64, policy: block}}
    outputs: {out: cage}

  - id: propagate
    plugin: continuation
    params: {object: checkpoints/fabric_object.ply, cage: checkpoints/fabric_cage.json, span: 7, strain: message, carry: body, shear: none}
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
