"""One emulated vehicle (airframe + autopilot + MAVLink endpoint) and the real-time loop.

:class:`EmulatedVehicle` wires the physics (:class:`sim_bridge.airframe.Airframe`, local ENU
from home), the mode machine (:class:`sim_bridge.autopilot.Autopilot`, local NED) and the
endpoint (:class:`sim_bridge.endpoint.Endpoint`). Between them sits the state estimate
(:mod:`flightmodel.estimate`): the autopilot's loops and every position/velocity the endpoint
reports see truth + the estimate error, as on a real autopilot (its loops act on its EKF), so
with an error model on the true vehicle wanders in hover; the truth goes to the optional truth
log (:mod:`sim_bridge.truth`). The endpoint is sans-I/O; the vehicle's transports
(:mod:`sim_bridge.transport`: UDP at PX4 SITL's ports, optionally a serial device) move its
bytes. :class:`RealTimeLoop` steps any number of vehicles on one fixed tick (250 Hz by default)
against the wall clock, waiting on their transports between ticks so commands are handled as
they arrive.

Real-time policy: each vehicle has its own clock that starts at 0 when the loop starts and
advances by exactly one tick per step. When the process falls behind, the loop runs ticks back
to back to catch up; if the backlog exceeds ``max_lag_s`` (0.1 s by default) it skips ahead:
the clock jumps to within one tick of wall time and the skipped interval is not integrated
(the vehicle's motion freezes for that long). So the vehicle clock never lags wall time by
more than ``max_lag_s`` plus one tick; each skip is counted in :attr:`LoopStats.overruns` and
the time lost in :attr:`LoopStats.skipped_s`.
"""

from __future__ import annotations

import math
import selectors
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightmodel.estimate import EstimateBatch, derive_seed, estimate_params
from sim_bridge.airframe import Airframe
from sim_bridge.airframe_batch import step_airframes
from sim_bridge.autopilot import Autopilot, VehicleState
from sim_bridge.endpoint import GCS_TARGET_DEFAULT, Endpoint, Kinematics, default_links
from sim_bridge.faults import FaultSpec, FaultyTransport
from sim_bridge.params import ParamTable
from sim_bridge.transport import (
    SerialTransport,
    Transport,
    UdpTransport,
    open_udp,
    parse_serial_url,
    serial_link,
)
from sim_bridge.truth import TruthLog

DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL default home (lat deg, lon deg, m AMSL)
TICK_HZ = 250.0
WAKE_PER_TICK_FROM = 8  # RealTimeLoop: a loop of this many vehicles wakes once per tick
ESTIMATE_HZ = 50.0  # the estimate error advances at this rate (as in the flight-model simulator)
TIMING_CHOICES = ("auto", "real", "fast")


def resolve_timing(timing: str, response: str) -> str:
    """"real" or "fast" for a ``timing`` choice: "auto" is fast for the ``ideal`` response and
    real for every other (realistic, per-autopilot) response. ValueError on an unknown one."""
    if timing not in TIMING_CHOICES:
        raise ValueError(f"unknown timing {timing!r}; use auto, real or fast")
    if timing == "auto":
        return "fast" if response == "ideal" else "real"
    return timing


class EmulatedVehicle:
    """Airframe + autopilot + endpoint of emulator instance ``instance`` (sysid instance+1)."""

    def __init__(
        self,
        instance: int,
        autopilot: str = "px4",
        home: tuple[float, float, float] = DEFAULT_HOME,
        response: str = "ideal",
        gcs_port: int = GCS_TARGET_DEFAULT,
        api_target_port: int | None = None,
        api_bind_port: int | None = None,
        gcs_bind_port: int | None = None,
        response_bias_enu: tuple[float, float, float] | None = None,
        estimate: str = "auto",
        seed: int = 0,
        truth_log: str | Path | None = None,
        timing: str = "fast",
        serial: str | None = None,
        udp: bool = True,
        signing_key: bytes | None = None,
        faults: FaultSpec | None = None,
    ) -> None:
        """Create and bind the vehicle (raises OSError when a port is taken, the serial device
        or the truth log cannot be opened, ValueError on bad arguments). ``response``: a name of
        :data:`flightmodel.response.RESPONSES` ("realistic" follows ``autopilot``);
        ``response_bias_enu``: the realisation bias [m/s^2 ENU], None = the response's draw for
        this instance in a run seeded ``seed``.

        ``estimate``: the estimate-error model (:func:`flightmodel.estimate.estimate_params`;
        ``auto`` = none with the ideal response, the flavour's EKF otherwise); its noise key
        is ``derive_seed(seed, instance)``. ``truth_log``: JSON-lines ground-truth file.
        ``timing``: "real", "fast" or "auto" (:func:`resolve_timing`). ``serial``: also serve
        MAVLink on a serial device, ``serial:///dev/ttyX:BAUD``
        (:func:`sim_bridge.transport.parse_serial_url`). ``udp``: False binds no UDP port (the
        endpoint's UDP links then queue their frames for the caller: an in-memory vehicle).
        ``signing_key``: 32 bytes: MAVLink 2 signing on every link (:mod:`sim_bridge.signing`;
        the signing timestamp follows the wall clock from now)."""
        if instance < 0:
            raise ValueError("instance must be >= 0")
        timing = resolve_timing(timing, response)
        self.timing = timing
        self.instance = instance
        self.sysid = instance + 1
        self.estimate_params = estimate_params(estimate, autopilot, response)
        self.estimator = EstimateBatch(self.estimate_params, (),
                                       keys=derive_seed(seed, instance))
        self._est_on = self.estimate_params.enabled  # (a property: any() over its constants)
        self._est_dt = 1.0 / ESTIMATE_HZ
        self._next_est_s = self._est_dt
        self._err6 = (*self.estimator.pos_err_m.tolist(), *self.estimator.vel_err_mps.tolist())
        self.params = ParamTable.for_autopilot(autopilot, self.sysid)
        self.airframe = Airframe(response=response, autopilot=autopilot,
                                 bias_enu_mps2=response_bias_enu, bias_key=instance,
                                 bias_seed=seed)
        self.autopilot = Autopilot(autopilot, self.params, home_alt_amsl_m=home[2],
                                   timing=timing)
        links = default_links(instance, gcs_port, api_target_port)
        serial_dev = parse_serial_url(serial) if serial is not None else None
        if serial_dev is not None:
            links.append(serial_link(serial_dev[0]))
        self.endpoint = Endpoint(instance, self.autopilot, self.params, home, links,
                                 signing_key=signing_key, wall_at_zero_s=time.time())
        self.transports: list[Transport] = []
        self.truth: TruthLog | None = None
        try:
            if udp:
                self.transports.extend(open_udp(self.endpoint, instance, api_bind_port,
                                                gcs_bind_port))
                if faults is not None and faults.any:
                    self.transports = [
                        FaultyTransport(t, self.endpoint, faults, lambda: self.now_s,
                                        seed=int(derive_seed(seed, instance)))
                        if isinstance(t, UdpTransport) and t.link.name == "api" else t
                        for t in self.transports]
            if serial_dev is not None:
                self.transports.append(SerialTransport(self.endpoint.link("serial"),
                                                       *serial_dev))
            if truth_log is not None:
                self.truth = TruthLog(truth_log, {
                    "instance": instance, "sysid": self.sysid, "autopilot": autopilot,
                    "response": response, "estimate": self.estimate_params.name,
                    "seed": int(seed), "home": [float(h) for h in home]})
        except OSError:
            for t in self.transports:
                t.close()
            raise
        self._weight_n = self.airframe.params.weight_n
        self.now_s = 0.0

    @property
    def sockets(self) -> list[Transport]:
        """The vehicle's transports (each has ``fileno()``: what to wait on)."""
        return self.transports

    def true_enu(self) -> tuple[np.ndarray, np.ndarray]:
        """True (position, velocity) ENU m, m/s from home."""
        st = self.airframe.state
        return np.array(st[0:3]), np.array(st[3:6])

    def _estimate6(self) -> tuple[float, ...]:
        """Estimated (x, y, z, vx, vy, vz) ENU from home as floats (hot path: plain floats)."""
        st = self.airframe.state
        if not self._est_on:
            return tuple(st[0:6])
        e = self._err6
        return (st[0] + e[0], st[1] + e[1], st[2] + e[2], st[3] + e[3], st[4] + e[4],
                st[5] + e[5])

    def estimate_enu(self) -> tuple[np.ndarray, np.ndarray]:
        """The autopilot's estimate (position, velocity) ENU m, m/s from home: truth + error."""
        e = self._estimate6()
        return np.array(e[0:3]), np.array(e[3:6])

    def state_ned(self) -> VehicleState:
        """The vehicle's state as the autopilot sees it (its estimate, local NED from home;
        attitude and on-ground contact are the truth)."""
        af = self.airframe
        x, y, z, vx, vy, vz = self._estimate6()
        att = af.attitude_ned()
        return VehicleState(np.array([y, x, -z]), np.array([vy, vx, -vz]), att[2],
                            af.on_ground, att)

    def kinematics(self) -> Kinematics:
        """Telemetry snapshot for the endpoint (NED, FRD): position and velocity are the
        estimate."""
        af = self.airframe
        x, y, z, vx, vy, vz = self._estimate6()
        throttle = int(min(100.0, 50.0 * af.thrust_n / self._weight_n))
        return Kinematics((y, x, -z), (vy, vx, -vz), af.attitude_ned(), af.quaternion_ned(),
                          af.angular_velocity_frd(), throttle)

    def tick(self, now_s: float, dt_s: float) -> None:
        """Run the autopilot at ``now_s`` and integrate the airframe over ``dt_s`` seconds
        (the estimate error advances every 1 / ESTIMATE_HZ of vehicle time)."""
        c = self.control(now_s)
        self.airframe.step(dt_s, c[0:3], c[3], c[4], c[5])

    def control(self, now_s: float) -> tuple[float, float, float, float, bool, bool]:
        """The autopilot's part of :meth:`tick` at ``now_s``: the airframe command for this
        tick, (ax, ay, az ENU m/s^2, yaw ENU rad, motors_on, shaped) (see
        :func:`sim_bridge.airframe_batch.step_airframes`, which steps many vehicles at once)."""
        self.now_s = now_s
        if self._est_on:
            while now_s >= self._next_est_s:
                self.estimator.advance(self._est_dt)
                self._err6 = (*self.estimator.pos_err_m.tolist(),
                              *self.estimator.vel_err_mps.tolist())
                self._next_est_s += self._est_dt
                if now_s - self._next_est_s > 1.0:  # clock skipped ahead: resynchronise
                    self._next_est_s = now_s
        out = self.autopilot.update(now_s, self.state_ned())
        a = out.accel_ned_mps2
        return (float(a[1]), float(a[0]), float(-a[2]), 0.5 * math.pi - out.yaw_ned_rad,
                out.motors_on, out.shaped)

    def service(self, now_s: float) -> None:
        """Send the telemetry, heartbeats and events due at ``now_s``; log the truth."""
        self.endpoint.service(now_s, self.kinematics)
        self.flush()
        if self.truth is not None and self.truth.due(now_s):
            ap = self.autopilot
            self.truth.write(now_s, *self.true_enu(), *self.estimate_enu(),
                             status={"armed": bool(ap.armed), "mode": ap.mode_name(),
                                     "landed": bool(ap.landed())})

    def receive(self, transport: Transport, now_s: float) -> None:
        """Handle what is waiting on ``transport`` and send the replies at once."""
        transport.receive(self.endpoint, now_s)
        self.flush()

    def flush(self) -> None:
        """Write every link's queued frames through its transport."""
        for t in self.transports:
            t.flush()

    def close(self) -> None:
        """Close the transports and the truth log."""
        for t in self.transports:
            t.close()
        if self.truth is not None:
            self.truth.close()


@dataclass
class LoopStats:
    """Real-time statistics of a :class:`RealTimeLoop` run."""

    ticks: int = 0
    overruns: int = 0  # times the loop skipped ahead
    skipped_s: float = 0.0  # simulated time dropped by those skips
    max_lag_s: float = 0.0  # largest lag of a tick behind its wall-clock time
    late_ticks: int = 0  # ticks that started more than one tick period late
    late_10ms_ticks: int = 0  # ticks that started more than 10 ms late
    wall_s: float = 0.0
    busy_s: float = 0.0  # time spent working (not waiting)


class RealTimeLoop:
    """Step ``vehicles`` together at ``tick_hz`` in real time (see the module docstring)."""

    def __init__(self, vehicles: Sequence[EmulatedVehicle], tick_hz: float = TICK_HZ,
                 max_lag_s: float = 0.1, batch: bool = True,
                 wake_per_tick: bool | None = None) -> None:
        """``batch``: step the airframes together (:func:`sim_bridge.airframe_batch.
        step_airframes`, same result as one by one) when there are several vehicles.
        ``wake_per_tick``: sleep until the next tick and read every socket then (one wake-up
        per tick) instead of waking for each datagram; None = on from WAKE_PER_TICK_FROM
        vehicles. Either way a datagram is handled with the time of the next tick and acts
        from that tick on; per tick only its reply (an ACK) may leave up to one tick later."""
        self.vehicles = list(vehicles)
        self.batch = batch and len(self.vehicles) > 1
        self.wake_per_tick = (len(self.vehicles) >= WAKE_PER_TICK_FROM if wake_per_tick is None
                              else wake_per_tick)
        self._airframes = [v.airframe for v in self.vehicles]
        self.dt = 1.0 / tick_hz
        self.max_lag_s = max_lag_s
        self.stats = LoopStats()
        self.sim_t = 0.0  # the vehicles' clock [s]; continues across run() calls
        self._sel = selectors.DefaultSelector()
        for v in self.vehicles:
            for t in v.transports:
                self._sel.register(t, selectors.EVENT_READ, v)

    def _drain(self, timeout: float, now_s: float) -> None:
        for key, _ in self._sel.select(timeout):
            key.data.receive(key.fileobj, now_s)
            if key.fileobj.closed:  # a serial device hung up: stop waiting on it
                self._sel.unregister(key.fileobj)

    def run(self, should_stop: Callable[[], bool], duration_s: float | None = None) -> LoopStats:
        """Run until ``should_stop()`` is true (checked at least every tick) or for
        ``duration_s`` seconds of wall time; returns the statistics."""
        dt = self.dt
        st = self.stats
        t0 = time.monotonic()
        next_wall = t0
        sim_t = self.sim_t
        end = math.inf if duration_s is None else t0 + duration_s
        busy0 = time.process_time()
        while not should_stop():
            now = time.monotonic()
            if now >= end:
                break
            if now < next_wall:
                if self.wake_per_tick:
                    time.sleep(next_wall - now)
                else:
                    self._drain(next_wall - now, sim_t)
                continue
            lag = now - next_wall
            if lag > st.max_lag_s:
                st.max_lag_s = lag
            if lag > dt:
                st.late_ticks += 1
                if lag > 0.01:
                    st.late_10ms_ticks += 1
            if lag > self.max_lag_s:
                skip = math.floor(lag / dt)
                sim_t += skip * dt
                next_wall += skip * dt
                st.overruns += 1
                st.skipped_s += skip * dt
            if lag > dt or self.wake_per_tick:
                self._drain(0.0, sim_t)  # what arrived since the last tick
            if self.batch:
                step_airframes(self._airframes, [v.control(sim_t) for v in self.vehicles], dt)
            else:
                for v in self.vehicles:
                    v.tick(sim_t, dt)
            sim_t += dt
            next_wall += dt
            st.ticks += 1
            for v in self.vehicles:
                v.service(sim_t)
        self.sim_t = sim_t
        st.wall_s += time.monotonic() - t0
        st.busy_s += time.process_time() - busy0
        return st

    def close(self) -> None:
        """Close the selector and every vehicle's transports."""
        self._sel.close()
        for v in self.vehicles:
            v.close()


def parse_home(text: str) -> tuple[float, float, float]:
    """Parse "LAT,LON,ALT" (deg, deg, m AMSL); ValueError with the reason if invalid."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise ValueError(f"expected LAT,LON,ALT, got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"expected three numbers LAT,LON,ALT, got {text!r}") from None
    if not all(math.isfinite(v) for v in (lat, lon, alt)):
        raise ValueError(f"non-finite value in {text!r}")
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ValueError(f"latitude must be in [-90, 90] and longitude in [-180, 180]: {text!r}")
    if not (-1000.0 <= alt <= 10000.0):
        raise ValueError(f"altitude must be in [-1000, 10000] m: {text!r}")
    return (lat, lon, alt)
