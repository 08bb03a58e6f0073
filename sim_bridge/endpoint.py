"""MAVLink endpoint of one emulated vehicle: a sans-I/O core with the pymavlink codec (MAVLink 2).

:class:`Endpoint` never touches a socket or a clock: bytes come in through
:meth:`Endpoint.receive` (with the link, the sender's peer key and the time as arguments) and
what it sends waits in each :class:`Link`'s :attr:`Link.outbox` as ``(frame, peers)`` pairs,
until a transport (:mod:`sim_bridge.transport`: UDP, serial) moves it to the wire, or a test
decodes it. :meth:`Endpoint.service` is called every tick with the time and queues what is due.

Instance i speaks as system i+1, component 1, on two links, as PX4 SITL does
(:func:`default_links` and :func:`sim_bridge.transport.open_udp`): the API link binds
127.0.0.1:14580+i and sends to 127.0.0.1:14540+i (instances 40..254: 16500+i and 15500+i, see
:mod:`sim_bridge.ports`), the GCS link binds 127.0.0.1:18570+i and
sends to 127.0.0.1:<gcs_port> (14550 by default, 0 = no GCS link). Each link also replies to
any peer that sent to it (up to :data:`MAX_PEERS`). A link is a datagram link (UDP: each
datagram holds whole messages) or a byte stream (serial: a message may span reads).

The endpoint is thin: it decodes messages, hands commands and setpoints to the
:class:`sim_bridge.autopilot.Autopilot`, answers with COMMAND_ACK (addressed to the sender) and
streams telemetry at per-link rates (SET_MESSAGE_INTERVAL honoured; the ArduPilot flavour
streams nothing but HEARTBEAT and a slow SYS_STATUS until asked). Nothing here blocks or
sleeps. Malformed datagrams, unknown message ids and messages it does not handle are dropped
and counted in :attr:`Endpoint.counters`, never raised.

Real timing (the autopilot's ``timing == "real"``): SYS_STATUS health, EKF_STATUS_REPORT,
GPS_RAW_INT and HOME_POSITION follow the estimator warm-up (:class:`sim_bridge.autopilot.Warmup`);
the HEARTBEAT keeps its 1 Hz schedule on arming (both flavours) and on mode changes (PX4; an
ArduCopter mode change is sent at once); the PX4 flavour sends no informational STATUSTEXT (PX4
reports those through the events protocol); PX4's home comes from the float32 parameters
SIH_LOC_LAT0/LON0 (steps of ~0.4 m in latitude). Fast timing: healthy from the start, every
change in a HEARTBEAT at once, double-precision home.

What MAVSDK's ``health()`` reads (``telemetry_impl.cpp``), hence what the warm-up drives:
``is_local_position_ok`` turns true on any LOCAL_POSITION_NED and is then overwritten by each
SYS_STATUS (GPS present and healthy) or, once an EKF_STATUS_REPORT arrived (ArduPilot, after
``set_rate_health``), by its flags (POS_HORIZ_REL, or PRED_POS_HORIZ_REL while disarmed);
``is_global_position_ok`` likewise from the GPS bit or POS_HORIZ_ABS / PRED_POS_HORIZ_ABS;
``is_home_position_ok`` from the first HOME_POSITION; ``is_armable`` from the SYS_STATUS
PREARM_CHECK health bit; GPS_RAW_INT only feeds ``gps_info``. So with real timing no position,
global position or home is sent before the estimator has one.

Signing (``signing_key``, :mod:`sim_bridge.signing`): every frame sent is signed; each incoming
frame is checked before it is handled (unsigned, badly signed, replayed: refused and counted,
the flavour's accept-unsigned messages excepted); SETUP_SIGNING sets or clears the key.
Parameters: PARAM_VALUE replies go to the peer that asked only; a list in progress is not
restarted by repeats; list replies leave each link at PARAM_RATE_HZ at most.

Frames: LOCAL_POSITION_NED is NED metres from the vehicle's home; GLOBAL_POSITION_INT is the
home's geodetic position plus that offset (pymap3d), ``relative_alt`` above home.
"""

from __future__ import annotations

import math
import struct
from collections import Counter, deque
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import pymap3d

from sim_bridge import autopilot as ap
from sim_bridge import fastpack as fp
from sim_bridge import signing as sg
from sim_bridge.params import ParamTable
from sim_bridge.ports import API_BIND_BASE as API_BIND_BASE
from sim_bridge.ports import API_TARGET_BASE as API_TARGET_BASE
from sim_bridge.ports import GCS_BIND_BASE as GCS_BIND_BASE
from sim_bridge.ports import api_target_port as _api_target

GCS_TARGET_DEFAULT = 14550
HOST = "127.0.0.1"
MAX_PEERS = 8
FAST_RX_IDS = frozenset({84})  # SET_POSITION_TARGET_LOCAL_NED: decoded by sim_bridge.fastpack
MAX_QUEUED = 4096  # frames a link keeps for its transport; beyond, new frames are dropped
PARAM_RATE_HZ = 200.0  # PARAM_VALUE of list requests a link sends per second, all requesters
PARAM_BURST = 16  # ... and at most this many at once (a token bucket)

MAV_TYPE_QUADROTOR = 2
# SYS_STATUS sensor bits: GYRO|ACCEL|MAG|ABS_PRESSURE|GPS|MOTOR_OUTPUTS|AHRS|PREARM_CHECK
SENSORS = 0x1020802F
SENSOR_GPS = 1 << 5
SENSOR_AHRS = 1 << 21
SENSOR_PREARM_CHECK = 1 << 28
SENSOR_GEOFENCE = 1 << 20

# message ids
HEARTBEAT, SYS_STATUS, GPS_RAW_INT, ATTITUDE, ATTITUDE_QUATERNION = 0, 1, 24, 30, 31
RAW_IMU, SCALED_IMU, HIGHRES_IMU, EKF_STATUS_REPORT = 27, 26, 105, 193
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, VFR_HUD, BATTERY_STATUS = 32, 33, 74, 147
AUTOPILOT_VERSION, HOME_POSITION, EXTENDED_SYS_STATE = 148, 242, 245

# default stream rates, streamable messages, ids and capabilities: the flavour's Profile
MAX_RATE_HZ = 250.0
# REQUEST_DATA_STREAM groups (ArduPilot)
DATA_STREAMS = {
    1: (GPS_RAW_INT,),
    2: (SYS_STATUS, GPS_RAW_INT),
    3: (RAW_IMU, SCALED_IMU),
    6: (GLOBAL_POSITION_INT, LOCAL_POSITION_NED),
    10: (ATTITUDE,),
    11: (VFR_HUD,),
    12: (BATTERY_STATUS, EXTENDED_SYS_STATE, EKF_STATUS_REPORT),
}

# commands
CMD_NAV_RTL, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 20, 21, 22
CMD_DO_SET_MODE, CMD_DO_REPOSITION, CMD_PREFLIGHT_REBOOT = 176, 192, 246
CMD_ARM_DISARM, CMD_GET_HOME, CMD_GET_INTERVAL, CMD_SET_INTERVAL = 400, 410, 510, 511
CMD_REQUEST_MESSAGE, CMD_REQUEST_CAPABILITIES = 512, 520
FTP_NAK, FTP_ERR_UNKNOWN_COMMAND = 129, 7


@dataclass
class Kinematics:
    """Vehicle state for telemetry: local NED from home, FRD body, SI units."""

    pos_ned_m: tuple[float, float, float]
    vel_ned_mps: tuple[float, float, float]
    attitude_ned_rad: tuple[float, float, float]
    quaternion_ned: tuple[float, float, float, float]
    rates_frd_radps: tuple[float, float, float]
    throttle_pct: int = 0


Peer = Hashable
"""A transport's key for one peer of a link: ``(host, port)`` for UDP, the device for serial."""


@dataclass(frozen=True)
class LinkSpec:
    """One link of an :class:`Endpoint` as the core sees it (no socket, no port to bind).

    ``peer``: where the link sends before anyone spoke to it (None: only to the peers that
    sent to it); ``profile``: its default stream rates, "api" (PX4's onboard profile) or "gcs"
    (PX4's normal profile); ``stream``: True for a byte stream (serial), where a message may
    span several reads, False for datagrams (UDP), each holding whole messages."""

    name: str
    peer: Peer | None = None
    profile: str = "api"
    stream: bool = False


class Outgoing(NamedTuple):
    """One frame the core sends: the link's name, the MAVLink frame, the peers it goes to."""

    link: str
    data: bytes
    peers: tuple[Peer, ...]


class Link:
    """One MAVLink link of the core: its peers, codec, stream schedule and the frames queued for
    its transport in :attr:`outbox` (no socket: a transport drains the outbox)."""

    def __init__(self, name: str, peer: Peer | None, sysid: int, dialect,
                 rates: dict[int, float], stream: bool = False) -> None:
        self.name = name
        self.stream = stream
        self.peers: list[Peer] = [peer] if peer is not None else []
        self._peers_t: tuple[Peer, ...] = tuple(self.peers)
        self.outbox: list[tuple[bytes, tuple[Peer, ...]]] = []
        self.dropped = 0  # frames not queued because the outbox was full
        self.dest: tuple[Peer, ...] | None = None  # set: the next writes go only there
        self.tx = dialect.MAVLink(self, srcSystem=sysid, srcComponent=1)
        self.rx = dialect.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.rx.robust_parsing = True
        self.default_rates = dict(rates)
        self.interval_s: dict[int, float] = {m: 1.0 / r for m, r in rates.items() if r > 0}
        self.next_due: dict[int, float] = {}
        self.next_any = -math.inf  # the earliest of next_due (-inf: not known, look)
        # parameter lists in progress: requester -> indices still to send (oldest first)
        self.param_lists: dict[Peer | None, deque[int]] = {}
        self.param_tokens = float(PARAM_BURST)
        self.param_t: float | None = None

    def write(self, buf: bytes) -> None:
        """File-like sink of the pymavlink encoder: queue ``buf`` for every current peer (or
        only for :attr:`dest` when set)."""
        peers = self._peers_t if self.dest is None else self.dest
        if peers:
            if len(self.outbox) >= MAX_QUEUED:
                self.dropped += 1
                return
            self.outbox.append((buf, peers))

    def take_outgoing(self) -> list[tuple[bytes, tuple[Peer, ...]]]:
        """The queued ``(frame, peers)`` pairs, oldest first; the outbox is empty afterwards."""
        out = self.outbox
        self.outbox = []
        return out

    def add_peer(self, addr: Peer | None) -> None:
        """Remember ``addr`` as a peer (oldest learnt peer dropped beyond MAX_PEERS)."""
        if addr is not None and addr not in self.peers:
            if len(self.peers) >= MAX_PEERS:
                del self.peers[1]
            self.peers.append(addr)
            self._peers_t = tuple(self.peers)

    def set_rate(self, msgid: int, interval_s: float | None, now_s: float) -> None:
        """Stream ``msgid`` every ``interval_s`` seconds (None = off)."""
        self.next_any = -math.inf
        if interval_s is None:
            self.interval_s.pop(msgid, None)
            self.next_due.pop(msgid, None)
        else:
            self.interval_s[msgid] = max(interval_s, 1.0 / MAX_RATE_HZ)
            self.next_due[msgid] = now_s


def default_links(instance: int, gcs_port: int = GCS_TARGET_DEFAULT,
                  api_target_port: int | None = None) -> list[LinkSpec]:
    """PX4 SITL's links of ``instance``: "api" sending to 127.0.0.1:14540+instance (15500+i
    from instance 40, :func:`sim_bridge.ports.api_ports`; or ``api_target_port``) and, unless
    ``gcs_port`` is 0, "gcs" sending to 127.0.0.1:gcs_port."""
    target = _api_target(instance) if api_target_port is None else api_target_port
    links = [LinkSpec("api", (HOST, target) if target else None, "api")]
    if gcs_port:
        links.append(LinkSpec("gcs", (HOST, gcs_port), "gcs"))
    return links


class Endpoint:
    """MAVLink face of one vehicle, sans I/O. Call :meth:`receive` with the bytes a transport
    read and :meth:`service` every tick; send what :meth:`outgoing` (or each link's
    :meth:`Link.take_outgoing`) returns."""

    def __init__(self, instance: int, autopilot: ap.Autopilot, params: ParamTable,
                 home: tuple[float, float, float],
                 links: Sequence[LinkSpec] | None = None,
                 signing_key: bytes | None = None, wall_at_zero_s: float = 0.0) -> None:
        """The endpoint of ``instance`` (sysid instance+1) with ``links`` (default
        :func:`default_links`: PX4 SITL's API and GCS links). Binds nothing.

        ``signing_key``: 32 bytes: MAVLink 2 signing on (:mod:`sim_bridge.signing`): every frame
        sent is signed (link id = the link's index), incoming frames that are unsigned, badly
        signed or replayed are refused (the flavour's accept-unsigned messages excepted) and
        counted in ``counters["signing_refused"]`` and ``signing_refused:<reason>``.
        ``wall_at_zero_s``: the Unix time [s] at endpoint time 0, for the signing timestamp."""
        self.instance = instance
        self.sysid = instance + 1
        self.autopilot = autopilot
        self.params = params
        self.home = (float(home[0]), float(home[1]), float(home[2]))
        self.flavour = autopilot.flavour
        self.flav = autopilot.flav  # the sim_bridge.flavours.Flavour (its .profile: the wire)
        profile = self.flav.profile
        self.real = autopilot.real
        self.streamable = profile.streamable
        if profile.home_params is not None:  # PX4: SIH_LOC_LAT0/LON0
            lat_param, lon_param = profile.home_params
            params.set(lat_param, float(home[0]))
            params.set(lon_param, float(home[1]))
        self.home = self.flav.reported_home(self.home, self.real)  # PX4 real: float32
        dialect = profile.dialect
        self.M = dialect
        api_rates = profile.api_rates_hz
        gcs_rates = profile.gcs_rates_hz
        profiles = {"api": api_rates, "gcs": gcs_rates}
        specs = default_links(instance) if links is None else list(links)
        self.links: list[Link] = [Link(sp.name, sp.peer, self.sysid, dialect,
                                       profiles[sp.profile], sp.stream) for sp in specs]
        self._by_name = {lk.name: lk for lk in self.links}
        if len(self._by_name) != len(self.links):
            raise ValueError(f"link names must be unique: {[sp.name for sp in specs]}")
        self.counters: Counter[str] = Counter()
        self.unhandled_types: Counter[str] = Counter()
        self._next_heartbeat = 0.0
        self._hb_custom_mode: int | None = None  # custom_mode of the last HEARTBEAT sent
        self._boot_s: float | None = None
        self._kin: Kinematics | None = None
        self._kin_fn: Callable[[], Kinematics] | None = None
        self._geo_cache: tuple[float, tuple[float, float, float]] | None = None
        self._now = 0.0
        self._peer: Peer | None = None  # the sender of the message being handled
        self.wall_at_zero_s = wall_at_zero_s
        self.signing: sg.Signing | None = None
        if signing_key is not None:
            self.set_signing_key(signing_key)

    # ------------------------------------------------------------------ signing
    def set_signing_key(self, key: bytes | None, timestamp: int | None = None) -> None:
        """Turn MAVLink 2 signing on with the 32-byte ``key`` (None: off). ``timestamp``: the
        initial signing timestamp [10 us since 2015] (SETUP_SIGNING's), else the clock's.
        The senders' streams are kept across key changes."""
        streams = self.signing.streams if self.signing is not None else {}
        if key is None:
            self.signing = None
        else:
            sig = sg.Signing(key, sg.ACCEPT_UNSIGNED[self.flavour], self.wall_at_zero_s)
            sig.streams = streams
            if timestamp is not None:
                sig.timestamp = max(sig.timestamp, int(timestamp))
            self.signing = sig
        for i, lk in enumerate(self.links):
            s = lk.tx.signing
            s.secret_key = None if key is None else bytes(key)
            s.link_id = i
            s.sign_outgoing = key is not None
            if self.signing is not None:
                s.timestamp = max(s.timestamp, self.signing.timestamp)

    def _sync_signing(self) -> None:
        """Every link signs with a timestamp at least the vehicle's (clock and accepted)."""
        sig = self.signing
        if sig is None:
            return
        t = sig.advance(self._now)
        for lk in self.links:
            s = lk.tx.signing
            if s.timestamp < t:
                s.timestamp = t

    # ------------------------------------------------------------------ plumbing
    def link(self, name: str) -> Link:
        """The link called ``name`` (KeyError if none)."""
        return self._by_name[name]

    def outgoing(self) -> list[Outgoing]:
        """Every queued frame of every link (link order, then oldest first); empties them."""
        return [Outgoing(lk.name, buf, peers) for lk in self.links
                for buf, peers in lk.take_outgoing()]

    def _t_ms(self) -> int:
        return int((self._now - (self._boot_s or 0.0)) * 1000.0) & 0xFFFFFFFF

    def _kinematics(self) -> Kinematics:
        if self._kin is None:
            if self._kin_fn is None:
                self._kin = Kinematics((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                       (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            else:
                self._kin = self._kin_fn()
        return self._kin

    def _geodetic(self) -> tuple[float, float, float]:
        if self._geo_cache is not None and self._geo_cache[0] == self._now:
            return self._geo_cache[1]
        n, e, d = self._kinematics().pos_ned_m
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *self.home)
        geo = (float(lat), float(lon), float(alt))
        self._geo_cache = (self._now, geo)
        return geo

    # ------------------------------------------------------------------ receive
    def receive(self, link: Link | str, data: bytes, peer: Peer | None, now_s: float) -> None:
        """Handle ``data`` read on ``link`` (a Link or its name) at ``now_s`` [s], sent by
        ``peer`` (None: unknown, e.g. serial). On a datagram link ``data`` is one datagram;
        on a stream link any chunk of the stream. Replies go to the link's outbox."""
        lk = self._by_name[link] if isinstance(link, str) else link
        self._now = now_s
        if self._boot_s is None:
            self._boot_s = now_s
        self.counters["stream_reads" if lk.stream else "datagrams"] += 1
        lk.add_peer(peer)
        self._peer = peer
        self._sync_signing()
        self._handle_datagram(lk, data)

    def _handle_datagram(self, lk: Link, data: bytes) -> None:
        if self.signing is None and not lk.stream:
            msg = fp.decode_datagram(data, self.M, FAST_RX_IDS)
            if msg is not None:  # the 50 Hz setpoints: decoded without pymavlink's parser
                self._handle_guarded(lk, msg)
                return
        rx = lk.rx
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - any decoder failure is a malformed datagram
            msgs = []
            self.counters["malformed"] += 1
            if lk.stream:  # resynchronise on what comes next
                _reset_parser(rx)
        if rx.buf_len() > 0 and not lk.stream:  # a datagram holds whole messages:
            self.counters["malformed"] += 1  # leftovers are garbage
            _reset_parser(rx)
        sig = self.signing
        for msg in msgs:
            if sig is not None and msg.get_type() != "BAD_DATA":
                try:
                    reason = sig.check(msg.get_msgbuf(), msg.get_msgId())
                except Exception:  # noqa: BLE001 - a frame the check cannot read is refused
                    reason = "unsigned"
                if reason is not None:
                    self.counters["signing_refused"] += 1
                    self.counters[f"signing_refused:{reason}"] += 1
                    continue
            self._handle_guarded(lk, msg)

    def _handle_guarded(self, lk: Link, msg) -> None:
        try:
            self._handle(lk, msg)
        except Exception as exc:  # noqa: BLE001 - a bad message never stops the vehicle
            self.counters["handler_errors"] += 1
            self.counters[f"handler_error:{type(exc).__name__}"] += 1

    def _for_me(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in (0, 1):
            self.counters["not_for_us"] += 1
            return False
        return True

    def _handle(self, lk: Link, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["malformed"] += 1
            return
        if mtype.startswith("UNKNOWN"):
            self.counters["unknown"] += 1
            return
        self.counters["messages"] += 1
        handler = self._HANDLERS.get(mtype)
        if handler is None:
            self.counters["unhandled"] += 1
            self.unhandled_types[mtype] += 1
            return
        handler(self, lk, msg)

    def _on_heartbeat(self, lk: Link, msg) -> None:
        self.counters["peer_heartbeats"] += 1
        self.autopilot.peer_heartbeat(msg.get_srcSystem(), self._now)

    def _on_command_long(self, lk: Link, msg) -> None:
        if not self._for_me(msg):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(lk, msg, msg.command, p, is_int=False)

    def _on_command_int(self, lk: Link, msg) -> None:
        if not self._for_me(msg):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        self._command(lk, msg, msg.command, p, is_int=True, frame=msg.frame)

    def _command(self, lk: Link, msg, cmd: int, p: tuple, is_int: bool, frame: int = 0) -> None:
        self.counters["commands"] += 1
        now = self._now
        a = self.autopilot
        res: ap.Result
        follow_up: Callable[[], None] | None = None
        if cmd == CMD_ARM_DISARM:
            force = int(round(p[1])) == ap.FORCE_DISARM_MAGIC if math.isfinite(p[1]) else False
            res = a.arm(now, force) if p[0] >= 0.5 else a.disarm(now, force)
        elif cmd == CMD_DO_SET_MODE:
            res = a.set_mode(now, int(_fin(p[0])), int(_fin(p[1])), int(_fin(p[2])))
        elif cmd == CMD_NAV_TAKEOFF:
            res = a.takeoff(now, float(p[6]))
        elif cmd == CMD_NAV_LAND:
            res = a.land(now)
        elif cmd == CMD_NAV_RTL:
            res = a.return_to_launch(now)
        elif cmd == CMD_DO_REPOSITION:
            res = self._reposition(p, is_int)
        elif cmd == CMD_PREFLIGHT_REBOOT:
            res = a.reboot(now) if int(_fin(p[0])) == 1 else ap.Result(ap.ACCEPTED)
        elif cmd == CMD_SET_INTERVAL:
            res = self._set_interval(lk, int(_fin(p[0])), p[1])
        elif cmd == CMD_GET_INTERVAL:
            msgid = int(_fin(p[0]))
            if 0 <= msgid <= 0xFFFF:  # MESSAGE_INTERVAL.message_id is a uint16
                iv = lk.interval_s.get(msgid)
                res = ap.Result(ap.ACCEPTED)
                us = -1 if iv is None else int(iv * 1e6)
                follow_up = lambda: lk.tx.message_interval_send(msgid, us)  # noqa: E731
            else:
                res = ap.Result(ap.DENIED)
        elif cmd in (CMD_REQUEST_MESSAGE, CMD_REQUEST_CAPABILITIES, CMD_GET_HOME):
            msgid = {CMD_REQUEST_CAPABILITIES: AUTOPILOT_VERSION,
                     CMD_GET_HOME: HOME_POSITION}.get(cmd, int(_fin(p[0])))
            if msgid == HOME_POSITION and not self._home_set():
                # home not set yet: PX4 accepts and sends nothing, ArduPilot fails the request
                res = ap.Result(self.flav.profile.home_unset_result)
            elif msgid in self.streamable or msgid in (AUTOPILOT_VERSION, HEARTBEAT):
                res = ap.Result(ap.ACCEPTED)
                follow_up = lambda: self._send_message(lk, msgid)  # noqa: E731
            else:
                res = ap.Result(ap.UNSUPPORTED)
        else:
            res = ap.Result(ap.UNSUPPORTED)
            self.counters["commands_unsupported"] += 1
        lk.tx.command_ack_send(cmd, res.code, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self.counters["acks"] += 1
        if follow_up is not None:
            follow_up()
        self._flush_autopilot_events()

    def _reposition(self, p: tuple, is_int: bool) -> ap.Result:
        lat = p[4] / 1e7 if is_int else p[4]
        lon = p[5] / 1e7 if is_int else p[5]
        alt = p[6]
        n, e, d = pymap3d.geodetic2ned(
            lat if math.isfinite(lat) else self.home[0],
            lon if math.isfinite(lon) else self.home[1],
            alt if math.isfinite(alt) else self.home[2], *self.home)
        cur = self._kinematics().pos_ned_m
        target = (n if math.isfinite(lat) else cur[0], e if math.isfinite(lon) else cur[1],
                  d if math.isfinite(alt) else cur[2])
        return self.autopilot.reposition(self._now, target)

    def _set_interval(self, lk: Link, msgid: int, interval_us: float) -> ap.Result:
        if msgid not in self.streamable:
            return ap.Result(ap.DENIED)
        us = _fin(interval_us)
        if us < 0:
            lk.set_rate(msgid, None, self._now)
        elif us == 0:
            rate = lk.default_rates.get(msgid, self.flav.profile.reset_rates_hz.get(msgid, 1.0))
            lk.set_rate(msgid, 1.0 / rate if rate > 0 else None, self._now)
        else:
            lk.set_rate(msgid, us / 1e6, self._now)
        return ap.Result(ap.ACCEPTED)

    def _on_set_mode(self, lk: Link, msg) -> None:
        if msg.target_system not in (0, self.sysid):
            self.counters["not_for_us"] += 1
            return
        main, sub = self.flav.split_custom_mode(int(msg.custom_mode))
        res = self.autopilot.set_mode(self._now, self.flav.set_mode_message_base(msg.base_mode),
                                      main, sub)
        cmd = self.flav.profile.set_mode_ack_command  # PX4: DO_SET_MODE, ArduPilot: 11
        lk.tx.command_ack_send(cmd, res.code, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self._flush_autopilot_events()

    def _on_set_position_target_local_ned(self, lk: Link, msg) -> None:
        if not self._for_me(msg):
            return
        res = self.autopilot.set_position_target(
            self._now, msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
            (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate)
        self.counters["setpoints" if res.ok else "setpoints_dropped"] += 1

    def _on_param_request_list(self, lk: Link, msg) -> None:
        """Queue the whole list for the requester alone; a repeat while its list is in
        progress changes nothing; at most MAX_PEERS requesters at once per link."""
        if not self._for_me(msg):
            return
        peer = self._peer
        if peer in lk.param_lists:
            self.counters["param_list_repeats"] += 1
            return
        if len(lk.param_lists) >= MAX_PEERS:
            self.counters["param_list_refused"] += 1
            return
        lk.param_lists[peer] = deque(range(len(self.params)))

    def _serve_param_lists(self, lk: Link, now_s: float) -> None:
        """Send the queued list replies at PARAM_RATE_HZ (bursts of PARAM_BURST) per link,
        one requester after the other (round robin), each to its requester only."""
        if lk.param_t is not None:
            lk.param_tokens = min(float(PARAM_BURST),
                                  lk.param_tokens + max(0.0, now_s - lk.param_t) * PARAM_RATE_HZ)
        lk.param_t = now_s
        lists = lk.param_lists
        while lists and lk.param_tokens >= 1.0:
            peer = next(iter(lists))
            queue = lists.pop(peer)
            p = self.params.by_index(queue.popleft())
            if p is not None:
                self._send_param(lk, p.name, peer)
                lk.param_tokens -= 1.0
            if queue:
                lists[peer] = queue  # to the back: the next requester goes first

    def _on_param_request_read(self, lk: Link, msg) -> None:
        if not self._for_me(msg):
            return
        if msg.param_index >= 0:
            p = self.params.by_index(msg.param_index)
        else:
            p = self.params.param(_param_id(msg.param_id))
        if p is None:
            self.counters["param_unknown"] += 1
            return
        self._send_param(lk, p.name, self._peer)

    def _on_param_set(self, lk: Link, msg) -> None:
        if not self._for_me(msg):
            return
        name = _param_id(msg.param_id)
        p = self.params.param(name)
        if p is None:
            self.counters["param_unknown"] += 1
            return
        if not self.params.set(name, self.params.decode_set(p, float(msg.param_value))):
            self.counters["param_rejected"] += 1
        for link in self.links:  # PX4 broadcasts the new value
            self._send_param(link, name)

    def _send_param(self, lk: Link, name: str, peer: Peer | None = None) -> None:
        """PARAM_VALUE of ``name`` on ``lk``: to ``peer`` only, or (None) to every peer."""
        p = self.params.param(name)
        if p is None:
            return
        lk.dest = None if peer is None else (peer,)
        try:
            lk.tx.param_value_send(name.encode(), self.params.wire_value(p), p.ptype,
                                   len(self.params), self.params.index(name))
        finally:
            lk.dest = None

    def _on_setup_signing(self, lk: Link, msg) -> None:
        """SETUP_SIGNING, as PX4 handles it: a key (with its initial timestamp) turns signing
        on or replaces the key; all zeros turns it off. With signing on, only a correctly
        signed SETUP_SIGNING gets here (it is on no accept-unsigned list). Not persisted."""
        if not self._for_me(msg):
            return
        key = bytes(msg.secret_key)
        if not any(key) and msg.initial_timestamp == 0:
            self.set_signing_key(None)
            self.counters["signing_disabled"] += 1
        else:
            self.set_signing_key(key, int(msg.initial_timestamp))
            self.counters["signing_setup"] += 1

    def _on_ping(self, lk: Link, msg) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            lk.tx.ping_send(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_timesync(self, lk: Link, msg) -> None:
        if msg.tc1 == 0:
            lk.tx.timesync_send(int(self._now * 1e9), msg.ts1)

    def _on_request_data_stream(self, lk: Link, msg) -> None:
        if not self.flav.profile.legacy_data_streams:  # PX4 ignores the legacy requests
            self.counters["unhandled"] += 1
            self.unhandled_types["REQUEST_DATA_STREAM"] += 1
            return
        if not self._for_me(msg):
            return
        groups = DATA_STREAMS.values() if msg.req_stream_id == 0 else [
            DATA_STREAMS.get(msg.req_stream_id, ())]
        rate = float(msg.req_message_rate)
        for group in groups:
            for msgid in group:
                on = msg.start_stop and rate > 0
                lk.set_rate(msgid, 1.0 / rate if on else None, self._now)

    def _on_file_transfer_protocol(self, lk: Link, msg) -> None:
        if msg.target_system not in (0, self.sysid):
            return
        payload = bytes(msg.payload)
        seq = struct.unpack_from("<H", payload, 0)[0] if len(payload) >= 2 else 0
        session = payload[2] if len(payload) > 2 else 0
        req_opcode = payload[3] if len(payload) > 3 else 0
        reply = bytearray(251)
        struct.pack_into("<HBBBBBBI", reply, 0, (seq + 1) & 0xFFFF, session, FTP_NAK, 1,
                         req_opcode, 0, 0, 0)
        reply[12] = FTP_ERR_UNKNOWN_COMMAND
        lk.tx.file_transfer_protocol_send(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                          list(reply))

    _HANDLERS: dict[str, Callable] = {
        "HEARTBEAT": _on_heartbeat,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "SET_POSITION_TARGET_LOCAL_NED": _on_set_position_target_local_ned,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "PING": _on_ping,
        "TIMESYNC": _on_timesync,
        "REQUEST_DATA_STREAM": _on_request_data_stream,
        "FILE_TRANSFER_PROTOCOL": _on_file_transfer_protocol,
        "SETUP_SIGNING": _on_setup_signing,
    }

    # ------------------------------------------------------------------ send
    def _home_set(self) -> bool:
        return self.autopilot.health().position

    def _flush_autopilot_events(self) -> None:
        changed, texts = self.autopilot.drain_events()
        profile = self.flav.profile
        if changed and (not self.real or (
                profile.heartbeat_on_mode_change
                and self.autopilot.custom_mode() != self._hb_custom_mode)):
            # fast: a mode/arming change shows at once; real: only an ArduCopter mode change
            # does, PX4 and arming wait for the 1 Hz schedule
            self._next_heartbeat = self._now
        for st in texts:
            if self.real and profile.info_texts_as_events and st.severity >= ap.SEV_NOTICE:
                continue  # PX4 reports these as events, not STATUSTEXT
            for lk in self.links:
                lk.tx.statustext_send(st.severity, st.text.encode()[:50])

    def service(self, now_s: float, kinematics: Callable[[], Kinematics]) -> None:
        """Send what is due at ``now_s``: heartbeat, events, streams, queued parameters.

        ``kinematics`` is called at most once, only if some telemetry is due.
        """
        self._now = now_s
        if self._boot_s is None:
            self._boot_s = now_s
        self._kin = None
        self._kin_fn = kinematics
        self._sync_signing()
        self._flush_autopilot_events()
        if now_s >= self._next_heartbeat:
            self._next_heartbeat = now_s + 1.0
            for lk in self.links:
                self._send_heartbeat(lk)
        for lk in self.links:
            if now_s >= lk.next_any:  # some stream is due (else skip the whole schedule)
                due = lk.next_due
                earliest = math.inf
                for msgid, iv in lk.interval_s.items():
                    t = due.get(msgid, now_s)
                    if now_s >= t:
                        # keep the phase, but never fall more than one period behind
                        t = due[msgid] = max(t + iv, now_s)
                        self._send_message(lk, msgid)
                    if t < earliest:
                        earliest = t
                lk.next_any = earliest
            if lk.param_lists:
                self._serve_param_lists(lk, now_s)

    def _send_heartbeat(self, lk: Link) -> None:
        a = self.autopilot
        self._hb_custom_mode = a.custom_mode()
        fp.send(lk.tx, self.M.MAVLink_heartbeat_message, MAV_TYPE_QUADROTOR,
                self.flav.profile.mav_autopilot, a.base_mode(), a.custom_mode(),
                a.system_status(), 3)
        self.counters["heartbeats_sent"] += 1

    def _send_message(self, lk: Link, msgid: int) -> None:
        tx = lk.tx
        t_ms = self._t_ms()
        if msgid == HEARTBEAT:
            self._send_heartbeat(lk)
        elif msgid == LOCAL_POSITION_NED:
            if not self._home_set():
                return  # no local position before the estimator has one (MAVSDK: "ok" on any)
            k = self._kinematics()
            fp.send(tx, self.M.MAVLink_local_position_ned_message, t_ms, *k.pos_ned_m,
                    *k.vel_ned_mps)
        elif msgid == GLOBAL_POSITION_INT:
            if self.flav.profile.global_position_needs_home and not self._home_set():
                return  # PX4 publishes no global position before it is valid
            k = self._kinematics()
            lat, lon, alt = self._geodetic()
            v = k.vel_ned_mps
            fp.send(
                tx, self.M.MAVLink_global_position_int_message, t_ms, int(round(lat * 1e7)),
                int(round(lon * 1e7)), int(round(alt * 1000)), int(round(-k.pos_ned_m[2] * 1000)),
                _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100),
                int(math.degrees(k.attitude_ned_rad[2]) % 360.0 * 100) % 36000)
        elif msgid == ATTITUDE:
            k = self._kinematics()
            fp.send(tx, self.M.MAVLink_attitude_message, t_ms, *k.attitude_ned_rad,
                    *k.rates_frd_radps)
        elif msgid == ATTITUDE_QUATERNION:
            k = self._kinematics()
            tx.attitude_quaternion_send(t_ms, *k.quaternion_ned, *k.rates_frd_radps)
        elif msgid == SYS_STATUS:
            present, enabled, health = self._sensor_bits()
            tx.sys_status_send(present, enabled, health, 100, 16000, 500, 90, 0, 0, 0, 0, 0, 0)
        elif msgid == EKF_STATUS_REPORT:
            tx.ekf_status_report_send(self.autopilot.warmup.ekf_flags(), 0.02, 0.05, 0.03, 0.01,
                                      0.0)
        elif msgid in (HIGHRES_IMU, RAW_IMU, SCALED_IMU):
            self._send_imu(lk, msgid)
        elif msgid == EXTENDED_SYS_STATE:
            fp.send(tx, self.M.MAVLink_extended_sys_state_message, 0,
                    self.autopilot.landed_state())
        elif msgid == GPS_RAW_INT:
            k = self._kinematics()
            lat, lon, alt = self._geodetic()
            v = k.vel_ned_mps
            gs = math.hypot(v[0], v[1])
            cog = int(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100) % 36000
            fix = 3 if self.flav.profile.gps_fix_before_warmup or self.autopilot.health().gps else 0
            tx.gps_raw_int_send(int(self._now * 1e6), fix, int(round(lat * 1e7)),
                                int(round(lon * 1e7)), int(round(alt * 1000)), 80, 120,
                                int(gs * 100), cog if gs > 0.2 else 65535, 10)
        elif msgid == BATTERY_STATUS:
            cells = [4000, 4000, 4000, 4000] + [65535] * 6
            tx.battery_status_send(0, 0, 1, 32767, cells, 500, -1, -1, 90)
        elif msgid == VFR_HUD:
            k = self._kinematics()
            v = k.vel_ned_mps
            gs = math.hypot(v[0], v[1])
            hdg = int(math.degrees(k.attitude_ned_rad[2]) % 360.0)
            fp.send(tx, self.M.MAVLink_vfr_hud_message, gs, gs, hdg, k.throttle_pct,
                    self._geodetic()[2], -v[2])
        elif msgid == HOME_POSITION:
            if not self._home_set():
                return
            lat, lon, alt = self.home
            tx.home_position_send(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                  int(round(alt * 1000)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                  0.0, 0.0, 0.0, int(self._now * 1e6))
        elif msgid == AUTOPILOT_VERSION:
            caps, sw = self.flav.profile.capabilities, self.flav.profile.sw_version
            tx.autopilot_version_send(caps, sw, sw, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                      0x4E4F4D0000000000 + self.sysid)
        self.counters["tx"] += 1


    def _sensor_bits(self) -> tuple[int, int, int]:
        """SYS_STATUS present/enabled/health for the estimator's warm-up state.

        Before the estimator is ready the GPS (ArduPilot: until its fix; PX4: until the
        pre-flight checks pass), AHRS and PREARM_CHECK health bits are clear, which is what
        MAVSDK's position and armable health flags read."""
        h = self.autopilot.health()
        present = enabled = SENSORS
        health = SENSORS | SENSOR_GEOFENCE
        if not h.gps:
            health &= ~SENSOR_GPS
            if not self.flav.profile.gps_present_before_fix:
                present &= ~SENSOR_GPS
                enabled &= ~SENSOR_GPS
        if not h.aligned:
            health &= ~SENSOR_AHRS
        if not h.armable:
            health &= ~SENSOR_PREARM_CHECK
        return present, enabled, health

    def _send_imu(self, lk: Link, msgid: int) -> None:
        """HIGHRES_IMU (SI), RAW_IMU / SCALED_IMU (mg, mrad/s, mgauss): the specific force of
        a vehicle in steady flight (gravity seen in the FRD body frame), the body rates, a
        fixed magnetic field and the pressure at the current altitude."""
        k = self._kinematics()
        roll, pitch, _ = k.attitude_ned_rad
        g = ap.G_MPS2
        acc = (g * math.sin(pitch), -g * math.sin(roll) * math.cos(pitch),
               -g * math.cos(roll) * math.cos(pitch))
        gyro = k.rates_frd_radps
        mag = (0.21, 0.01, 0.42)  # gauss, a mid-latitude field
        alt = self._geodetic()[2]
        press_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        tx = lk.tx
        if msgid == HIGHRES_IMU:
            tx.highres_imu_send(int(self._now * 1e6), *acc, *gyro, *mag, press_hpa, 0.0, alt,
                                25.0, 0x1FFF)
        else:
            mg = [int(round(a / g * 1000.0)) for a in acc]
            mr = [int(round(w * 1000.0)) for w in gyro]
            mgs = [int(round(m * 1000.0)) for m in mag]
            if msgid == RAW_IMU:
                tx.raw_imu_send(int(self._now * 1e6), *mg, *mr, *mgs)
            else:
                tx.scaled_imu_send(self._t_ms(), *mg, *mr, *mgs)


def _reset_parser(rx) -> None:
    """Drop whatever the pymavlink parser ``rx`` holds of an incomplete message."""
    rx.buf = bytearray()
    rx.buf_index = 0
    rx.expected_length = 8


def _fin(x: float, default: float = 0.0) -> float:
    return float(x) if x is not None and math.isfinite(x) else default


def _i16(x: float) -> int:
    return max(-32768, min(32767, int(round(x))))


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]
