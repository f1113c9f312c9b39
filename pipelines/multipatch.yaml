# Four tactile patches, each read by its own node (its own host, or its own process on
# one host), streaming into one reconstruction node that tiles them into a 20 x 20 map.
# Start the reconstruction node (the Zenoh hub) first, then one process per patch:
#   tactoflow run pipelines/multipatch.yaml --node recon        # records multipatch.mcap
#   tactoflow run pipelines/multipatch.yaml --node patch0      # ... patch1, patch2, patch3
#   tactoflow top                                               # health of every stage, live
# Everything stays on loopback; across hosts, name endpoints and secure them
# (docs/distributed.md). A patch that dies or freezes is flagged stale on the recon node
# within a Zenoh lease (lease_ms) and its region is marked stale in the tiled frames
# (TactileFrame.stale); when it comes back it rejoins, no restart needed. Timestamps
# travel in the hub's clock (each patch node estimates its offset, NTP-style).
# Swap `plugin: sim_patch` for `sensor_esp32` (params: port, patch_id) on real hardware.
# The deformer, propagator and renderer stages join the recon node after `smooth` as
# they land (their issues); until then the tiled map is recorded.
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

  # reconstruction node: per-patch calibration, tiling, smoothing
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

  - id: rec
    node: recon
    plugin: record
    params: {path: multipatch.mcap}
    watchdog: 5
    inputs:
      raw0: {topic: raw0, queue: 4096, policy: block}
      raw1: {topic: raw1, queue: 4096, policy: block}
      raw2: {topic: raw2, queue: 4096, policy: block}
      raw3: {topic: raw3, queue: 4096, policy: block}
      smooth: {topic: smooth, queue: 4096, policy: block}
