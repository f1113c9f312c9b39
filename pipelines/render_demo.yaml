# A deforming soft robot rendered with the Gaussian splat rasterizer, no network needed:
# the PneuNet actuator is sampled into Gaussians and bent in closed form over time
# (splat_sequence), rendered (render_splat), recorded to MCAP (images + cameras, for SSIM),
# logged to Rerun (3D splats + the image) and shown in a loopback web panel with sliders.
#   tactoflow run pipelines/render_demo.yaml             # then open http://127.0.0.1:8765/
#   tactoflow param set render.azimuth 120               # the same controls from the CLI
# Paths are relative to the working directory (run it from the repository root).
name: render_demo
stages:
  - id: robot
    plugin: splat_sequence
    params: {object: ../shared/assets/robots/pneunet_bending.stl, count: 20000, interior_fraction: 0, rate_hz: 15, bend_deg: 100, period_s: 4}
    outputs: {gaussians: gaussians}

  - id: render
    plugin: render_splat
    params: {width: 640, height: 400, azimuth: -60, elevation: 25, distance: 190, target: [0, 0, 15],
             background: [0.93, 0.94, 0.96]}
    inputs: {gaussians: {topic: gaussians, queue: 2, policy: drop_oldest}}
    outputs: {image: image, camera: camera}

  - id: rec
    plugin: record
    params: {path: render_demo.mcap}
    inputs: [image, camera]

  - id: view
    plugin: rerun
    params: {mode: rrd, path: render_demo.rrd, max_hz: 5}
    inputs: [gaussians, image]

  - id: panel
    plugin: web_panel
    params: {port: 8765}
    inputs: {image: {topic: image, queue: 2, policy: drop_oldest}}
