"""MAVLink 2 signing of the emulator and bounded PARAM replies.

In memory: pymavlink-encoded (and pymavlink-signed: the reference implementation) frames go
into a whole emulated vehicle (``EmulatedVehicle(udp=False)``) on a simulated clock; what it
sends is decoded, and its signatures checked, by a pymavlink parser holding the key. Over real
UDP: ``sim-bridge vehicle --signing-key`` (instance 29: binds 14609, sends to 14569) with
pymavlink's mavutil clients, signed with the right key, unsigned, and with a wrong key.
"""

from __future__ import annotations

import os
import secrets
import select
import time
from collections import Counter

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common

from sim_bridge import endpoint as ep_mod
from sim_bridge import signing as sg
from sim_bridge.vehicle import EmulatedVehicle
from tests.conftest import run_cli

INSTANCE = 29  # sysid 30; in memory nothing is bound, the UDP tests bind instance 29's ports
SYSID = INSTANCE + 1
COMPANION = ("127.0.0.1", 40129)
OTHER = ("127.0.0.1", 40130)
DT = 0.02
KEY = bytes(range(1, 33))
WRONG = bytes(range(2, 34))
MAV = common


class Client:
    """A pymavlink encoder (sysid 255, component 190), signing with ``key`` if given."""

    def __init__(self, key: bytes | None = None, dialect=common, sysid: int = 255,
                 compid: int = 190, link_id: int = 0, timestamp: int | None = None) -> None:
        self.mav = dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            s = self.mav.signing
            s.secret_key = key
            s.link_id = link_id
            s.sign_outgoing = True
            s.timestamp = sg.timestamp_at(time.time()) if timestamp is None else timestamp

    def frame(self, name: str, *args) -> bytes:
        return getattr(self.mav, f"{name}_encode")(*args).pack(self.mav)

    def command(self, cmd: int, *params: float, target: int = SYSID) -> bytes:
        p = list(params) + [0.0] * (7 - len(params))
        return self.frame("command_long", target, 1, cmd, 0, *p)


class Sim:
    """One emulated vehicle in memory; replies decoded by a parser that checks signatures
    with ``rx_key`` (pymavlink's own verifier) when given."""

    def __init__(self, key: bytes | None = KEY, autopilot: str = "px4",
                 rx_key: bytes | None = None) -> None:
        self.v = EmulatedVehicle(INSTANCE, autopilot, udp=False, signing_key=key)
        self.ep = self.v.endpoint
        dialect = common if autopilot == "px4" else apm
        self.parsers = {}
        for lk in self.ep.links:
            p = dialect.MAVLink(None)
            p.robust_parsing = True  # a frame failing the signature check is BAD_DATA
            if rx_key is not None:
                p.signing.secret_key = rx_key
                p.signing.allow_unsigned_callback = lambda mav, msgid: False
            self.parsers[lk.name] = p
        self.t = 0.0
        self.v.tick(0.0, DT)

    def _collect(self) -> list:
        out = []
        for o in self.ep.outgoing():
            msgs = self.parsers[o.link].parse_buffer(o.data) or []
            out.extend((o.link, o.peers, m) for m in msgs)
        return out

    def send(self, data: bytes, link: str = "api", peer=COMPANION) -> list:
        self.ep.receive(link, data, peer, self.t)
        return self._collect()

    def run(self, seconds: float) -> list:
        out = []
        for _ in range(round(seconds / DT)):
            self.v.tick(self.t, DT)
            self.t += DT
            self.v.service(self.t)
            out.extend(self._collect())
        return out


def of_type(sent: list, mtype: str) -> list:
    return [m for _, _, m in sent if m.get_type() == mtype]


def refused(sim: Sim) -> Counter:
    return Counter({k.split(":", 1)[1]: v for k, v in sim.ep.counters.items()
                    if k.startswith("signing_refused:")})


# ------------------------------------------------------------------ in memory: the rules


def test_signed_arm_is_obeyed_and_every_reply_is_signed_with_the_key() -> None:
    sim = Sim(rx_key=KEY)
    (ack,) = of_type(sim.send(Client(KEY).command(400, 1)), "COMMAND_ACK")
    assert ack.result == MAV.MAV_RESULT_ACCEPTED and sim.v.autopilot.armed
    sent = sim.run(1.0)
    assert len(sent) > 20 and all(m.get_signed() for _, _, m in sent)
    bad = Sim(rx_key=WRONG)  # a client with another key cannot take the telemetry as genuine
    sent = bad.run(0.5)
    assert sent and {m.get_type() for _, _, m in sent} == {"BAD_DATA"}


def test_unsigned_and_wrongly_signed_commands_are_refused_and_counted() -> None:
    sim = Sim()
    assert sim.send(Client().command(400, 1)) == []
    assert sim.send(Client(WRONG).command(400, 1)) == []
    assert sim.send(Client(WRONG).frame("set_mode", SYSID, 1, 6 << 16)) == []
    assert not sim.v.autopilot.armed
    assert refused(sim) == {"unsigned": 1, "bad_signature": 2}
    assert sim.ep.counters["signing_refused"] == 3 and sim.ep.counters["commands"] == 0


def test_mavlink1_frames_are_unsigned_and_refused() -> None:
    c = Client()
    frame = c.mav.command_long_encode(SYSID, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(
        c.mav, force_mavlink1=True)
    sim = Sim()
    assert frame[0] == 0xFE and sim.send(frame) == [] and not sim.v.autopilot.armed
    assert refused(sim) == {"unsigned": 1}


def test_a_replayed_frame_and_an_older_timestamp_are_refused() -> None:
    sim = Sim()
    c = Client(KEY)
    arm = c.command(400, 1)
    disarm = c.command(400, 0)
    assert of_type(sim.send(arm), "COMMAND_ACK")[0].result == 0
    assert of_type(sim.send(disarm), "COMMAND_ACK")[0].result == 0
    assert sim.send(arm) == []  # captured and replayed: same timestamp as before
    assert not sim.v.autopilot.armed and refused(sim) == {"replay": 1}
    # the same stream (link id, sysid, compid) going back in time
    old = Client(KEY, timestamp=c.mav.signing.timestamp - 10).command(400, 1)
    assert sim.send(old) == [] and refused(sim) == {"replay": 2}


def test_a_replay_on_another_link_is_refused() -> None:
    sim = Sim()
    arm = Client(KEY).command(400, 1)
    assert of_type(sim.send(arm, link="api"), "COMMAND_ACK")
    sim.send(Client(KEY).command(400, 0))  # disarm (another stream key? same: link id 0)
    assert sim.send(arm, link="gcs", peer=OTHER) == []
    assert refused(sim)["replay"] == 1


def test_a_new_stream_more_than_a_minute_old_is_refused() -> None:
    sim = Sim()
    now = sg.timestamp_at(time.time())
    stale = Client(KEY, link_id=7, timestamp=now - 61 * sg.TICKS_PER_S).command(400, 1)
    assert sim.send(stale) == [] and refused(sim) == {"stale_stream": 1}
    recent = Client(KEY, link_id=8, timestamp=now - 50 * sg.TICKS_PER_S).command(400, 1)
    assert of_type(sim.send(recent), "COMMAND_ACK")[0].result == 0


def test_a_forged_frame_with_a_huge_timestamp_does_not_block_the_genuine_stream() -> None:
    sim = Sim()
    forged = Client(WRONG, timestamp=2**48 - 2).command(400, 0)
    assert sim.send(forged) == [] and refused(sim) == {"bad_signature": 1}
    assert of_type(sim.send(Client(KEY).command(400, 1)), "COMMAND_ACK")[0].result == 0
    assert sim.v.autopilot.armed


def test_at_most_sixteen_streams() -> None:
    sim = Sim()
    for link_id in range(sg.MAX_STREAMS):
        assert of_type(sim.send(Client(KEY, link_id=link_id).frame("ping", 0, 0, 0, 0)), "PING")
    assert sim.send(Client(KEY, link_id=99).frame("ping", 0, 0, 0, 0)) == []
    assert refused(sim) == {"too_many_streams": 1}


def test_px4_accepts_unsigned_heartbeat_and_radio_status_only() -> None:
    sim = Sim()
    c = Client()
    sim.send(c.frame("heartbeat", 6, 8, 0, 0, 4))
    sim.send(c.frame("radio_status", 200, 190, 100, 0, 0, 0, 0))
    assert sim.ep.counters["peer_heartbeats"] == 1 and sim.ep.signing.accepted_unsigned == 2
    assert sim.send(c.frame("ping", 0, 0, 0, 0)) == [] and refused(sim) == {"unsigned": 1}


def test_ardupilot_accepts_unsigned_radio_status_but_not_heartbeat() -> None:
    sim = Sim(autopilot="ardupilot")
    c = Client(dialect=apm)
    sim.send(c.frame("heartbeat", 6, 8, 0, 0, 4))
    sim.send(c.frame("radio_status", 200, 190, 100, 0, 0, 0, 0))
    sim.send(c.frame("radio", 200, 190, 100, 0, 0, 0, 0))
    assert sim.ep.counters["peer_heartbeats"] == 0 and sim.ep.signing.accepted_unsigned == 2
    assert refused(sim) == {"unsigned": 1}


def test_signing_off_accepts_unsigned_and_sends_unsigned() -> None:
    sim = Sim(key=None)
    assert of_type(sim.send(Client().command(400, 1)), "COMMAND_ACK")[0].result == 0
    sent = sim.run(0.5)
    assert sent and not any(m.get_msgbuf()[2] & sg.IFLAG_SIGNED for _, _, m in sent)


def test_setup_signing_turns_signing_on_and_only_a_signed_one_turns_it_off() -> None:
    sim = Sim(key=None)
    c = Client()
    sim.send(c.frame("setup_signing", SYSID, 1, list(KEY), sg.timestamp_at(time.time())))
    assert sim.ep.signing is not None and sim.ep.counters["signing_setup"] == 1
    assert sim.send(c.command(400, 1)) == [] and not sim.v.autopilot.armed
    # unsigned "off" is refused, signed "off" is obeyed
    assert sim.send(c.frame("setup_signing", SYSID, 1, [0] * 32, 0)) == []
    assert sim.ep.signing is not None
    sim.send(Client(KEY).frame("setup_signing", SYSID, 1, [0] * 32, 0))
    assert sim.ep.signing is None
    assert of_type(sim.send(c.command(400, 1)), "COMMAND_ACK")[0].result == 0


def test_key_files_hex_raw_and_bad(tmp_path) -> None:
    (tmp_path / "hex").write_text(KEY.hex() + "\n")
    (tmp_path / "raw").write_bytes(KEY)
    assert sg.load_key(tmp_path / "hex") == KEY == sg.load_key(tmp_path / "raw")
    (tmp_path / "short").write_text("abcd")
    (tmp_path / "zero").write_bytes(bytes(32))
    (tmp_path / "nothex").write_text("z" * 64)
    for name in ("short", "zero", "nothex"):
        with pytest.raises(ValueError, match=name):
            sg.load_key(tmp_path / name)


@pytest.mark.parametrize("content,field", [(b"abcd", "64 hex digits"), (None, "cannot read")])
def test_bad_signing_key_file_is_one_line_exit_2(tmp_path, content, field) -> None:
    path = tmp_path / "key"
    if content is not None:
        path.write_bytes(content)
    r = run_cli("sim-bridge", "vehicle", "--instance", str(INSTANCE), "--signing-key", str(path),
                timeout=30)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert "--signing-key" in line and field in line


# ------------------------------------------------------------------ in memory: PARAM replies


def _values(sent: list, peer) -> list:
    return [m for _, peers, m in sent if m.get_type() == "PARAM_VALUE" and peer in peers]


def test_param_list_goes_to_the_requester_only() -> None:
    sim = Sim(key=None)
    sim.send(Client().frame("heartbeat", 6, 8, 0, 0, 4), peer=OTHER)  # another peer
    sim.send(Client().frame("param_request_list", SYSID, 1))
    sent = sim.run(1.0)
    n = len(sim.v.params)
    assert sorted(m.param_index for m in _values(sent, COMPANION)) == list(range(n))
    assert _values(sent, OTHER) == []
    # PARAM_REQUEST_READ: the requester only
    read = sim.send(Client().frame("param_request_read", SYSID, 1, b"MAV_SYS_ID", -1))
    assert [peers for _, peers, _ in read] == [(COMPANION,)]


def test_param_list_repeats_do_not_restart_it_and_the_rate_is_bounded() -> None:
    sim = Sim(key=None)
    n = len(sim.v.params)
    req = Client().frame("param_request_list", SYSID, 1)
    sent = []
    for k in range(150):  # 2000 requests in 3 s, 13 or 14 per tick
        for _ in range(2000 // 150 + (1 if k < 2000 % 150 else 0)):
            sent += sim.send(req)
        sent += sim.run(DT)
    values = _values(sent, COMPANION)
    # bounded: the token bucket allows PARAM_RATE_HZ per second plus one burst
    assert len(values) <= ep_mod.PARAM_RATE_HZ * 3.0 + ep_mod.PARAM_BURST
    # not restarted: each list goes through in order before the next one starts
    idx = [m.param_index for m in values]
    assert idx[:n] == list(range(n)) and idx[n:2 * n] == list(range(n))
    assert sim.ep.counters["param_list_repeats"] > 1900


def test_many_requesters_share_the_bounded_rate_and_each_gets_its_list() -> None:
    sim = Sim(key=None)
    n = len(sim.v.params)
    peers = [("127.0.0.1", 40200 + k) for k in range(ep_mod.MAX_PEERS + 2)]
    for p in peers:
        sim.send(Client().frame("param_request_list", SYSID, 1), peer=p)
    assert sim.ep.counters["param_list_refused"] == 2  # at most MAX_PEERS lists at once
    sent = sim.run(2.0)
    total = of_type(sent, "PARAM_VALUE")
    assert len(total) == ep_mod.MAX_PEERS * n <= ep_mod.PARAM_RATE_HZ * 2.0 + ep_mod.PARAM_BURST
    for p in peers[:ep_mod.MAX_PEERS]:
        assert sorted(m.param_index for m in _values(sent, p)) == list(range(n))
    assert all(len(peers_) == 1 for _, peers_, m in sent if m.get_type() == "PARAM_VALUE")


# ------------------------------------------------------------------ real UDP, real pymavlink

API_IN = f"udpin:127.0.0.1:{14540 + INSTANCE}"  # where the vehicle sends before anyone spoke
API_OUT = f"udpout:127.0.0.1:{14580 + INSTANCE}"  # the vehicle's API port


def _wait_ready(proc, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            if "ready" in line:
                return
            if line == "" and proc.poll() is not None:
                break
    raise AssertionError(f"vehicle not ready: rc={proc.poll()} err={proc.stderr.read()[:500]}")


def _connect(url: str, key: bytes | None) -> mavutil.mavfile:
    # MAVLink 2 from the first frame (mavutil otherwise starts in MAVLink 1 and, on the first
    # MAVLink 2 frame it reads, replaces its codec and so forgets the signing set up here;
    # it then sets MAVLINK20=1 for the whole process itself)
    os.environ["MAVLINK20"] = "1"
    m = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="all")
    assert m.WIRE_PROTOCOL_VERSION == "2.0"
    if key is not None:
        m.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda mav, i: False)
    return m


def _recv(m: mavutil.mavfile, mtype: str, timeout_s: float, cond=lambda msg: True):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = m.recv_match(type=mtype, blocking=True, timeout=0.1)
        if msg is not None and cond(msg):
            return msg
    return None


def _ack(m, cmd: int, timeout_s: float = 2.0):
    return _recv(m, "COMMAND_ACK", timeout_s, lambda a: a.command == cmd)


def test_udp_signed_client_flies_unsigned_and_wrong_key_are_refused(spawn, tmp_path) -> None:
    keyfile = tmp_path / "vehicle.key"
    keyfile.write_text(KEY.hex() + "\n")
    os.chmod(keyfile, 0o600)
    proc = spawn("sim-bridge", "vehicle", "--instance", str(INSTANCE), "--gcs-port", "0",
                 "--signing-key", str(keyfile))
    _wait_ready(proc)
    good = _connect(API_IN, KEY)
    attackers = {"unsigned": _connect(API_OUT, None), "wrong key": _connect(API_OUT, WRONG)}
    try:
        hb = _recv(good, "HEARTBEAT", 5.0)
        assert hb is not None and hb.get_signed() and hb.get_srcSystem() == SYSID
        for name, m in attackers.items():
            m.mav.heartbeat_send(6, 8, 0, 0, 4)
            m.mav.command_long_send(SYSID, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            m.mav.set_mode_send(SYSID, 1, 6 << 16)
            assert _ack(m, 400, 1.0) is None, name
        hb = _recv(good, "HEARTBEAT", 2.0)
        assert not hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED  # nobody armed it
        # the right key: arm, a signed ack, an armed heartbeat
        good.mav.command_long_send(SYSID, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = _ack(good, 400)
        assert ack is not None and ack.result == 0 and ack.get_signed()
        assert _recv(good, "HEARTBEAT", 2.0,
                     lambda h: h.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED) is not None
        # an attacker cannot disarm it either
        attackers["unsigned"].mav.command_long_send(SYSID, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.5)
        assert _recv(good, "HEARTBEAT", 2.0).base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
        # PARAM_VALUE only to the signed requester, not to the other peers of the link
        good.mav.param_request_list_send(SYSID, 1)
        got = _recv(good, "PARAM_VALUE", 3.0)
        assert got is not None and got.get_signed()
        time.sleep(0.5)
        for m in attackers.values():
            assert _recv(m, "PARAM_VALUE", 0.3) is None
    finally:
        for m in (good, *attackers.values()):
            m.close()
    proc.terminate()
    out, _ = proc.communicate(timeout=10)
    refused_n = int(out.rsplit("signing refused ", 1)[1].split()[0])
    # arm, set mode (each attacker) and the disarm; their HEARTBEATs are on PX4's accept list
    assert refused_n == 5


@pytest.mark.slow
def test_udp_param_flood_is_bounded_and_only_to_the_requester(spawn) -> None:
    proc = spawn("sim-bridge", "vehicle", "--instance", str(INSTANCE), "--gcs-port", "0")
    _wait_ready(proc)
    asker = _connect(API_IN, None)
    bystander = _connect(API_OUT, None)
    try:
        assert _recv(asker, "HEARTBEAT", 5.0) is not None
        bystander.mav.heartbeat_send(6, 8, 0, 0, 4)  # a peer of the link
        assert _recv(bystander, "HEARTBEAT", 3.0) is not None
        t0 = time.monotonic()
        for _ in range(2000):
            asker.mav.param_request_list_send(SYSID, 1)
        flood_s = time.monotonic() - t0
        deadline = time.monotonic() + 3.0
        got = seen_by_bystander = 0
        while time.monotonic() < deadline:
            if asker.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.05) is not None:
                got += 1
            if bystander.recv_match(type="PARAM_VALUE", blocking=False) is not None:
                seen_by_bystander += 1
        assert seen_by_bystander == 0
        n = 39  # the PX4 flavour's table
        assert n <= got <= ep_mod.PARAM_RATE_HZ * (3.0 + flood_s) + ep_mod.PARAM_BURST
    finally:
        asker.close()
        bystander.close()


def test_random_key_file_roundtrip(tmp_path) -> None:
    """The documented way to make a key gives a file the emulator reads."""
    path = tmp_path / "k"
    path.write_text(secrets.token_hex(32) + "\n")
    assert len(sg.load_key(path)) == 32


# ------------------------------------------------------------------ the companion's link (MAVSDK)

ORIGIN = (47.397742, 8.545594, 488.0)
RELAY_PORT = 18599  # instance 29's GCS port (its GCS link is off here): MAVSDK's private port


async def _fly(url: str) -> list[str]:
    """The companion's MAVSDK link: connect, arm, take off, land; the steps reached."""
    from companion.vehicle.mavsdk_link import MavsdkLink

    done: list[str] = []
    link = MavsdkLink(url, ORIGIN)
    try:
        await link.connect(10.0)
        done.append("connected")
        await link.wait_healthy(10.0)
        done.append("healthy")
        await link.arm()
        done.append("armed")
        await link.takeoff(2.5)
        done.append("took off")
        await link.land()
        await link.wait_landed_disarmed(30.0)
        done.append("landed")
    except Exception as exc:  # noqa: BLE001 - the step reached is the result
        done.append(f"failed: {exc}")
    finally:
        await link.close()
    return done


@pytest.mark.slow
def test_mavsdk_cannot_sign_its_commands_are_refused(spawn, tmp_path) -> None:
    """MAVSDK (4.x, libcmavsdk) has no signing: it reads the signed telemetry (it ignores
    signatures) but its unsigned arm is refused by a signing vehicle."""
    import asyncio

    keyfile = tmp_path / "vehicle.key"
    keyfile.write_text(KEY.hex())
    proc = spawn("sim-bridge", "vehicle", "--instance", str(INSTANCE), "--gcs-port", "0",
                 "--signing-key", str(keyfile))
    _wait_ready(proc)
    done = asyncio.run(_fly(f"udpin://127.0.0.1:{14540 + INSTANCE}"))
    assert done[:2] == ["connected", "healthy"] and done[2].startswith("failed: arm"), done
    proc.terminate()
    out, _ = proc.communicate(timeout=10)
    assert int(out.rsplit("signing refused ", 1)[1].split()[0]) > 0


@pytest.mark.slow
def test_companion_flies_through_a_mavproxy_signing_relay(spawn, tmp_path) -> None:
    """The documented alternative: MAVProxy on the companion computer signs what MAVSDK sends
    (re-packed as MAVSDK's own system/component, 1/195) and refuses unsigned frames from the
    vehicle; MAVSDK talks to it on a private loopback port. Key = SHA-256(passphrase)."""
    import asyncio
    import hashlib
    import subprocess
    import sys

    from tests.conftest import cli_env, stop_process

    passphrase = "formation-" + secrets.token_hex(4)
    keyfile = tmp_path / "vehicle.key"
    keyfile.write_text(hashlib.sha256(passphrase.encode()).hexdigest())
    proc = spawn("sim-bridge", "vehicle", "--instance", str(INSTANCE), "--gcs-port", "0",
                 "--signing-key", str(keyfile))
    _wait_ready(proc)
    relay = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{14540 + INSTANCE}",
         f"--out=udp:127.0.0.1:{RELAY_PORT}", "--mav20", "--source-system=1",
         "--source-component=195", "--daemon", "--non-interactive",
         f"--state-basedir={tmp_path}",
         f"--cmd=signing key {passphrase}; set allow_unsigned 0; set heartbeat 0"],
        cwd=tmp_path, env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL)
    try:
        time.sleep(3.0)
        done = asyncio.run(_fly(f"udpin://127.0.0.1:{RELAY_PORT}"))
    finally:
        stop_process(relay)
    assert done == ["connected", "healthy", "armed", "took off", "landed"], done
    proc.terminate()
    out, _ = proc.communicate(timeout=10)
    assert int(out.rsplit("signing refused ", 1)[1].split()[0]) == 0
