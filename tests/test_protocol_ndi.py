"""The Aurora's serial protocol: CRC, commands and TX replies, the simulated Aurora's state
machine, and the tracker layer against the simulated Aurora of rig-sim (frames at its own
40 Hz, missing tool, out of volume, quality figures), through this library's client and
through scikit-surgerynditracker's NDITracker (ndicapi, the vendor SDK)."""

import json
import math
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

pytest.importorskip("serial")

import tendon_jax as tj  # noqa: E402
from tendon_jax.device import AuroraTracker, MonotonicClock, NDISerialTracker  # noqa: E402
from tendon_jax.device import _ndi  # noqa: E402
from tendon_jax.device._aurora import pose_for_theta  # noqa: E402
from tendon_jax.device._rigsim import RigSim  # noqa: E402

PLANT = tj.Robot.paper(input_model="lumped")


def test_crc_is_crc16_arc_and_replies_round_trip():
    assert _ndi.crc16_arc(b"123456789") == 0xBB3D  # the CRC-16/ARC check value
    # the strings ndicapi's probe has compiled in (ndiSerialProbe): INIT:E3A5, OKAYA896, RESETBE6F
    assert _ndi.command_bytes("INIT:") == b"INIT:E3A5\r" and _ndi.command_bytes("VER:0") == b"VER:065EE\r"
    assert _ndi.with_crc("OKAY") == b"OKAYA896\r" and _ndi.with_crc("RESET") == b"RESETBE6F\r"
    assert _ndi.command_bytes("INIT") == b"INIT\r"  # no colon: no CRC
    assert _ndi.check_reply(_ndi.with_crc("OKAY")) == "OKAY"
    with pytest.raises(ValueError, match="CRC mismatch"):
        _ndi.check_reply(b"OKAY0000\r")
    assert _ndi.parse_command("PINIT:0a" + f"{_ndi.crc16_arc(b'PINIT:0a'):04X}") == ("PINIT", "0a")
    assert _ndi.parse_command("PHSR 02") == ("PHSR", "02")
    for bad in ("INIT:", "INIT:0000", "PHSR:02ZZZZ"):
        with pytest.raises(ValueError) as e:
            _ndi.parse_command(bad)
        assert e.value.args[0] == _ndi.ERR_BAD_CRC
    pose = pose_for_theta(PLANT.lengths, math.radians(7.0))
    text = _ndi.tx_reply([(10, _ndi.ToolFrame(pose, 0.1234, 77)), (11, _ndi.ToolFrame(None, math.nan, 78)),
                          (12, None)])
    (h, p, rms, frame, st), (h2, p2, _, frame2, st2), (h3, p3, _, _, _) = _ndi.parse_tx(text)
    assert (h, rms, frame, st, h2, p2, frame2, st2, h3, p3) == (10, 0.1234, 77, 0x31, 11, None, 78, 0x31, 12, None)
    assert text.endswith("DISABLED\n0000")
    np.testing.assert_allclose(p[:3, 3], pose[:3, 3], atol=0.005)  # 0.01 mm digits
    np.testing.assert_allclose(p[:3, :3], pose[:3, :3], atol=2e-4)  # 4-decimal quaternion
    # out of volume: the transform only with reply option 0x0800, status bit 0x40 either way
    oov = [(10, _ndi.ToolFrame(pose, 0.5, 3, out_of_volume=True))]
    (_, p1, _, _, s1), = _ndi.parse_tx(_ndi.tx_reply(oov, 0x0001))
    (_, p8, _, _, s8), = _ndi.parse_tx(_ndi.tx_reply(oov, 0x0801))
    assert p1 is None and p8 is not None and s1 == s8 == 0x71


def _ask(aurora, cmd, baud=9600):
    reply = aurora.answer(_ndi.command_bytes(cmd)[:-1].decode(), baud)
    return None if reply is None else _ndi.check_reply(reply)


def test_simulated_aurora_follows_the_api_guide():
    frames = iter(range(100))
    a = _ndi.SimulatedAurora({10: lambda: _ndi.ToolFrame(np.eye(4), 0.2, next(frames))})
    assert _ask(a, "PHSR:02") == "ERROR10"  # before INIT
    assert _ask(a, "INIT:") == "OKAY"
    assert a.answer("INIT:0000", 9600) == _ndi.with_crc("ERROR04")  # a wrong command CRC
    assert _ask(a, "GETINFO:Features.Firmware.Version") == "ERROR01"  # not on Rev 008 firmware
    assert "Freeze Tag: AURORA Rev 008" in _ask(a, "VER:0")
    assert _ask(a, "COMM:50000") == "OKAY"  # answered at 9600, then the system runs at 115200
    assert a.baud == 115200
    # while it changes its rate, a command at either rate is garbage (a host waits 100 ms)
    assert _ask(a, "VER:0", 115200) is None and _ask(a, "VER:0") is None
    time.sleep(a.COMM_SWITCH_S)
    # a host back at 9600 stands for the break a real host sends then: the system resets
    assert "Freeze Tag" in _ask(a, "VER:0") and a.baud == 9600 and _ask(a, "PHSR:02") == "ERROR10"
    assert _ask(a, "INIT:") == "OKAY" and _ask(a, "COMM:50000") == "OKAY"
    time.sleep(a.COMM_SWITCH_S)
    assert _ask(a, "VER:0", 57600) is None and a.baud == 115200  # garbage at the wrong rate
    fast = dict(baud=115200)
    assert _ask(a, "PHSR:02", **fast) == "010A001"
    assert _ask(a, "PENA:0aD", **fast) == "ERROR0E"  # not initialised
    assert _ask(a, "PINIT:0b", **fast) == "ERROR08"  # no such handle
    assert _ask(a, "PINIT:0a", **fast) == "OKAY" and _ask(a, "PHSR:02", **fast) == "00"
    assert _ask(a, "PHSR:03", **fast) == "010A011"
    assert _ask(a, "PENA:0aX", **fast) == "ERROR09"
    assert _ask(a, "TX:0801", **fast) == "ERROR0C"  # not tracking
    assert _ask(a, "PENA:0aD", **fast) == "OKAY" and _ask(a, "PHSR:04", **fast) == "010A031"
    assert _ask(a, "TSTART:", **fast) == "OKAY"
    assert _ask(a, "PINIT:0a", **fast) == "ERROR0C"  # not while tracking
    assert _ask(a, "TX:0002", **fast) == "ERROR23"  # a reply option that is not simulated
    (h, pose, rms, frame, status), = _ndi.parse_tx(_ask(a, "TX:0801", **fast))
    assert (h, rms, frame, status) == (10, 0.2, 0, 0x31)
    assert _ask(a, "TSTOP:", **fast) == "OKAY" and _ask(a, "TSTOP:", **fast) == "ERROR0C"


@pytest.fixture(scope="module")
def rig():
    r = RigSim(rt_priority=60)
    yield r
    r.close()


def test_serial_client_waits_for_the_rate_change(rig, monkeypatch):
    # the host waits ndicapi's 100 ms after COMM's OKAY before it talks at 115200: without the wait,
    # its first command reaches the system while it changes its rate, and connecting fails
    monkeypatch.setattr(_ndi, "COMM_SETTLE_S", 0.0)
    with pytest.raises(OSError, match="PHSR:02"):
        NDISerialTracker(rig.tracker_path)
    monkeypatch.undo()
    t = NDISerialTracker(rig.tracker_path)
    t.close()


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
        _, _, _, tracking, quality = t.get_frame()
        assert np.all(np.isnan(tracking[0])) and math.isnan(quality[0])  # MISSING: NaN, as NDITracker gives
        with rig.lock:
            rig.tracker_missing = 0
            rig.tracker_out_of_volume = True
        _, _, _, tracking, _ = t.get_frame()
        assert np.all(np.isnan(tracking[0]))  # TX:0001 reports an out-of-volume tool MISSING
    finally:
        with rig.lock:
            rig.tracker_missing, rig.tracker_out_of_volume = 0, False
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


# ndicapi holds the GIL for a whole command (no Py_BEGIN_ALLOW_THREADS in ndicapimodule.cxx):
# in this process the simulated Aurora's thread could never answer it. The vendor SDK runs in
# a child process that takes one command per line and prints one JSON line per result.
_CHILD = textwrap.dedent("""
    import json, math, os, sys, time
    import numpy as np
    port = sys.argv[1]
    out = lambda **kw: print(json.dumps(kw), flush=True)
    for line in sys.stdin:
        cmd, *arg = line.split()
        if cmd == "nditracker":
            from sksurgerynditracker.nditracker import NDITracker
            t0 = time.monotonic()
            nt = NDITracker({"tracker type": "aurora", "serial port": port})
            nt.start_tracking()
            out(connect_s=time.monotonic() - t0, tools=nt.get_tool_descriptions()[0])
        elif cmd == "frames":
            t0 = time.monotonic()
            while time.monotonic() - t0 < float(arg[0]):
                h, _, fr, tracking, q = nt.get_frame()
                p = np.asarray(tracking[0])
                out(t=time.monotonic() - t0, h=h[0], frame=fr[0], finite=bool(np.all(np.isfinite(p))),
                    q=None if math.isnan(q[0]) else q[0])
                time.sleep(0.004)
            out(end=True)
        elif cmd == "close":
            nt.close()
            out(closed=True)
        elif cmd == "aurora":
            import tendon_jax as tj
            from tendon_jax.device import AuroraTracker
            tr = AuroraTracker(tj.Robot.paper().lengths, port=port)
            tr.connect(); tr.enable()
            out(client=type(tr._tracker).__module__)
        elif cmd == "aurora_probe":  # no port: the library's own probe finds it among the ports listed
            import termios, types
            import sksurgerynditracker.nditracker as nd
            import tendon_jax as tj
            from tendon_jax.device import AuroraTracker
            nd.list_ports.comports = lambda: [types.SimpleNamespace(device="/dev/null-no-aurora"),
                                              types.SimpleNamespace(device=port)]
            tr = AuroraTracker(tj.Robot.paper().lengths)
            tr.connect(); tr.enable()
            fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            vtime = termios.tcgetattr(fd)[6][termios.VTIME]
            os.close(fd)
            out(client=type(tr._tracker).__module__, port=tr.settings["serial port"], vtime=vtime)
        elif cmd == "read":
            time.sleep(0.03)  # a new frame
            t0 = time.monotonic()
            try:
                r = tr.read()
                out(valid=r.valid, theta=r.theta if r.valid else None, why=r.extra.get("why", ""),
                    dt=time.monotonic() - t0)
            except Exception as e:
                out(error=f"{type(e).__name__}: {e}", dt=time.monotonic() - t0)
        elif cmd == "quit":
            break
""")


class _Child:
    def __init__(self, port):
        self.p = subprocess.Popen([sys.executable, "-c", _CHILD, port], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  text=True)

    def send(self, cmd):
        self.p.stdin.write(cmd + "\n")
        self.p.stdin.flush()

    def line(self):
        s = self.p.stdout.readline()
        assert s, "the ndicapi child process died"
        return json.loads(s)

    def ask(self, cmd):
        self.send(cmd)
        return self.line()

    def close(self):
        try:
            self.send("quit")
            self.p.wait(timeout=10)
        except (BrokenPipeError, subprocess.TimeoutExpired):
            self.p.kill()


def test_sksurgerynditracker_tracks_the_simulated_aurora(rig):
    pytest.importorskip("sksurgerynditracker")
    rig.aurora.counts.clear()
    child = _Child(rig.tracker_path)
    try:
        hello = child.ask("nditracker")
        assert hello["tools"] == [rig.tool_handle] and hello["connect_s"] < 5
        # 1.2 s of frames: tracking, then the tool missing, then out of volume, then back
        child.send("frames 1.2")
        recs, t0 = [], None
        schedule = [(0.4, dict(tracker_missing=-1)), (0.65, dict(tracker_missing=0, tracker_out_of_volume=True)),
                    (0.9, dict(tracker_out_of_volume=False))]
        while True:
            r = child.line()
            if r.get("end"):
                break
            recs.append(r)
            if schedule and r["t"] >= schedule[0][0]:
                with rig.lock:
                    for k, v in schedule.pop(0)[1].items():
                        setattr(rig, k, v)
        assert child.ask("close") == {"closed": True}
    finally:
        with rig.lock:
            rig.tracker_missing, rig.tracker_out_of_volume = 0, False
        child.close()
    first = [r for r in recs if r["t"] < 0.38]
    missing = [r for r in recs if 0.45 < r["t"] < 0.63]
    oov = [r for r in recs if 0.7 < r["t"] < 0.88]
    last = [r for r in recs if r["t"] > 0.95]
    assert first and missing and oov and last and all(r["h"] == rig.tool_handle for r in recs)
    # frames at the Aurora's own 40 Hz (the frame number is the tracker's clock), host polls ~150 Hz
    rate = (recs[-1]["frame"] - recs[0]["frame"]) / (recs[-1]["t"] - recs[0]["t"])
    print(f"\nNDITracker on rig-sim: connect {hello['connect_s']:.2f} s, {len(recs)} get_frame in "
          f"{recs[-1]['t']:.2f} s, frame rate {rate:.1f} Hz")
    assert 36 <= rate <= 44
    assert len(recs) > 2 * (recs[-1]["frame"] - recs[0]["frame"])
    for r in first + last:
        assert r["finite"] and r["q"] == pytest.approx(0.12)
    for r in missing:  # MISSING: a NaN pose and a NaN quality
        assert not r["finite"] and r["q"] is None
    for r in oov:  # NDITracker asks TX:0801: an out-of-volume transform is still reported
        assert r["finite"]
    # what NDITracker sent, as the simulated Aurora received it (every command with its CRC)
    counts = dict(rig.aurora.counts)
    for name in ("INIT", "COMM", "PHSR", "PINIT", "PENA", "VER", "TSTART", "TSTOP", "GETINFO"):
        assert counts.get(name, 0) >= 1, (name, counts)
    assert counts["TX:0801"] == len(recs) and counts.get("errors", 0) == 1  # only GETINFO, in the probe


def test_aurora_tracker_uses_sksurgerynditracker_and_bounds_a_silent_tracker(rig):
    pytest.importorskip("sksurgerynditracker")
    child = _Child(rig.tracker_path)
    try:
        assert child.ask("aurora") == {"client": "sksurgerynditracker.nditracker"}  # client="auto"
        r = child.ask("read")
        with rig.lock:
            theta = rig.theta
        assert r["valid"] and abs(r["theta"] - theta) < 1e-3
        with rig.lock:
            rig.tracker_missing = -1
        r = child.ask("read")
        assert not r["valid"] and "sensor lost" in r["why"]
        with rig.lock:  # NDITracker's TX:0801 still reports the pose: the port status says why not
            rig.tracker_missing = 0
            rig.tracker_out_of_volume = True
        r = child.ask("read")
        assert not r["valid"] and "out of the measurement volume (port status 0x71)" in r["why"], r
        with rig.lock:
            rig.tracker_out_of_volume = False
        assert child.ask("read")["valid"]
        with rig.lock:
            rig.tracker_silent = True
        # ndicapi would wait 5 s (VTIME 50) for the reply; AuroraTracker cuts that to 0.1 s
        r = child.ask("read")
        print(f"\nsilent Aurora through NDITracker: SensorError after {1e3 * r['dt']:.0f} ms")
        assert "timeout" in r.get("error", "") and r["dt"] < 0.5
    finally:
        with rig.lock:
            rig.tracker_missing, rig.tracker_silent, rig.tracker_out_of_volume = 0, False, False
        child.close()


def test_aurora_tracker_probed_port_gets_the_short_read_timeout(rig):
    """No port given (the CLI's default): scikit-surgerynditracker's own probe finds the Aurora,
    and the 5 s read timeout of ndicapi is cut on the port it found (before: only on a port given
    by name, so a silent Aurora on a probed port stalled the loop and Ctrl-C for 5 s)."""
    pytest.importorskip("sksurgerynditracker")
    child = _Child(rig.tracker_path)
    try:
        r = child.ask("aurora_probe")
        assert r == {"client": "sksurgerynditracker.nditracker", "port": rig.tracker_path, "vtime": 1}, r
    finally:
        child.close()
