"""The pure checks of `companion doctor` (companion/preflight.py): no sockets, no clock."""

from __future__ import annotations

import math

import pytest

from companion import preflight as pf
from companion.config import load_mission, parse_mission
from companion.preflight import Status
from tests.conftest import REPO_ROOT

PAPER = REPO_ROOT / "configs" / "paper_tetrahedron.toml"


def test_px4_params_name_what_to_set():
    checks = pf.check_params("px4", {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0.0})
    by = {c.name: c for c in checks}
    assert by["param COM_OF_LOSS_T"].status == Status.PASS
    bad = by["param COM_OBL_RC_ACT"]
    assert bad.status == Status.FAIL and "set COM_OBL_RC_ACT = 4" in bad.detail
    assert pf.check_params("px4", {"COM_OF_LOSS_T": 3.0, "COM_OBL_RC_ACT": 5})[0].status == (
        Status.FAIL
    )
    missing = pf.check_params("px4", {"COM_OBL_RC_ACT": 4})
    assert missing[0].status == Status.FAIL and "not answered" in missing[0].detail


def test_ardupilot_params_guid_timeout_is_only_a_warning():
    ok = {"FS_GCS_ENABLE": 5, "FS_GCS_TIMEOUT": 5, "SYSID_MYGCS": 1, "GUID_TIMEOUT": 3.0}
    checks = pf.check_params("ardupilot", ok)
    assert [c.status for c in checks] == [Status.PASS] * 3 + [Status.WARN]
    assert pf.worst(pf.check_params("ardupilot", {**ok, "SYSID_MYGCS": 255})) == Status.FAIL
    assert pf.worst(pf.check_params("ardupilot", {**ok, "FS_GCS_ENABLE": 1})) == Status.FAIL


def test_one_definition_the_recommended_values_pass_and_sitl_boots_with_them():
    from sitl.launcher import DEPLOYMENT_FAILSAFE_PARAMS

    for ap, rules in pf.REQUIRED_PARAMS.items():
        values = {r.name: r.recommended for r in rules}
        assert pf.worst(pf.check_params(ap, values)) == Status.PASS, ap
        assert DEPLOYMENT_FAILSAFE_PARAMS[ap] == pf.deployment_failsafe_params(ap)
    assert "COM_OBL_RC_ACT=4" in DEPLOYMENT_FAILSAFE_PARAMS["px4"]
    assert "FS_GCS_ENABLE=5" in DEPLOYMENT_FAILSAFE_PARAMS["ardupilot"]
    # docs/deploy.md cites every checked parameter
    deploy = (REPO_ROOT / "docs" / "deploy.md").read_text()
    for rules in pf.REQUIRED_PARAMS.values():
        for r in rules:
            assert f"`{r.name}`" in deploy, r.name


def test_firmware_versions_and_capabilities():
    def v(major: int, minor: int, caps: int = 0xFFFF) -> dict[str, int]:
        return {"flight_sw_version": (major << 24) | (minor << 16) | 255, "capabilities": caps}

    assert pf.decode_sw_version((1 << 24) | (15 << 16) | (2 << 8) | 255) == (1, 15, 2, "official")
    assert pf.check_firmware("px4", v(1, 15)).status == Status.PASS
    assert pf.check_firmware("px4", v(1, 11)).status == Status.FAIL
    assert pf.check_firmware("ardupilot", v(4, 1)).status == Status.FAIL
    assert pf.check_firmware("ardupilot", v(4, 5)).status == Status.PASS
    assert pf.check_firmware("px4", v(1, 15, caps=0xFF7F)).status == Status.FAIL
    unknown = pf.check_firmware("px4", None)
    assert unknown.status == Status.WARN and "assuming px4 >= 1.12" in unknown.detail


def test_link_and_flavour():
    assert pf.check_link(None, "udpin://0.0.0.0:14540", 5.0)[0].status == Status.FAIL
    hb = {"autopilot": 12, "type": 2, "sysid": 1, "after_s": 0.3}
    assert [c.status for c in pf.check_link(hb, "u", 5.0, "px4")] == [Status.PASS] * 2
    assert pf.check_link(hb, "u", 5.0, "ardupilot")[1].status == Status.WARN
    assert pf.check_link({**hb, "type": 1}, "u", 5.0)[1].status == Status.FAIL  # fixed wing
    assert pf.check_link({**hb, "autopilot": 0}, "u", 5.0)[1].status == Status.FAIL


def test_gps_and_origin():
    assert pf.check_gps(None).status == Status.FAIL
    assert pf.check_gps({"fix_type": 2, "satellites_visible": 5}).status == Status.FAIL
    assert pf.check_gps({"fix_type": 3, "satellites_visible": 10}).status == Status.PASS
    home = (47.0, 8.0, 400.0)
    assert pf.check_origin(home, None, False).status == Status.PASS
    assert pf.check_origin(None, home, True).status == Status.PASS
    assert pf.check_origin(None, home, False).status == Status.FAIL
    assert pf.check_origin(None, None, True).status == Status.FAIL


def test_home_inside_the_geofence_and_near_its_spawn():
    assert pf.check_home([3.0, 4.0, 0.0], [3.0, 4.0, 0.0], 100.0, 40.0)[0].status == Status.PASS
    out = pf.check_home([90.0, 60.0, 0.0], [0.0, 0.0, 0.0], 100.0, 40.0)
    assert out[0].status == Status.FAIL and "outside the geofence" in out[0].detail
    assert out[1].status == Status.WARN  # 108 m from its spawn: the wrong drone?
    assert pf.check_home(None, [0, 0, 0], 100.0, 40.0)[0].status == Status.FAIL


def test_start_reachable_above_the_floor_and_in_time():
    m = load_mission(PAPER)
    lim, ph = m.limits, m.phases
    start = m.agents[0].start
    near = [start[0] - 1.0, start[1] - 1.0, 0.0]
    assert pf.check_start(start, near, start[2], lim, ph).status == Status.PASS
    # the ground under the vehicle is 4.8 m above the mission origin: the start is at 0.2 m
    high = [near[0], near[1], start[2] - 0.2]
    c = pf.check_start(start, high, start[2] + 1.0, lim, ph)
    assert c.status == Status.FAIL and "below the floor" in c.detail
    # 95 m away at 3 m/s: more than takeoff_timeout_s (30 s)
    far = [start[0] - 95.0, start[1], 0.0]
    c = pf.check_start(start, far, start[2], lim, ph)
    assert c.status == Status.FAIL and "not reachable in time" in c.detail
    assert pf.check_start(start, None, start[2], lim, ph).status == Status.FAIL


def test_goto_start_time():
    # far: the cruise at max speed dominates; near: the PD's tail and the settle
    t = pf.goto_start_time_s(90.0, 3.0, 0.3, 2.0)
    assert 90.0 / 3.0 < t < 90.0 / 3.0 + 2.0 + math.log(3.0 / 0.3) + 0.01
    assert pf.goto_start_time_s(0.0, 3.0, 0.3, 2.0) == pytest.approx(2.0)
    assert pf.goto_start_time_s(10.0, 3.0, 0.3, 2.0) < pf.goto_start_time_s(20.0, 3.0, 0.3, 2.0)


def test_ntp_offset_and_round_trip():
    # one way 10 ms each direction, peer clock 30 ms ahead, 5 ms to answer
    t0 = 1_000_000_000
    t1 = t0 + 10_000_000 + 30_000_000
    t2 = t1 + 5_000_000
    t3 = t2 - 30_000_000 + 10_000_000
    offset, rtt = pf.ntp_offset_rtt(t0, t1, t2, t3)
    assert offset == pytest.approx(30.0) and rtt == pytest.approx(20.0)


def _reply(agent: int, h: str, rtt: float, off: float, mission: str = "m") -> dict:
    return {"agent": agent, "mission": mission, "mission_sha256": h, "role": "run",
            "rtt_ms": rtt, "offset_ms": off}


def test_peer_verdicts():
    h = "a" * 64
    key = "p/m/agent/2/doctor"
    assert pf.check_peer(2, key, [], h, "m", 5.0).status == Status.FAIL
    assert pf.check_peer(2, key, [_reply(3, h, 1, 0)], h, "m", 5.0).status == Status.FAIL
    other = pf.check_peer(2, key, [_reply(2, "b" * 64, 1, 0)], h, "m", 5.0)
    assert other.status == Status.FAIL and "another version" in other.detail
    assert pf.check_peer(2, key, [_reply(2, h, 3, 60)], h, "m", 5.0).status == Status.WARN
    assert pf.check_peer(2, key, [_reply(2, h, 80, 1)], h, "m", 5.0).status == Status.WARN
    # the sample with the smallest round trip decides (its offset is the trustworthy one)
    best = pf.check_peer(2, key, [_reply(2, h, 80, 70), _reply(2, h, 2, 1)], h, "m", 5.0)
    assert best.status == Status.PASS and "round trip 2.0 ms" in best.detail


def test_mission_hash_is_of_the_content_not_the_layout():
    text = PAPER.read_text()
    a = parse_mission(text, PAPER)
    b = parse_mission("# a comment\n\n" + text.replace(" = ", "   =   "), PAPER)
    assert pf.mission_sha256(a) == pf.mission_sha256(b)
    assert "hold_s = 5.0" in text
    c = parse_mission(text.replace("hold_s = 5.0", "hold_s = 7.5"), PAPER)
    assert pf.mission_sha256(c) != pf.mission_sha256(a)
