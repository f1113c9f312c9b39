# Four tactile patches, each read by its own node (its own host, or its own process on
# one host), streaming into one reconstruction node (`recon`, the hub) that calibrates,
# tiles them into a 20 x 20 map and records, and a shape node (`shape`) that reconstructs
# the deformed object: one cage per patch on the PneuNet actuator (several cages, one
# object), a GAT deformer and an IDW propagator per cage, the four propagated states
# merged per Gaussian (merge_gaussians) and rendered (render_splat).
# Run from the repository root (model, object and cage paths are relative to it).
# Start the reconstruction node (the Zenoh hub) first, then one process per patch:
#   tactoflow run pipelines/multipatch.yaml --node recon        # records multipatch-000.mcap, ...
#   tactoflow run pipelines/multipatch.yaml --node shape        # deformers, propagators, merge, renderer
#   tactoflow run pipelines/multipatch.yaml --node patch0      # ... patch1, patch2, patch3
#   tactoflow top                                               # health of every stage, live
# A node subscribes once its stages have started (the shape node loads four models: a few
# seconds): start the patches when `tactoflow top` lists recon and shape running.
# Everything stays on loopback; across hosts, name endpoints and secure them
# (docs/distributed.md). A patch that dies or freezes is flagged stale on the recon node
# within a Zenoh lease (lease_ms) and its region is marked stale in the tiled frames
# (TactileFrame.stale) and in the merged Gaussians (frame_id 'object?stale=<region>', on the shape node),
# which keep that region's last deformation while the others go on; when it comes back
# it rejoins, no restart needed. Timestamps travel in the hub's clock (each patch node
# estimates its offset, NTP-style).
# Swap `plugin: sim_patch` for `sensor_esp32` (params: port, patch_id) on real hardware,
# `deformer_gat` for `static` (params: {cage: ...}) for the zero baseline.
# The object and cages in pipelines/multipatch/ were made with (docs/distributed.md):
#   tactoflow init-object ../shared/assets/robots/pneunet_bending.stl --out pipelines/multipatch/pneunet.ply \
#       --count 5000 --sh-degree 0 --seed 0
#   tactoflow cage ../shared/assets/robots/pneunet_bending.stl --point X,15,-10 --tangent 1,0,0 --footprint 30,30 \
#       --margin 1.2 --depth 5 --outward 5 --resolution 15 --out pipelines/multipatch/cageI.json   # X = -100 -72 -44 -16
name: multipatch
zenoh:
  hub: recon
  listen: tcp/127.0.0.1:7447
  lease_ms: 1000           # dead or frozen patch noticed within about a second
stages:
  - {id: patch0, node: patch0, plugin: sim_patch, params: {patch_id: 0, rate_hz: 500, seed: 0, pattern: press}, outputs: {raw: raw0}, restart: on-failure}
  - {id: patch1, node: patch1, plugin: sim_patch, params: {patch_id: 1, rate_hz: 500, seed: 1, pattern: press}, outputs: {raw: raw1}, restart: on-failure}
  - {id: patch2, node: patch2, plugin: sim_patch, params: {patch_id: 2, rate_hz: 500, seed: 2, pattern: press}, outputs: {raw: raw2}, restart: on-failure}
  - {id: patch3, node: patch3, plugin: sim_patch, params: {patch_id: 3, rate_hz: 500, seed: 3, pattern: press}, outputs: {raw: raw3}, restart: on-failure}

  # reconstruction node: per-patch calibration, tiling, smoothing (the tiled map is recorded)
  - {id: cal0, node: recon, plugin: calibrate, params: {baseline_frames: 50}, inputs: {raw: {topic: raw0, queue: 1024, stale_after: 0.5}}, outputs: {out: cal0}}
  - {id: cal1, node: recon, plugin: calibrate, params: {baseline_frames: 50}, inputs: {raw: {topic: raw1, queue: 1024, stale_after: 0.5}}, outputs: {out: cal1}}
  - {id: cal2, node: recon, plugin: calibrate, params: {baseline_frames: 50}, inputs: {raw: {topic: raw2, queue: 1024, stale_after: 0.5}}, outputs: {out: cal2}}
  - {id: cal3, node: recon, plugin: calibrate, params: {baseline_frames: 50}, inputs: {raw: {topic: raw3, queue: 1024, stale_after: 0.5}}, outputs: {out: cal3}}

  - id: tile
    node: recon
    plugin: tile
    params:
      layout:
        - {patch: 0, row: 0, col: 0}
        - {patch: 1, row: 0, col: 10}
        - {patch: 2, row: 10, col: 0}
        - {patch: 3, row: 10, col: 10}
      tolerance_ms: 1.9      # just under the 2 ms frame period: unsynchronised patches still pair up
      max_wait_ms: 20.0      # a silent patch holds its last frame, marked stale, after 20 ms
    inputs:
      cal0: {topic: cal0, queue: 1024, policy: block}
      cal1: {topic: cal1, queue: 1024, policy: block}
      cal2: {topic: cal2, queue: 1024, policy: block}
      cal3: {topic: cal3, queue: 1024, policy: block}
    outputs: {out: tiled}

  - id: lowpass
    node: recon
    plugin: iir_lowpass
    params: {cutoff_hz: 10, sample_rate_hz: 500}
    inputs: {in: {topic: tiled, queue: 1024, policy: block}}
    outputs: {out: smooth}

  # shape node (its own process/host): one cage per patch region on one object. Each region's
  # deformer takes its patch's calibrated frames (from the recon node) at most 5 times a second
  # (max_hz: the rest are skipped, counted 'throttled'), its propagator moves the object's
  # Gaussians as that cage says; merged, rendered, and sent back to the recorder
  - {id: deform0, node: shape, plugin: deformer_gat, params: {checkpoint: checkpoints/gat_small, cage: pipelines/multipatch/cage0.json, threads: 1, cage_id: cage0}, inputs: {tactile: {topic: cal0, queue: 1, max_hz: 5}}, outputs: {cage: cage0}}
  - {id: prop0, node: shape, plugin: idw, params: {object: pipelines/multipatch/pneunet.ply, cage: pipelines/multipatch/cage0.json}, inputs: {cage: {topic: cage0, queue: 2}}, outputs: {gaussians: gauss0}}
  - {id: deform1, node: shape, plugin: deformer_gat, params: {checkpoint: checkpoints/gat_small, cage: pipelines/multipatch/cage1.json, threads: 1, cage_id: cage1}, inputs: {tactile: {topic: cal1, queue: 1, max_hz: 5}}, outputs: {cage: cage1}}
  - {id: prop1, node: shape, plugin: idw, params: {object: pipelines/multipatch/pneunet.ply, cage: pipelines/multipatch/cage1.json}, inputs: {cage: {topic: cage1, queue: 2}}, outputs: {gaussians: gauss1}}
  - {id: deform2, node: shape, plugin: deformer_gat, params: {checkpoint: checkpoints/gat_small, cage: pipelines/multipatch/cage2.json, threads: 1, cage_id: cage2}, inputs: {tactile: {topic: cal2, queue: 1, max_hz: 5}}, outputs: {cage: cage2}}
  - {id: prop2, node: shape, plugin: idw, params: {object: pipelines/multipatch/pneunet.ply, cage: pipelines/multipatch/cage2.json}, inputs: {cage: {topic: cage2, queue: 2}}, outputs: {gaussians: gauss2}}
  - {id: deform3, node: shape, plugin: deformer_gat, params: {checkpoint: checkpoints/gat_small, cage: pipelines/multipatch/cage3.json, threads: 1, cage_id: cage3}, inputs: {tactile: {topic: cal3, queue: 1, max_hz: 5}}, outputs: {cage: cage3}}
  - {id: prop3, node: shape, plugin: idw, params: {object: pipelines/multipatch/pneunet.ply, cage: pipelines/multipatch/cage3.json}, inputs: {cage: {topic: cage3, queue: 2}}, outputs: {gaussians: gauss3}}

  - id: merge
    node: shape
    plugin: merge_gaussians
    params:
      object: pipelines/multipatch/pneunet.ply
      regions:
        - {input: gauss0, cage: pipelines/multipatch/cage0.json}
        - {input: gauss1, cage: pipelines/multipatch/cage1.json}
        - {input: gauss2, cage: pipelines/multipatch/cage2.json}
        - {input: gauss3, cage: pipelines/multipatch/cage3.json}
      falloff_mm: 10       # a cage's displacement fades to 0 within 10 mm outside its box
    inputs:                # a region silent for 1 s (its patch died or froze) holds its last value, marked stale
      gauss0: {topic: gauss0, queue: 4, stale_after: 1.0}
      gauss1: {topic: gauss1, queue: 4, stale_after: 1.0}
      gauss2: {topic: gauss2, queue: 4, stale_after: 1.0}
      gauss3: {topic: gauss3, queue: 4, stale_after: 1.0}
    outputs: {gaussians: gaussians}

  - id: render
    node: shape
    plugin: render_splat
    params: {width: 320, height: 200, azimuth: -60, elevation: 25, distance: 220, target: [-57.5, 15, 0],
             background: [0.93, 0.94, 0.96], max_fps: 2, threads: 1}
    inputs: {gaussians: {topic: gaussians, queue: 1}}
    outputs: {image: image, camera: camera}

  - id: rec
    node: recon
    plugin: record
    params: {path: multipatch.mcap, max_bytes: 268435456}   # multipatch-000.mcap, -001, ... 256 MB each
    watchdog: 5
    inputs:
      raw0: {topic: raw0, queue: 4096, policy: block}
      raw1: {topic: raw1, queue: 4096, policy: block}
      raw2: {topic: raw2, queue: 4096, policy: block}
      raw3: {topic: raw3, queue: 4096, policy: block}
      smooth: {topic: smooth, queue: 4096, policy: block}
      gaussians: {topic: gaussians, queue: 16, policy: block, max_hz: 2}
      image: {topic: image, queue: 16, policy: block, max_hz: 1}
