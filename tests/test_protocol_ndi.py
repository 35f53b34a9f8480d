"""The Aurora's serial protocol: CRC, TX replies, and the tracker layer against the simulated
Aurora of rig-sim (frames at its own 40 Hz, missing tool, quality figures)."""

import math
import time

import numpy as np
import pytest

pytest.importorskip("serial")

import tendon_jax as tj  # noqa: E402
from tendon_jax.device import AuroraTracker, MonotonicClock, NDISerialTracker  # noqa: E402
from tendon_jax.device import _ndi  # noqa: E402
from tendon_jax.device._fakes import pose_for_theta  # noqa: E402
from tendon_jax.device._rigsim import RigSim  # noqa: E402

PLANT = tj.Robot.paper(input_model="lumped")


def test_crc_is_crc16_arc_and_replies_round_trip():
    assert _ndi.crc16_arc(b"123456789") == 0xBB3D  # the CRC-16/ARC check value
    assert _ndi.check_reply(_ndi.with_crc("OKAY")) == "OKAY"
    with pytest.raises(ValueError, match="CRC mismatch"):
        _ndi.check_reply(b"OKAY0000\r")
    pose = pose_for_theta(PLANT.lengths, math.radians(7.0))
    text = _ndi.tx_reply([(10, pose, 0.1234, 77), (11, None, math.nan, 78)])
    (h, p, rms, frame), (h2, p2, _, frame2) = _ndi.parse_tx(text)
    assert (h, rms, frame, h2, p2, frame2) == (10, 0.1234, 77, 11, None, 78)
    np.testing.assert_allclose(p[:3, 3], pose[:3, 3], atol=0.005)  # 0.01 mm digits
    np.testing.assert_allclose(p[:3, :3], pose[:3, :3], atol=2e-4)  # 4-decimal quaternion


@pytest.fixture(scope="module")
def rig():
    r = RigSim(rt_priority=60)
    yield r
    r.close()


def test_tracker_frames_at_40_hz_missing_tool_and_quality(rig):
    t = NDISerialTracker(rig.tracker_path)
    t.start_tracking()
    try:
        frames = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.5:
            handles, _, fr, tracking, quality = t.get_frame()
            frames.append(fr[0])
            time.sleep(0.005)
        assert handles == [rig.tool_handle] and quality == [pytest.approx(0.12)]
        rate = (frames[-1] - frames[0]) / 0.5
        assert 30 <= rate <= 45  # the Aurora's own rate, not the caller's
        with rig.lock:
            rig.tracker_missing = -1
        _, _, _, tracking, _ = t.get_frame()
        assert np.all(np.isnan(tracking[0]))  # MISSING: a NaN pose, as scikit-surgerynditracker gives
        with rig.lock:
            rig.tracker_missing = 0
    finally:
        t.stop_tracking()
        t.close()
    # the tracker layer: a bad quality figure or a missing tool is an invalid reading
    tr = AuroraTracker(PLANT.lengths, port=rig.tracker_path, client="serial", clock=MonotonicClock(), max_quality=1.0)
    with tr:
        r = tr.read()
        assert r.valid and abs(r.theta - rig.theta) < 1e-3
        with rig.lock:
            rig.tracker_quality = 3.5
        time.sleep(0.03)
        r = tr.read()
        assert not r.valid and "quality 3.5" in r.extra["why"]
        with rig.lock:
            rig.tracker_quality = None
            rig.tracker_missing = -1
        time.sleep(0.03)
        r = tr.read()
        assert not r.valid and "sensor lost" in r.extra["why"]
        with rig.lock:
            rig.tracker_missing = 0
