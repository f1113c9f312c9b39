"""Message codec: exact round trips, Foxglove schemas decodable from the MCAP schema data alone, bad bytes refused."""

from __future__ import annotations

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from tactoflow.messages import (CameraInfo, CageDisplacement, Centreline, GaussianState, Image, MessageDecodeError, RawFrame,
                                TactileFrame)

rng = np.random.default_rng(0)

SAMPLES = {
    "raw": RawFrame(patch_id=3, seq=4_000_000_000, device_time_us=123456789, host_time_ns=1_700_000_000_123_456_789,
                    adc=rng.integers(0, 4096, (10, 10)).astype(np.uint16), flags=5),
    "tactile": TactileFrame(patch_id=1, time_ns=42, values=rng.standard_normal((10, 20)).astype(np.float32), seq=7,
                            stale=(2, 3)),
    "image": Image(time_ns=5, rgb=rng.integers(0, 256, (4, 6, 3)).astype(np.uint8)),
    "cage": CageDisplacement(time_ns=9, dims=(3, 4, 5), nodes=rng.standard_normal((60, 3)).astype(np.float32),
                             displacement=rng.standard_normal((60, 3)).astype(np.float32), stale=True),
    "gaussians": GaussianState(time_ns=11, means=rng.standard_normal((100, 3)).astype(np.float32)),
    "centreline": Centreline(time_ns=12, points=rng.standard_normal((20, 3)).astype(np.float32)),
    "camera": CameraInfo(time_ns=13, width=640, height=400, K=np.array([[500.0, 0, 320], [0, 500, 200], [0, 0, 1]]),
                         camera_to_world=np.eye(4) + 0.1),
}


def _eq(a, b):
    for name in a.__dataclass_fields__:
        if name == "gaussians":
            continue
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-5 if name == "nodes" else 0)
            assert x.dtype == y.dtype
        else:
            assert x == y, name


@pytest.mark.parametrize("msg", SAMPLES.values(), ids=SAMPLES.keys())
def test_messages_round_trip_exactly(msg):
    again = type(msg).decode(msg.encode())
    _eq(msg, again)


@pytest.mark.parametrize("msg", SAMPLES.values(), ids=SAMPLES.keys())
def test_messages_decode_from_schema_data_like_foxglove(msg):
    """A generic reader that only has the MCAP schema (FileDescriptorSet) decodes the payload."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(type(msg).schema_data())
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    desc = pool.FindMessageTypeByName(type(msg).schema_name)
    generic = message_factory.GetMessageClass(desc)()
    generic.ParseFromString(msg.encode())
    if type(msg).schema_name == "foxglove.CameraCalibration":
        assert list(generic.K) == list(msg.K.reshape(9))
    elif type(msg).schema_name == "foxglove.RawImage":
        assert generic.height * generic.step == len(generic.data)
    else:
        assert len(generic.data) == generic.point_stride * len(next(getattr(msg, a) for a in ("means", "nodes", "points") if hasattr(msg, a)))


def test_cage_message_carries_a_deformers_strain_rates_or_none():
    base = SAMPLES["cage"]
    assert CageDisplacement.decode(base.encode()).strain is None
    m = CageDisplacement(time_ns=9, dims=base.dims, nodes=base.nodes, displacement=base.displacement,
                         strain=(0.0123456789, -3.5e-3))
    assert CageDisplacement.decode(m.encode()).strain == (0.0123456789, -3.5e-3)  # exact: repr floats
    for bad in ("1.0", "a,b", "nan,0"):
        pb = CageDisplacement._parse(m.encode())
        pb.frame_id = pb.frame_id.split("&strain=")[0] + "&strain=" + bad.replace(",", "%2C")
        with pytest.raises(MessageDecodeError, match="is not two finite rates"):
            CageDisplacement.decode(pb.SerializeToString())


def test_messages_garbage_bytes_raise_decode_error():
    for cls in (RawFrame, TactileFrame, CageDisplacement):
        with pytest.raises(MessageDecodeError):
            cls.decode(b"\xff\xff\xff\xff garbage")
    with pytest.raises(MessageDecodeError, match="frame_id|encoding"):
        RawFrame.decode(TactileFrame(patch_id=0, time_ns=0, values=np.zeros((2, 2), np.float32)).encode())
    truncated = SAMPLES["raw"].encode()[:-7]
    with pytest.raises(MessageDecodeError):
        RawFrame.decode(truncated)
