# The small shipped checkpoint (checkpoints/direct_small.*): a short run of train_fabric.yaml, with model.axis_input.
# Regenerate with the commands below (measured 2026-12-22 on the 2-core CPU: sim 3.3 + 0.5 + 0.6 min, data 1.1 min + training 5.6 min; model.axis_input and the closed-form rig since 2026-12-22).
#   tactoflow sim fabric-train --out data/fabric-train/
#   tactoflow sim fabric-train --mechanics closed_form --out data/fabric-train-cf/
#   tactoflow sim fabric-val --out data/fabric-val/
#   tactoflow train configs/train_small_direct.yaml --out runs/direct_small
#   cp runs/direct_small/best.safetensors checkpoints/direct_small.safetensors; cp runs/direct_small/best.json checkpoints/direct_small.json
datasets:
  train: [data/fabric-train/, data/fabric-train-cf/]   # 72 sequences: 18 orientations (0, 10, ..., 170 deg) x bend, twist,
                                                     # sheet mechanics and closed form (docs/training.md, "The rig's twist sags")
  val: [data/fabric-val/]            # held-out orientations 15, 75, 135 deg
preprocess:                          # the pipeline's own stages, in the pipeline's order
  - plugin: calibrate                # baseline R0 from each file's calib/rest frames
    params: {r_ref_ohm: 10000}
  - plugin: iir_lowpass
    params: {cutoff_hz: 10, sample_rate_hz: 200}
  - plugin: median
    params: {size: 3}
cage:                                # built on each dataset's patch pose
  footprint_mm: [30, 30]
  margin: 1.2
  depth_mm: 5
  outward_mm: 5
  resolution: 15                     # 15^3 = 3375 nodes (paper)
labels:                              # docs/training.md, "Labels"
  {method: idw, k: 8, eps: 1.0e-6, region: cage, regularization: laplacian, lam: 1.0e-1, frame: patch, extension: shell}
model:
  kind: direct
  time_mode: "off"                   # live pipelines know no sequence length
  hidden: 64
  depth: 3
  pos_bands: 4
  axis_input: true                   # the body axis as a second input (docs/training.md, "The body axis as an input")
  feat_dim: 128
train:
  epochs: 25
  batch_size: 16
  window: 1                          # independent frames (docs/training.md, "Windows")
  lr: 1.0e-3                         # Adam, cosine decay over the epochs
  smooth_lambda: 0.0                 # needs window >= 2
  noise_std: 0.05                    # x each taxel's std over the training frames
  patience: 15
  seed: 0
  frames_per_epoch: 384
  val_frames: 128
  threads: 2
