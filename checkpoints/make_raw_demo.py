"""Write checkpoints/fabric_bend015_raw.mcap: the raw frames the ablation pipelines replay.

    python checkpoints/make_raw_demo.py data/fabric-val/fabric_bend_orient015.mcap checkpoints/fabric_bend015_raw.mcap

It copies a `tactoflow sim fabric-val` dataset's `calib/rest` frames and then its `raw`
frames, in time order, onto one `raw` topic (what a live patch streams: at rest first, which
the calibrate stage takes its baseline from), with nothing of the ground truth.
"""

import sys

from tactoflow.messages import RawFrame
from tactoflow.recording import Recorder, read_messages


def main(src: str, dst: str) -> None:
    msgs = list(read_messages(src, topics=["calib/rest", "raw"]))
    rest = sum(m.topic == "calib/rest" for m in msgs)
    if not rest or rest == len(msgs):
        raise SystemExit(f"{src}: needs calib/rest and raw frames; give a dataset written by `tactoflow sim`")
    msgs.sort(key=lambda m: m.log_time_ns)
    rec = Recorder(dst, metadata={"source": f"{src}: calib/rest then raw on one topic", "rest_frames": str(rest)})
    rec.add_topic("raw", RawFrame)
    for m in msgs:
        rec.write("raw", m.data, m.log_time_ns, m.publish_time_ns)
    rec.close()
    print(f"wrote {dst}: {len(msgs)} raw frames ({rest} at rest first)")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2])
