# configs/train_small.yaml with a second rig: the fabric rig plus the beam rig of plain silicone beams
# (docs/training.md, "A beam rig"). Differs from train_small.yaml only in datasets.train and train.frames_per_epoch.
#   tactoflow sim fabric-train --out data/fabric-train/
#   tactoflow sim fabric-train --mechanics closed_form --out data/fabric-train-cf/
#   tactoflow sim beam-train --points 5000 --out data/beam-train/
#   tactoflow sim fabric-val --out data/fabric-val/
#   tactoflow train configs/train_beams.yaml --out runs/gat_beams
datasets:
  train: [data/fabric-train/, data/fabric-train-cf/, data/beam-train/]   # 72 fabric sequences (train_small.yaml's) + 120 beam
                                                                       # sequences (5 beams x bend, twist both ways x 6 patch angles)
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
  hidden: 64                         # paper: 256; 64 fits the 30 min budget and the 5 ms inference target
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
  frames_per_epoch: 6144             # twice train_small.yaml's: 2.7x the sequences
  val_frames: 128
  gat_path: fast                     # GAT: the PyG layers' tested twins, cheaper per step (docs/training.md)
  threads: 2
