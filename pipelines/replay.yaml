# Replays a recording through the sensor chain as fast as possible and records the result:
# what CI runs on checked-in data. Paths are relative to the working directory.
#   tactoflow run pipelines/replay.yaml --set replay.path=my.mcap --set rec.path=out.mcap
name: replay
stages:
  - id: replay
    plugin: mcap_replay
    params: {path: tests/data/golden_raw.mcap, rate: 0, topics: [raw]}
    outputs: {raw: raw}

  - id: calib
    plugin: calibrate
    params: {baseline_frames: 20}
    inputs: {raw: {topic: raw, queue: 64, policy: block}}
    outputs: {out: calibrated}

  - id: lowpass
    plugin: iir_lowpass
    params: {cutoff_hz: 10, sample_rate_hz: 200}
    inputs: {in: {topic: calibrated, queue: 64, policy: block}}
    outputs: {out: lowpassed}

  - id: median
    plugin: median
    inputs: {in: {topic: lowpassed, queue: 64, policy: block}}
    outputs: {out: tactile}

  - id: rec
    plugin: record
    params: {path: replayed.mcap}
    inputs: {tactile: {topic: tactile, queue: 64, policy: block}}
