"""The Aurora's serial protocol: CRC, commands and TX/BX replies, the simulated Aurora's state
machine, and the tracker layer against the simulated Aurora of rig-sim (frames at its own
40 Hz, missing tool, out of volume, quality figures), through this library's client and
through scikit-surgerynditracker's NDITracker (ndicapi, the vendor SDK); the binary BX replies
(firmware other than Rev 007/008) through NDITracker against a SimulatedAurora on its own
pseudo-terminal."""

import json
import math
import subprocess
import sys
import termios
import textwrap
import threading
import time

import numpy as np
import pytest

pytest.importorskip("serial")

import tendon_jax as tj  # noqa: E402
from tendon_jax.device import AuroraTracker, MonotonicClock, NDISerialTracker  # noqa: E402
from tendon_jax.device import _ndi  # noqa: E402
from tendon_jax.device._aurora import pose_for_theta  # noqa: E402
from tendon_jax.device._rigsim import _BAUD, PtyServer, RigSim, take_lines  # noqa: E402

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


def test_rig_sim_pose_is_the_robots_own_kinematics(rig):
    """rig-sim's tool pose comes from the robot's joint angles through its geometry, not from the
    tracker's code under test: for an unequal bend its position is the model's tip
    (``tendon_jax.tip_pose``, the mass-matrix kinematics), its z axis the tip tangent, and
    ``theta_from_pose`` reads back the mean joint angle (the tip angle / n)."""
    import tendon_jax as tj
    from tendon_jax.device import theta_from_pose

    q = np.radians(np.linspace(-1.0, 7.5, rig.plant.n) + np.arange(rig.plant.n) % 2)  # unequal joints
    with rig.lock:
        saved = rig.q
        rig.q = q
        try:
            pose = rig._pose()
        finally:
            rig.q = saved
    x, y, a = (float(v) for v in tj.tip_pose(rig.plant, q))
    np.testing.assert_allclose(pose[:3, 3], [1e3 * x, 1e3 * y, 0.0], atol=1e-9)
    np.testing.assert_allclose(pose[:3, 2], [math.cos(a), math.sin(a), 0.0], atol=1e-12)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    est = theta_from_pose(pose, np.eye(4), np.asarray(rig.plant.lengths))
    assert est["theta_angle"] == pytest.approx(float(np.mean(q)), abs=1e-12)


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
            out(client=type(tr._tracker).__module__, capture=getattr(tr._tracker, "_capture_string", None))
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
        elif cmd == "bx":  # one NDITracker frame, then what ndicapi's BX getters hold
            import ndicapy
            time.sleep(0.03)  # a new frame
            d, ph = nt._device, nt._tool_descriptors[0]["c_str port handle"]
            rec = {}
            try:
                _, _, fr, tracking, q = nt.get_frame()
                rec.update(frame=int(fr[0]), pose=np.asarray(tracking[0], float).tolist(), q=float(q[0]))
            except Exception as e:
                rec.update(error=f"{type(e).__name__}: {e}")
            tr = ndicapy.ndiGetBXTransform(d, ph)
            out(capture=nt._capture_string, raw=tr if isinstance(tr, str) else list(tr),
                status=int(ndicapy.ndiGetBXPortStatus(d, ph)), bxframe=int(ndicapy.ndiGetBXFrame(d, ph)),
                system=int(ndicapy.ndiGetBXSystemStatus(d)), errnum=int(ndicapy.ndiGetError(d)), **rec)
        elif cmd == "stop":
            nt.stop_tracking()
            out(stopped=True)
        elif cmd == "ndicommand":  # one raw ndicapy command
            import ndicapy
            try:
                out(reply=ndicapy.ndiCommand(nt._device, arg[0]))
            except Exception as e:
                out(error=f"{type(e).__name__}: {e}", errnum=int(ndicapy.ndiGetError(nt._device)))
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
        # client="auto"; rig-sim's Aurora has Rev 008 firmware, which NDITracker asks for text TX replies
        assert child.ask("aurora") == {"client": "sksurgerynditracker.nditracker", "capture": "TX:0801"}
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


# --- BX: the binary TX, which scikit-surgerynditracker asks of firmware other than Aurora Rev 007/008


def _le16(x: int) -> bytes:
    return x.to_bytes(2, "little")


def test_bx_reply_byte_layout_against_the_guide():
    # q = (0.5, -0.5, 0.5, 0.5): its rotation matrix written out by hand; every float exact in float32
    pose = np.array([[0.0, -1.0, 0.0, 1.5], [0.0, 0.0, 1.0, -2.25], [-1.0, 0.0, 0.0, 300.0], [0.0, 0.0, 0.0, 1.0]])
    raw = _ndi.bx_reply([(0x0A, _ndi.ToolFrame(pose, 0.125, 0x01020304))])
    body = bytes.fromhex(
        "01"  # number of handles
        "0a" "01"  # handle 0x0A, status valid
        "0000003f" "000000bf" "0000003f" "0000003f"  # Q0 Qx Qy Qz: 0.5 -0.5 0.5 0.5, float32 little-endian
        "0000c03f" "000010c0" "00009643"  # Tx Ty Tz: 1.5 -2.25 300.0 [mm]
        "0000003e"  # RMS error 0.125
        "31000000"  # port status: occupied, initialised, enabled
        "04030201"  # frame number 0x01020304
        "0000")  # system status
    header = bytes.fromhex("c4a5" "2d00")  # start sequence 0xA5C4, reply length 45 = the body (no CRCs)
    assert len(body) == 0x2D
    assert raw == header + _le16(_ndi.crc16_arc(header)) + body + _le16(_ndi.crc16_arc(body))
    # ndicapi's check: one CRC over all but the last 2 bytes, header included (= the body's CRC)
    assert _ndi.crc16_arc(raw[:-2]) == int.from_bytes(raw[-2:], "little")
    # a missing handle: its port status and frame number only; a disabled one: nothing after its status
    two = _ndi.bx_reply([(0x0B, _ndi.ToolFrame(None, math.nan, 7)), (0x0C, None)])
    assert two[:4] == bytes.fromhex("c4a5" "0f00") and two[6:-2] == bytes.fromhex(
        "02" "0b02" "31000000" "07000000" "0c04" "0000")
    # out of volume: MISSING without reply option 0x0800, the transform with it; status bit 0x40 either way
    oov = _ndi.ToolFrame(pose, 0.125, 7, out_of_volume=True)
    assert _ndi.bx_reply([(0x0A, oov)], 0x0001)[6:-2] == bytes.fromhex("01" "0a02" "71000000" "07000000" "0000")
    full = _ndi.bx_reply([(0x0A, oov)], 0x0801)
    assert full[6:9] == bytes.fromhex("010a01") and full[9:41] == body[3:35]
    assert full[41:-2] == bytes.fromhex("71000000" "07000000" "0000")


def test_simulated_aurora_firmware_picks_tx_or_bx():
    tool = {10: lambda: _ndi.ToolFrame(np.eye(4), 0.25, 5)}

    def ask(a, cmd):  # at no particular line rate: the reply bytes
        return a.answer(_ndi.command_bytes(cmd)[:-1].decode(), None)

    def track(a):
        for cmd in ("INIT:", "PINIT:0a", "PENA:0aD", "TSTART:"):
            assert ask(a, cmd) == _ndi.with_crc("OKAY"), cmd

    old = _ndi.SimulatedAurora(tool)  # the default: Rev 008, text TX only, as before
    assert ask(old, "VER:0") == _ndi.with_crc("AURORA tendon_jax simulated system\nFreeze Tag: AURORA Rev 008\n")
    track(old)
    assert ask(old, "BX:0801") == _ndi.with_crc("ERROR01")
    assert _ndi.parse_tx(_ndi.check_reply(ask(old, "TX:0801")))[0][3] == 5
    new = _ndi.SimulatedAurora(tool, firmware="AURORA Rev 009")
    assert "Freeze Tag: AURORA Rev 009\n" in _ndi.check_reply(ask(new, "VER:0"))
    assert ask(new, "BX:0801") == _ndi.with_crc("ERROR10")  # before INIT
    assert ask(new, "INIT:") == _ndi.with_crc("OKAY")
    assert ask(new, "BX:0801") == _ndi.with_crc("ERROR0C")  # not tracking (an error is text, also to BX)
    track(new)
    assert ask(new, "BX:0002") == _ndi.with_crc("ERROR23")  # a reply option that is not simulated
    assert ask(new, "BX:0801") == _ndi.bx_reply([(10, _ndi.ToolFrame(np.eye(4), 0.25, 5))], 0x0801)
    assert _ndi.parse_tx(_ndi.check_reply(ask(new, "TX:0801")))[0][3] == 5  # TX still answered
    assert new.counts["BX:0801"] == 3 and new.counts["TX:0801"] == 1
    for bad in ("", "Freeze Tag: X", "AURORA\nRev 9"):
        with pytest.raises(ValueError, match="firmware"):
            _ndi.SimulatedAurora(tool, firmware=bad)


class _PtyAurora:
    """A SimulatedAurora on its own pseudo-terminal (framed as rig-sim's: commands split at CR,
    the host's line rate from the terminal's settings, replies written as they are), with one
    tool on handle 10 at a pose the test sets, frames at 40 Hz of its own clock, and switches:
    ``missing``, ``out_of_volume``, ``corrupt`` (a list of byte offsets: the next BX reply gets
    the byte at the first offset inverted)."""

    RATE = 40.0

    def __init__(self, firmware="AURORA Rev 009"):
        self.lock = threading.Lock()
        self.t0 = time.monotonic()
        self.reset()
        self.aurora = _ndi.SimulatedAurora({10: self._tool}, firmware=firmware)
        self._line = bytearray()
        self.server = PtyServer(self._on_bytes, "test aurora (BX)")
        self.path = self.server.path

    def reset(self, pose=None):
        with self.lock:
            self.pose = np.eye(4) if pose is None else np.asarray(pose, float)
            self.rms = 0.0625
            self.missing = self.out_of_volume = False
            self.corrupt, self.corrupted = [], []

    def _tool(self):
        with self.lock:
            frame = int((time.monotonic() - self.t0) * self.RATE)
            return _ndi.ToolFrame(None if self.missing else self.pose.copy(), math.nan if self.missing else self.rms,
                                  frame, self.out_of_volume)

    def _on_bytes(self, data):
        self._line += data
        out = []
        for cmd in take_lines(self._line):
            baud = _BAUD.get(termios.tcgetattr(self.server.slave)[2] & termios.CBAUD)
            reply = self.aurora.answer(cmd, baud)
            if reply is None:
                continue
            with self.lock:
                if self.corrupt and reply[:2] == b"\xc4\xa5":
                    k = self.corrupt.pop(0) % len(reply)
                    reply = reply[:k] + bytes([reply[k] ^ 0xFF]) + reply[k + 1:]
                    self.corrupted.append(k)
            out.append(reply)
        return out

    def close(self):
        self.server.close()


@pytest.fixture(scope="module")
def bx_aurora():
    pytest.importorskip("sksurgerynditracker")
    a = _PtyAurora()
    yield a
    a.close()


def _rotation(axis, angle):
    """Rodrigues' rotation matrix and the quaternion (q0, qx, qy, qz) of an axis-angle rotation."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    r = np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx
    return r, np.array([math.cos(angle / 2), *(math.sin(angle / 2) * k)])


def test_sksurgerynditracker_bx_pose_missing_tool_and_40_hz(bx_aurora):
    r, q = _rotation([1.0, -2.0, 3.0], 0.7)  # every quaternion component distinct
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = r, [12.5, -40.25, 150.75]  # exact in float32
    bx_aurora.reset(pose)
    bx_aurora.aurora.counts.clear()
    child = _Child(bx_aurora.path)
    try:
        assert child.ask("nditracker")["tools"] == [10]
        rec = child.ask("bx")
        assert rec["capture"] == "BX:0801" and rec["errnum"] == 0, rec  # firmware Rev 009: binary replies
        raw = np.array(rec["raw"])
        assert np.all(raw.astype(np.float32) == raw)  # float32 on the wire
        np.testing.assert_allclose(raw[:4], q, rtol=0, atol=6e-8)  # Q0 Qx Qy Qz to float32 precision
        assert list(raw[4:]) == [12.5, -40.25, 150.75, 0.0625]  # Tx Ty Tz [mm], RMS error: exact
        assert (rec["status"], rec["system"], rec["frame"]) == (0x31, 0, rec["bxframe"])
        np.testing.assert_allclose(np.array(rec["pose"])[:3, :3], r, rtol=0, atol=1e-6)  # NDITracker's 4x4
        np.testing.assert_allclose(np.array(rec["pose"])[:3, 3], pose[:3, 3], rtol=1e-7)
        assert rec["q"] == 0.0625
        with bx_aurora.lock:
            bx_aurora.missing = True
        rec = child.ask("bx")
        assert rec["raw"] == "MISSING" and rec["status"] == 0x31 and rec["errnum"] == 0, rec
        assert np.all(np.isnan(np.array(rec["pose"])[:3])) and math.isnan(rec["q"])  # NaN, as for TX
        with bx_aurora.lock:
            bx_aurora.missing = False
        child.send("frames 0.8")
        recs = []
        while not (rec := child.line()).get("end"):
            recs.append(rec)
        rate = (recs[-1]["frame"] - recs[0]["frame"]) / (recs[-1]["t"] - recs[0]["t"])
        print(f"\nNDITracker over BX: {len(recs)} get_frame in {recs[-1]['t']:.2f} s, frame rate {rate:.1f} Hz")
        # one late host stamp in 0.8 s moves the estimate by several per cent: 40 Hz +- 15 %
        assert 34 <= rate <= 46 and all(r["finite"] and r["q"] == 0.0625 for r in recs)
        assert child.ask("close") == {"closed": True}
    finally:
        child.close()
        bx_aurora.reset()
    counts = dict(bx_aurora.aurora.counts)
    assert counts["BX:0801"] == len(recs) + 2 and "TX:0801" not in counts, counts


def test_sksurgerynditracker_rejects_a_corrupt_bx_reply(bx_aurora):
    bx_aurora.reset()
    child = _Child(bx_aurora.path)
    try:
        child.ask("nditracker")
        good = child.ask("bx")
        assert "error" not in good and good["errnum"] == 0, good
        # the body's CRC, the header's CRC, a byte of the body (Q0): each a bad CRC to ndicapi (it checks one CRC
        # over the whole reply), raised by ndicapy as OSError; its BX getters keep the last good reply's data
        for where in (-1, 4, 10):
            with bx_aurora.lock:
                bx_aurora.corrupt = [where]
            bad = child.ask("bx")
            assert bad["error"].startswith("OSError: Error 0x0100: Bad CRC") and bad["errnum"] == 0x0100, (where, bad)
            assert bad["bxframe"] == good["bxframe"] and bad["raw"] == good["raw"], (where, bad)
        assert bx_aurora.corrupted == [52, 4, 10]  # offsets in the 53-byte reply (6 header, 45 body, 2 CRC)
        again = child.ask("bx")
        assert "error" not in again and again["errnum"] == 0 and again["frame"] > good["frame"], again
        # a text ERRORxx in answer to BX (here ERROR0C: not tracking) is checked as binary: a bad CRC too
        assert child.ask("stop") == {"stopped": True}
        n = bx_aurora.aurora.counts["errors"]
        r = child.ask("ndicommand BX:0801")
        assert r["errnum"] == 0x0100 and "Bad CRC" in r["error"] and bx_aurora.aurora.counts["errors"] == n + 1, r
        assert bx_aurora.aurora.commands[-1].startswith("BX:0801")
    finally:
        child.close()
        bx_aurora.reset()


def test_aurora_tracker_over_bx_reads_out_of_volume_as_invalid(bx_aurora):
    theta = 0.1
    bx_aurora.reset(pose_for_theta(PLANT.lengths, theta))
    child = _Child(bx_aurora.path)
    try:
        assert child.ask("aurora") == {"client": "sksurgerynditracker.nditracker", "capture": "BX:0801"}
        r = child.ask("read")
        assert r["valid"] and abs(r["theta"] - theta) < 1e-5, r
        with bx_aurora.lock:  # BX:0801 still reports the pose: ndiGetBXPortStatus says why not
            bx_aurora.out_of_volume = True
        r = child.ask("read")
        assert not r["valid"] and "out of the measurement volume (port status 0x71)" in r["why"], r
        with bx_aurora.lock:
            bx_aurora.out_of_volume = False
            bx_aurora.missing = True
        r = child.ask("read")
        assert not r["valid"] and "sensor lost" in r["why"], r
        with bx_aurora.lock:
            bx_aurora.missing = False
            bx_aurora.corrupt = [-1]
        r = child.ask("read")
        assert r["error"].startswith("SensorError") and "Bad CRC" in r["error"], r
        r = child.ask("read")
        assert r["valid"] and abs(r["theta"] - theta) < 1e-5, r
    finally:
        child.close()
        bx_aurora.reset()
