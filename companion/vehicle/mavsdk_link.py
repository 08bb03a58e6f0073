"""Vehicle link over MAVSDK-Python 4.x (the native libcmavsdk binding, loaded in-process).

Works with PX4 and ArduPilot (MAVSDK maps GUIDED to ``FlightMode.OFFBOARD`` and issues GUIDED +
NAV_TAKEOFF on ``takeoff()``); the autopilot is taken from the HEARTBEAT at connect.

Design:

- Telemetry arrives through MAVSDK's synchronous plugin callbacks (on MAVSDK's own thread); each
  keeps only the latest value, with its ``time.monotonic_ns()`` receive time, behind a lock.
  :meth:`MavsdkLink.telemetry` assembles a :class:`Telemetry` from them without blocking.
- Every position sample passes :class:`companion.vehicle.sanitise.TelemetrySanitiser` first
  (finite, lat = lon = 0, speed/range bounds, time order, jumps no vehicle can fly given the
  mission's max speed and acceleration): a bad sample is counted in :attr:`MavsdkLink.counters`
  (``telemetry_rejected``, ``rejected_<reason>``), reported as the link event
  ``telemetry_rejected: ...`` at most once per ``_REJECT_REPORT_S`` (one flight-log line per
  burst), and skipped: the previous good sample stays, nothing is blended.
- Mission-frame position: LOCAL_POSITION_NED (the autopilot's fast stream, relative to its own
  EKF origin) plus an ENU offset to the mission origin estimated from GLOBAL_POSITION_INT via
  pymap3d (the local sample is extrapolated to the global sample's receive time; the offset is
  low-pass filtered by :class:`companion.vehicle.sanitise.OffsetEstimator`: a sample > 2 m off
  is skipped unless 3 consecutive ones agree, e.g. an EKF reset). Before both are known, the
  position is the global one alone. Velocity: LOCAL_POSITION_NED's NED velocity, axis-swapped.
- Link loss (:meth:`MavsdkLink.fault`): see ``_link_lost``: no valid telemetry AND no HEARTBEAT
  for the link timeout, or no valid position for twice that, silence counted only while this
  process was running (its own stalls are not evidence); never MAVSDK's 3-missed-heartbeat
  disconnect (20 % packet loss trips that within minutes), which is only a link event.
- Blocking MAVSDK requests (arm, takeoff, mode changes: up to 2-3 s inside MAVSDK) run in this
  link's own small thread pool and are bounded by ``asyncio.wait_for``.
- Setpoints go straight to the non-blocking MAVSDK setter (no thread hop). A watchdog thread (it
  keeps running if the asyncio loop stalls) replaces an acceleration older than
  ``stale_setpoint_s`` by a zero-velocity setpoint: MAVSDK would otherwise re-send the stale
  acceleration every 50 ms forever.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import numpy as np

from companion.vehicle.frames import (
    Origin,
    as_origin,
    enu_to_ned,
    geodetic_to_enu,
    ned_to_enu,
    yaw_ned_to_enu,
)
from companion.vehicle.link import (
    LinkError,
    LinkLost,
    OffboardLost,
    Telemetry,
    parse_mavlink_url,
)
from companion.vehicle.sanitise import OffsetEstimator, Plausibility, TelemetrySanitiser

__all__ = ["MavsdkLink", "route_mavsdk_logs"]

_log = logging.getLogger("mavsdk")
_routed = False


def route_mavsdk_logs() -> None:
    """Send libcmavsdk's own log lines to the Python logger ``"mavsdk"`` instead of stdout
    (debug/info/warn/error -> the same logging levels). Idempotent; process-wide."""
    global _routed
    if _routed:
        return
    from mavsdk import log_subscribe

    levels = (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR)

    def forward(level: Any, message: str, _file: str | None, _line: int) -> bool:
        _log.log(levels[min(int(level), 3)], "%s", message)
        return True  # suppress MAVSDK's default printing

    log_subscribe(forward)
    _routed = True


T = TypeVar("T")

_OFFSET_ALPHA = 0.2  # low-pass weight of a new local->mission offset sample
_OFFSET_RESEED_M = 2.0  # offset jump that re-seeds the filter (EKF reset, new origin)
_MAX_PAIR_SKEW_S = 0.2  # max receive-time gap between a local and a global sample to pair them
_REJECT_REPORT_S = 5.0  # at most one "telemetry_rejected" link event per this many seconds
_BLIND_FACTOR = 2.0  # no valid position for this many link timeouts = lost, heartbeats or not
_OWN_GAP_S = 0.1  # a gap above this between two signs of life of this process is its own stall
_OWN_GAP_NS = int(_OWN_GAP_S * 1e9)
_BLACKOUT_KEEP_S = 30.0  # own stalls older than this are forgotten (longer than any bound)

# Why 20 % packet loss cannot trip ``link_lost`` (the streams this link requests: LOCAL_POSITION_NED
# 50 Hz, GLOBAL_POSITION_INT 5 Hz, ATTITUDE 5 Hz, HEARTBEAT 1 Hz, plus health/state streams):
# each message is lost independently with p = 0.2. "Dead" needs every valid telemetry message
# AND every heartbeat of one link timeout (1 s in offboard) lost: at least 50 + 5 + 5 = 60
# messages, P <= 0.2^60 ~ 1e-42 per window. "Blind" needs 2 s without one valid position
# (100 local + 10 global samples): P <= 0.2^110 ~ 1e-77. Over a 1 h flight (180 000 window starts
# at 50 Hz) the union bound gives P(false link_lost) <= 2e-37. Before the first offboard start
# (3 s bound) it is smaller still. A dead link is declared within link_timeout_s (1 s) of its
# last message in offboard, preflight_link_timeout_s (3 s) before, plus one check period, as
# long as this process runs.
#
# Silence is counted on this process's own running time (``_note_alive``, ``_blackout_s``):
# the watchdog thread (every 20 ms) and every ``fault()`` call are signs of life; a gap above
# _OWN_GAP_S (0.1 s) between two of them is a stall of this process (CPU starvation, SIGSTOP,
# a swap-in) and only its first 0.1 s counts as silence. Why: while the companion is not
# scheduled the kernel keeps queueing the autopilot's datagrams in the socket buffer, and they
# are delivered when it runs again; silence measured across its own stall says nothing about
# the link. Bounds: (false alarm) a stall of this process, however long, adds at most 0.1 s to
# any silence, so a false ``link_lost`` needs the autopilot itself silent for the bound minus
# 0.1 s per own stall; (detection) a dead link is declared once its counted silence exceeds
# the bound: within bound + one check period of wall time while the process runs on time,
# later by the part of each own stall above 0.1 s (during which it cannot act anyway); a
# process that runs 20 ms in every 170 ms still counts 0.12 s per 0.17 s, i.e. a 1 s bound
# is met within 1.6 s. Tested in tests/test_vehicle_link_stall.py.


class MavsdkLink:
    """One vehicle over MAVSDK. See :class:`companion.vehicle.link.VehicleLink` for the API.

    ``url``: ``udpin://HOST:PORT`` (or ``udpout://``, ``serial:///dev/X:BAUD``);
    ``origin``: mission origin;
    ``autopilot``: ``"auto" | "px4" | "ardupilot"``; ``link_timeout_s``: telemetry silence that
    counts as a lost link once offboard control has been started; ``preflight_link_timeout_s``:
    the same before the first successful ``start_offboard()`` (the autopilot, not the companion,
    is flying the vehicle then: a longer bound rides out CPU starvation on a loaded SITL host
    without ever delaying a reaction while the companion commands); ``stale_setpoint_s``: age
    after which the watchdog replaces an acceleration by zero velocity; ``command_timeout_s``:
    bound on each MAVSDK request; ``plausibility``: the telemetry sanitiser's bounds (default
    :class:`~companion.vehicle.sanitise.Plausibility`; build it from the mission with
    :meth:`~companion.vehicle.sanitise.Plausibility.from_mission`).
    """

    def __init__(
        self,
        url: str,
        origin: Any,
        autopilot: str = "auto",
        *,
        link_timeout_s: float = 1.0,
        preflight_link_timeout_s: float = 3.0,
        stale_setpoint_s: float = 0.3,
        command_timeout_s: float = 6.0,
        plausibility: Plausibility | None = None,
    ) -> None:
        parse_mavlink_url(url)
        self.url = url
        self.origin: Origin = as_origin(origin)
        self._requested_autopilot = autopilot
        self.autopilot: str = autopilot if autopilot != "auto" else "unknown"
        self.link_timeout_s = float(link_timeout_s)
        self.preflight_link_timeout_s = max(float(preflight_link_timeout_s), self.link_timeout_s)
        self._ever_offboard = False  # strict link_timeout_s from the first offboard start on
        self.stale_setpoint_s = float(stale_setpoint_s)
        self.command_timeout_s = float(command_timeout_s)

        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=3, thread_name_prefix="mavsdk-link")
        self._mavsdk: Any = None
        self._system: Any = None
        self._telem: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._closed = False

        # latest telemetry (written by MAVSDK callbacks under self._lock)
        self._local: tuple[int, np.ndarray, np.ndarray] | None = None  # t_ns, pos NED, vel NED
        self._global: tuple[int, float, float, float] | None = None  # t_ns, lat, lon, alt AMSL
        self._euler_rad: tuple[float, float, float] = (math.nan, math.nan, math.nan)
        self._armed = False
        self._mode = "UNKNOWN"
        self._mode_t_ns = 0
        self._in_air = False
        self._landed_state = "UNKNOWN"
        self._health: dict[str, bool] = {}
        self._connected = False
        self._last_rx_ns = 0  # newest message of any kind
        self._valid_rx_ns = 0  # newest telemetry message that passed the sanitiser
        self._pos_rx_ns = 0  # newest accepted position sample (0 = none yet)
        self._hb_rx_ns = 0  # newest HEARTBEAT (MAVSDK reports mode and armed once per HEARTBEAT)
        self._reject_report_ns = 0  # time of the last "telemetry_rejected" event
        self._alive_ns = 0  # newest sign of life of this process (watchdog tick or fault() call)
        self._blackouts: deque[tuple[int, int]] = deque(maxlen=512)  # own stalls (start, end)
        self._rejects_unreported = 0

        # setpoint / offboard state
        self._offboard_active = False  # we are in offboard and want to stay there
        self._offboard_lost: str | None = None
        self._accel_sent_ns = 0  # time of the last acceleration setpoint (0 = none pending)
        self._events: list[str] = []
        self.counters: dict[str, int] = {
            "accel_setpoints": 0,
            "velocity_setpoints": 0,
            "stale_replaced": 0,
            "setpoint_errors": 0,
        }
        self._sanitiser = TelemetrySanitiser(plausibility or Plausibility(), self.counters)
        self._offset = OffsetEstimator(_OFFSET_ALPHA, _OFFSET_RESEED_M, counters=self.counters)
        self._watchdog: threading.Thread | None = None
        self._stop = threading.Event()

    # ------------------------------------------------------------------ helpers

    async def _call(self, what: str, fn: Callable[[], T], timeout_s: float | None = None) -> T:
        """Run a blocking MAVSDK call in the link's pool, bounded; errors become LinkError."""
        if self._closed:
            raise LinkError(f"{what}: link is closed")
        loop = asyncio.get_running_loop()
        bound = self.command_timeout_s if timeout_s is None else timeout_s
        try:
            return await asyncio.wait_for(loop.run_in_executor(self._pool, fn), bound)
        except TimeoutError as e:
            raise LinkError(f"{what}: no answer from the vehicle within {bound:.1f} s") from e
        except LinkError:
            raise
        except Exception as e:  # MAVSDK ActionError / OffboardError / TelemetryError
            raise LinkError(f"{what}: {_describe(e)}") from e

    def _event(self, name: str) -> None:
        with self._lock:
            self._events.append(name)

    def _rx(self, valid: bool = True) -> int:
        t = time.monotonic_ns()
        self._last_rx_ns = t
        if valid:
            self._valid_rx_ns = t
        return t

    def _rejected(self, t_ns: int, stream: str, reason: str) -> None:
        """Count-and-skip bookkeeping of a rejected sample (under self._lock): one link event
        per burst (at most one per ``_REJECT_REPORT_S``), counters already bumped."""
        self._rejects_unreported += 1
        if self._reject_report_ns and t_ns - self._reject_report_ns < _REJECT_REPORT_S * 1e9:
            return
        n, self._rejects_unreported = self._rejects_unreported, 0
        self._reject_report_ns = t_ns
        total = self.counters["telemetry_rejected"]
        self._events.append(
            f"telemetry_rejected: {stream} sample skipped ({reason}); {n} since the last report, "
            f"{total} in all"
        )

    def _require(self, what: str) -> None:
        if self._offboard is None:
            raise LinkError(f"{what}: not connected (call connect() first)")

    async def _wait_for(self, what: str, cond: Callable[[], bool], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise LinkError(f"{what}: not reached within {timeout_s:.1f} s")
            await asyncio.sleep(0.02)

    # ------------------------------------------------------------------ connect

    async def connect(self, timeout_s: float = 30.0) -> None:
        """Listen on the URL, wait (bounded) for an autopilot HEARTBEAT, start telemetry."""
        from mavsdk import ComponentType, Configuration
        from mavsdk.asyncio import Mavsdk

        if self._mavsdk is not None:
            raise LinkError("connect: already connected")
        route_mavsdk_logs()
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(cfg)
        try:
            await asyncio.wait_for(self._mavsdk.add_any_connection(self.url), 5.0)
        except Exception as e:
            raise LinkError(f"connect: cannot open {self.url}: {_describe(e)}") from e
        try:
            system = await asyncio.wait_for(
                self._mavsdk.first_autopilot(timeout_s=timeout_s), timeout_s + 2.0
            )
        except TimeoutError:
            system = None
        if system is None:
            raise LinkError(
                f"connect: no autopilot HEARTBEAT on {self.url} within {timeout_s:.1f} s"
            )
        self._system = system
        ap = await system.autopilot_type()
        found = "ardupilot" if ap.name == "ARDUPILOT" else "px4"
        if self._requested_autopilot not in ("auto", found):
            raise LinkError(
                f"connect: vehicle on {self.url} is {found} (HEARTBEAT autopilot field), "
                f"but autopilot={self._requested_autopilot!r} was requested"
            )
        self.autopilot = found
        self._connected = True
        self._last_rx_ns = self._valid_rx_ns = self._hb_rx_ns = time.monotonic_ns()
        await self._call("connect: plugins", self._make_plugins, 5.0)
        await self._request_streams()
        self._watchdog = threading.Thread(
            target=self._watchdog_run, name="mavsdk-link-watchdog", daemon=True
        )
        self._watchdog.start()

    def _make_plugins(self) -> None:
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry as MTelemetry

        raw = self._system._system
        self._telem = MTelemetry(raw)
        self._action = Action(raw)
        self._offboard = Offboard(raw)
        t = self._telem
        t.subscribe_position_velocity_ned(self._on_local)
        t.subscribe_position(self._on_global)
        t.subscribe_attitude_euler(self._on_euler)
        t.subscribe_armed(self._on_armed)
        t.subscribe_flight_mode(self._on_mode)
        t.subscribe_in_air(self._on_in_air)
        t.subscribe_landed_state(self._on_landed)
        t.subscribe_health(self._on_health)
        raw.subscribe_is_connected(self._on_connected)

    async def _request_streams(self) -> None:
        """Ask for the telemetry the companion uses, at the rate it needs (SET_MESSAGE_INTERVAL
        per message; ArduPilot streams almost nothing until asked, PX4's onboard profile sends
        more than needed). The 50 Hz local position feeds the control loop; the global position
        only refines the slowly varying local->mission offset (5 Hz); the attitude only gives
        the yaw held in velocity setpoints (5 Hz, the quaternion stream 1 Hz). On a 2-core SITL
        host every message costs CPU on both ends (emulator, MAVSDK parser, Python callback)."""
        t = self._telem
        for name, fn, hz in (
            ("position_velocity_ned", t.set_rate_position_velocity_ned, 50.0),
            ("position", t.set_rate_position, 5.0),
            ("attitude_euler", t.set_rate_attitude_euler, 5.0),
            ("attitude_quaternion", t.set_rate_attitude_quaternion, 1.0),
            ("in_air", t.set_rate_in_air, 5.0),
            ("landed_state", t.set_rate_landed_state, 5.0),
            ("health", t.set_rate_health, 5.0),
        ):
            if self.autopilot == "px4" and name in ("in_air", "landed_state", "health"):
                continue  # PX4's defaults for these are already at or below these rates
            try:
                await self._call(f"set_rate_{name}", lambda fn=fn, hz=hz: fn(hz), 3.0)
            except LinkError as e:
                self._event(f"stream_request_failed: {e}")

    # ------------------------------------------------------------------ callbacks (MAVSDK thread)

    def _on_local(self, pv: Any, _ud: Any = None) -> None:
        t = self._rx(valid=False)
        p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m], dtype=float)
        v = np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s],
                     dtype=float)
        with self._lock:
            why = self._sanitiser.check_local(t, p, v)
            if why is not None:
                self._rejected(t, "LOCAL_POSITION_NED", why)
                return
            self._local = (t, p, v)
            self._valid_rx_ns = self._pos_rx_ns = t

    def _on_global(self, pos: Any, _ud: Any = None) -> None:
        t = self._rx(valid=False)
        lat, lon, alt = pos.latitude_deg, pos.longitude_deg, pos.absolute_altitude_m
        finite = all(math.isfinite(x) for x in (lat, lon, alt))
        g_enu = geodetic_to_enu(lat, lon, alt, self.origin) if finite else None
        with self._lock:
            why = self._sanitiser.check_global(t, lat, lon, alt, g_enu)
            if why is not None or g_enu is None:
                self._rejected(t, "GLOBAL_POSITION_INT", why or "nonfinite")
                return
            self._global = (t, lat, lon, alt)
            self._valid_rx_ns = self._pos_rx_ns = t
            if self._local is None:
                return
            tl, p_ned, v_ned = self._local
            dt = (t - tl) * 1e-9
            if abs(dt) > _MAX_PAIR_SKEW_S:
                return
            local_enu = ned_to_enu(p_ned) + ned_to_enu(v_ned) * dt
            self._offset.update(g_enu - local_enu)

    def _on_euler(self, e: Any, _ud: Any = None) -> None:
        t = self._rx(valid=False)
        if not all(math.isfinite(x) for x in (e.roll_deg, e.pitch_deg, e.yaw_deg)):
            with self._lock:
                self._sanitiser.counters["telemetry_rejected"] += 1
                self._sanitiser.counters["rejected_nonfinite"] += 1
                self._rejected(t, "ATTITUDE", "nonfinite")
            return
        self._valid_rx_ns = t
        with self._lock:
            self._euler_rad = (
                math.radians(e.roll_deg),
                math.radians(e.pitch_deg),
                math.radians(e.yaw_deg),
            )

    def _on_armed(self, armed: bool, _ud: Any = None) -> None:
        self._hb_rx_ns = self._rx()
        with self._lock:
            self._armed = bool(armed)

    def _on_mode(self, mode: Any, _ud: Any = None) -> None:
        t = self._hb_rx_ns = self._rx()
        name = getattr(mode, "name", str(mode))
        with self._lock:
            self._mode = name
            self._mode_t_ns = t
            if self._offboard_active and name != "OFFBOARD":
                self._offboard_active = False
                self._accel_sent_ns = 0
                self._offboard_lost = f"offboard_lost: the autopilot switched to {name}"
                self._events.append("offboard_lost")

    def _on_in_air(self, in_air: bool, _ud: Any = None) -> None:
        self._rx()
        with self._lock:
            self._in_air = bool(in_air)

    def _on_landed(self, state: Any, _ud: Any = None) -> None:
        self._rx()
        with self._lock:
            self._landed_state = getattr(state, "name", str(state))

    def _on_health(self, h: Any, _ud: Any = None) -> None:
        self._rx()
        flags = {
            "gyrometer": bool(h.is_gyrometer_calibration_ok),
            "accelerometer": bool(h.is_accelerometer_calibration_ok),
            "magnetometer": bool(h.is_magnetometer_calibration_ok),
            "local_position": bool(h.is_local_position_ok),
            "global_position": bool(h.is_global_position_ok),
            "home_position": bool(h.is_home_position_ok),
            "armable": bool(h.is_armable),
        }
        with self._lock:
            self._health = flags

    def _on_connected(self, connected: bool, _ud: Any = None) -> None:
        with self._lock:
            was = self._connected
            self._connected = bool(connected)
            if was and not connected:  # MAVSDK: 3 s without HEARTBEAT; fault() decides
                self._events.append("heartbeat_timeout")

    # ------------------------------------------------------------------ state

    def telemetry(self) -> Telemetry | None:
        """Latest state in the mission frame, or None before the first position sample."""
        with self._lock:
            local, glob, off = self._local, self._global, self._offset.value
            euler, health = self._euler_rad, dict(self._health)
            armed, mode, in_air, landed = self._armed, self._mode, self._in_air, self._landed_state
            last_rx = self._last_rx_ns
        if local is not None and off is not None:
            t_ns = local[0]
            pos = ned_to_enu(local[1]) + off
            vel = ned_to_enu(local[2])
        elif glob is not None:
            t_ns = glob[0]
            pos = geodetic_to_enu(glob[1], glob[2], glob[3], self.origin)
            vel = ned_to_enu(local[2]) if local is not None else np.full(3, np.nan)
        else:
            return None
        geo = (glob[1], glob[2], glob[3]) if glob is not None else (math.nan,) * 3
        lpos, gpos, armable = (
            health.get("local_position", False),
            health.get("global_position", False),
            health.get("armable", False),
        )
        return Telemetry(
            t_ns=t_ns,
            pos_enu_m=pos,
            vel_enu_mps=vel,
            attitude_rad=euler,
            armed=armed,
            flight_mode=mode,
            in_air=in_air,
            landed=(landed == "ON_GROUND") or (landed == "UNKNOWN" and not in_air),
            health_ok=lpos and gpos and armable,
            offboard=(mode == "OFFBOARD"),
            geodetic=geo,
            yaw_enu_rad=yaw_ned_to_enu(euler[2]) if math.isfinite(euler[2]) else math.nan,
            local_position_ok=lpos,
            global_position_ok=gpos,
            armable=armable,
            last_rx_ns=last_rx,
            health_flags=health,
        )

    def fault(self) -> str | None:
        """None if healthy, else ``"link_lost: ..."`` or ``"offboard_lost: ..."``.

        Link loss clears itself when telemetry returns; offboard loss is latched until the
        agent calls ``hold()``, ``land()`` or ``start_offboard()``."""
        if self._system is None:
            return None
        now = time.monotonic_ns()
        self._note_alive(now)
        lost = self._link_lost(now)
        return lost if lost is not None else self._offboard_lost

    def _link_lost(self, now_ns: int) -> str | None:
        """The link-loss rule (false-alarm and detection bounds: see ``_BLIND_FACTOR``'s and
        ``_OWN_GAP_S``'s comment).

        Lost if (a) neither a valid telemetry message nor a HEARTBEAT arrived for the bound
        (``link_timeout_s`` once offboard was started, ``preflight_link_timeout_s`` before): the
        link is dead; or (b) a position was accepted once but none for ``_BLIND_FACTOR`` times
        the bound (the companion is blind: stream stopped, or every sample rejected). Silence
        is counted on this process's running time: its own stalls (gaps above ``_OWN_GAP_S``
        between signs of life, :meth:`_note_alive`) count only ``_OWN_GAP_S`` each."""
        bound = self.link_timeout_s if self._ever_offboard else self.preflight_link_timeout_s
        tel = self._silence_s(self._valid_rx_ns, now_ns)
        hb = self._silence_s(self._hb_rx_ns, now_ns)
        if tel > bound and hb > bound:
            return (
                f"link_lost: no valid telemetry for {tel:.1f} s and no HEARTBEAT for {hb:.1f} s"
                + self._stall_note(min(self._valid_rx_ns, self._hb_rx_ns), now_ns)
            )
        if self._pos_rx_ns:
            pos = self._silence_s(self._pos_rx_ns, now_ns)
            if pos > _BLIND_FACTOR * bound:
                return (
                    f"link_lost: no valid position telemetry for {pos:.1f} s"
                    + self._stall_note(self._pos_rx_ns, now_ns)
                )
        return None

    def _note_alive(self, now_ns: int) -> None:
        """Record a sign of life of this process at ``now_ns`` (monotonic ns): the watchdog
        thread's tick or a ``fault()`` call. A gap above ``_OWN_GAP_S`` since the previous one
        is this process's own stall: everything after its first ``_OWN_GAP_S`` is kept as a
        blackout that ``_silence_s`` does not count."""
        with self._lock:
            prev = self._alive_ns
            if now_ns <= prev:
                return
            self._alive_ns = now_ns
            if prev and now_ns - prev > _OWN_GAP_NS:
                self._blackouts.append((prev + _OWN_GAP_NS, now_ns))
            horizon = now_ns - int(_BLACKOUT_KEEP_S * 1e9)
            while self._blackouts and self._blackouts[0][1] < horizon:
                self._blackouts.popleft()

    def _blackout_s(self, since_ns: int, now_ns: int) -> float:
        """Seconds of this process's own stalls (beyond their first ``_OWN_GAP_S``) within
        [since_ns, now_ns]."""
        with self._lock:
            spans = list(self._blackouts)
        ns = sum(max(0, min(b, now_ns) - max(a, since_ns)) for a, b in spans)
        return ns * 1e-9

    def _silence_s(self, rx_ns: int, now_ns: int) -> float:
        """Silence since ``rx_ns`` in s, counted only while this process was running."""
        return (now_ns - rx_ns) * 1e-9 - self._blackout_s(rx_ns, now_ns)

    def _stall_note(self, since_ns: int, now_ns: int) -> str:
        """``" (own stalls X s not counted)"`` for a loss message, or ``""`` if none."""
        b = self._blackout_s(since_ns, now_ns)
        return f" (own stalls {b:.1f} s not counted)" if b >= 0.05 else ""

    def events(self) -> list[str]:
        """Drain the link's events since the last call."""
        with self._lock:
            ev, self._events = self._events, []
        return ev

    # ------------------------------------------------------------------ commands

    async def wait_healthy(self, timeout_s: float = 30.0) -> None:
        """Wait until a position is known and local/global position are ok and armable."""
        self._require("wait_healthy")

        def ok() -> bool:
            t = self.telemetry()
            return t is not None and t.health_ok and np.all(np.isfinite(t.pos_enu_m))

        try:
            await self._wait_for("wait_healthy", ok, timeout_s)
        except LinkError as e:
            with self._lock:
                bad = [k for k, v in self._health.items() if not v] or ["no health report"]
                nopos = self._global is None
            extra = ", no position received" if nopos else ""
            raise LinkError(f"{e}; failing: {', '.join(bad)}{extra}") from None

    async def arm(self) -> None:
        """Arm and confirm the armed flag in the HEARTBEAT (bounded)."""
        self._require("arm")
        await self._call("arm: refused by the autopilot", self._action.arm)
        await self._wait_for("arm: armed flag in HEARTBEAT", lambda: self._armed, 3.0)

    async def disarm(self) -> None:
        """Disarm (only accepted on the ground)."""
        self._require("disarm")
        await self._call("disarm", self._action.disarm)

    async def takeoff(self, alt_m: float) -> None:
        """Autopilot takeoff to ``alt_m`` m above home; returns once accepted (not reached)."""
        self._require("takeoff")
        if not (math.isfinite(alt_m) and 0.5 <= alt_m <= 100.0):
            raise LinkError(f"takeoff: altitude {alt_m!r} m outside 0.5..100 m")
        await self._call(
            "takeoff: set takeoff altitude", lambda: self._action.set_takeoff_altitude(alt_m)
        )
        await self._call("takeoff: refused by the autopilot", self._action.takeoff)

    def _yaw_deg(self) -> float:
        with self._lock:
            yaw = self._euler_rad[2]
        return math.degrees(yaw) if math.isfinite(yaw) else 0.0

    async def start_offboard(self) -> None:
        """Zero-velocity setpoint first, then offboard/GUIDED; confirm the mode within ~2.5 s."""
        from mavsdk.plugins.offboard import VelocityNedYaw

        self._require("start_offboard")
        if self.fault() and self.fault().startswith("link_lost"):  # type: ignore[union-attr]
            raise LinkLost(f"start_offboard: {self.fault()}")
        self._offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, self._yaw_deg()))
        await asyncio.sleep(0.1)  # let the 20 Hz stream reach the autopilot
        last: Exception | None = None
        for attempt in range(3):
            try:
                await self._call("start_offboard: refused by the autopilot", self._offboard.start)
                break
            except LinkError as e:
                last = e
                await asyncio.sleep(0.3 * (attempt + 1))
        else:
            raise LinkError(str(last))
        await self._wait_for(
            "start_offboard: OFFBOARD mode in HEARTBEAT", lambda: self._mode == "OFFBOARD", 2.5
        )
        with self._lock:
            self._offboard_lost = None
            self._offboard_active = True
            self._accel_sent_ns = 0
            self._ever_offboard = True

    def _check_can_command(self, what: str) -> None:
        self._require(what)
        f = self.fault()
        if f is not None and f.startswith("link_lost"):
            raise LinkLost(f"{what}: {f}")
        if self._offboard_lost is not None:
            raise OffboardLost(f"{what}: {self._offboard_lost}")
        if not self._offboard_active:
            raise LinkError(f"{what}: offboard not active (call start_offboard() first)")

    async def set_acceleration_enu(self, a_enu_mps2: Any) -> None:
        """Send an ENU acceleration (m/s^2), LOCAL_NED accel-only (type mask 3135)."""
        from mavsdk.plugins.offboard import AccelerationNed

        self._check_can_command("set_acceleration_enu")
        a = enu_to_ned(a_enu_mps2)
        if not np.all(np.isfinite(a)):
            raise LinkError(f"set_acceleration_enu: non-finite acceleration {a_enu_mps2!r}")
        try:
            self._offboard.set_acceleration_ned(AccelerationNed(*(float(x) for x in a)))
        except Exception as e:
            self.counters["setpoint_errors"] += 1
            raise LinkError(f"set_acceleration_enu: {_describe(e)}") from e
        with self._lock:
            self._accel_sent_ns = time.monotonic_ns()
        self.counters["accel_setpoints"] += 1

    async def set_velocity_enu(self, v_enu_mps: Any) -> None:
        """Send an ENU velocity setpoint (m/s), LOCAL_NED, yaw held at the current heading."""
        self._check_can_command("set_velocity_enu")
        self._send_velocity(enu_to_ned(v_enu_mps))
        self.counters["velocity_setpoints"] += 1

    def _send_velocity(self, v_ned: np.ndarray) -> None:
        from mavsdk.plugins.offboard import VelocityNedYaw

        if not np.all(np.isfinite(v_ned)):
            raise LinkError(f"set_velocity_enu: non-finite velocity {v_ned!r}")
        with self._lock:
            self._accel_sent_ns = 0
        try:
            sp = VelocityNedYaw(*(float(x) for x in v_ned), self._yaw_deg())
            self._offboard.set_velocity_ned(sp)
        except Exception as e:
            self.counters["setpoint_errors"] += 1
            raise LinkError(f"set_velocity: {_describe(e)}") from e

    async def neutralise(self) -> None:
        """Replace whatever MAVSDK is re-sending by zero velocity (brake and hold; offboard kept).

        Safe to call any time after connect; a no-op on the wire if offboard is not active."""
        self._require("neutralise")
        if self._offboard_active:
            self._send_velocity(np.zeros(3))

    async def hold(self) -> None:
        """Leave offboard into Hold (PX4) / LOITER (ArduPilot) and confirm the mode."""
        self._require("hold")
        was = self._offboard_active
        with self._lock:
            self._offboard_active = False
            self._offboard_lost = None
            self._accel_sent_ns = 0
        if was:
            self._send_velocity(np.zeros(3))
            await self._call("hold: offboard stop refused", self._offboard.stop)
        else:
            await self._call("hold: refused by the autopilot", self._action.hold)
        await self._wait_for("hold: HOLD mode in HEARTBEAT", lambda: self._mode == "HOLD", 2.5)

    async def land(self) -> None:
        """Zero the setpoint, then the autopilot's land mode (MAVSDK's offboard stream stops by
        its watchdog once the HEARTBEAT shows LAND)."""
        self._require("land")
        if self._offboard_active:
            self._send_velocity(np.zeros(3))
        with self._lock:
            self._offboard_active = False
            self._offboard_lost = None
            self._accel_sent_ns = 0
        await self._call("land: refused by the autopilot", self._action.land)

    async def wait_landed_disarmed(self, timeout_s: float = 60.0) -> None:
        """Wait until on the ground and disarmed (bounded)."""
        self._require("wait_landed_disarmed")

        def done() -> bool:
            t = self.telemetry()
            return t is not None and t.landed and not t.armed

        await self._wait_for("wait_landed_disarmed", done, timeout_s)

    # ------------------------------------------------------------------ watchdog thread

    def _watchdog_run(self) -> None:
        stale_ns = int(self.stale_setpoint_s * 1e9)
        while not self._stop.wait(0.02):
            self._note_alive(time.monotonic_ns())
            with self._lock:
                sent = self._accel_sent_ns
                active = self._offboard_active
            if not active or sent == 0 or time.monotonic_ns() - sent < stale_ns:
                continue
            try:
                self._send_velocity(np.zeros(3))
            except Exception:  # noqa: BLE001 - the watchdog must never die
                continue
            self.counters["stale_replaced"] += 1
            self._event("stale_setpoint")

    # ------------------------------------------------------------------ close

    async def close(self) -> None:
        """Stop the watchdog, drop the plugins and the MAVSDK instance (bounded, idempotent)."""
        if self._closed:
            return
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)

        def teardown() -> None:
            for p in (self._offboard, self._action, self._telem):
                if p is not None:
                    try:
                        p.destroy()
                    except Exception:  # noqa: BLE001
                        pass
            if self._mavsdk is not None:
                self._mavsdk.destroy()

        loop = asyncio.get_running_loop()
        try:
            await asyncio.wait_for(loop.run_in_executor(self._pool, teardown), 5.0)
        except Exception:  # noqa: BLE001 - closing must not raise
            pass
        self._closed = True
        self._offboard = self._action = self._telem = None
        self._pool.shutdown(wait=False, cancel_futures=True)


def _describe(e: BaseException) -> str:
    """Short reason from a MAVSDK error (its result name) or any exception."""
    result = getattr(e, "result", None)
    if result is not None:
        return getattr(result, "name", str(result))
    return f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
