# The full training config (issue 6): the paper's schedule on the fabric rig, sized to
# finish in <= 30 min on the 2-core CPU (docs/training.md, "Time budget"). The shipped small
# checkpoints' recipe (model.axis_input, the sheet rig and the closed-form rig) since 2026-12-22.
#   tactoflow sim fabric-train --out data/fabric-train/
#   tactoflow sim fabric-train --mechanics closed_form --out data/fabric-train-cf/
#   tactoflow sim fabric-val --out data/fabric-val/
#   tactoflow train configs/train_fabric.yaml --out runs/fabric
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
  kind: gat
  time_mode: "off"                   # live pipelines know no sequence length
  hidden: 256                        # paper: 256 (4 heads x 64); docs/training.md, "Time budget"
  heads: 4
  feat_dim: 128
  graph_dim: 64
  head_dim: 64
  readout: basis                     # node fields x frame coefficients (docs/training.md, "Readout")
  basis: 32
  axis_input: true                   # the body axis as a second input (docs/training.md, "The body axis as an input")
train:
  epochs: 60
  batch_size: 32
  window: 1                          # independent frames (docs/training.md, "Windows")
  lr: 1.0e-3                         # Adam, cosine decay over the epochs
  smooth_lambda: 0.0                 # needs window >= 2
  noise_std: 0.05                    # x each taxel's std over the training frames
  patience: 20
  seed: 0
  frames_per_epoch: 3072             # a fresh random 3 072 of the 13 032 training frames each epoch
  val_frames: 128                    # a fixed seeded 128 of the 1 086 validation frames
  gat_path: fast                     # GAT: the PyG layers' tested twins, cheaper per step (docs/training.md)
  compile: false                     # the basis readout runs the graph once per batch: nothing to compile
  threads: 1
