"""The Zenoh mesh of one companion: own state out, watched agents in, liveliness, commands.

Key space (``<p>`` = transport prefix, ``<m>`` = mission name):
``<p>/<m>/agent/<id>/state`` (72-byte state message, every control step),
``<p>/<m>/agent/<id>/state/slow`` (the same messages, at ``far_rate_hz``: see below),
``<p>/<m>/alive/<id>`` (liveliness token),
``<p>/<m>/cmd`` (32-byte version-2 command message: nonce and send time, see
:class:`~companion.mesh.messages.CommandGate`), ``<p>/<m>/agent/<id>/doctor`` (the preflight
queryable, :mod:`companion.mesh.doctor`).

Session topology (see :func:`mesh_config_for`): zenoh >= 1.9 peers do not relay, so in peer mode
each agent connects directly to every agent it watches (agent index i listens on
``tcp/127.0.0.1:(base_port + i)``); in client mode every agent connects to the router(s).

Two rates (``MeshConfig.far_rate_hz`` > 0, ``[transport] far_rate_hz``): every agent publishes
each state on ``.../state`` and, every 1 / far_rate_hz s (a deadline schedule), on
``.../state/slow`` too; a phase change, a change of the CONVERGED bit and every state of a
terminal phase also go on the slow key at once (the phase barrier and the hold logic see them
without the far period's delay). The payload is the same 72-byte version-1 message (same seq),
so the table's ordering rule holds across both keys. A subscriber watches each agent on exactly
one of the two keys: :meth:`Mesh.set_full_rate` picks the full-rate ones (the rule is
:mod:`companion.mesh.selection`); a switch declares the new subscriber before it undeclares the
old one. Publishers only send to sessions that subscribe, so an agent receives k full-rate
streams and N - 1 - k far ones: O(k) deliveries per period instead of O(N). The access control
already allows ``<base>/agent/<i>/**`` to agent i, so the slow key needs no new rule. With
``far_rate_hz`` = 0 there is no slow key and every watched agent is received at the full rate
(the behaviour before).

Receive path: one subscriber per watched agent, on that agent's exact key (full or slow), with a
light callback that decodes and inserts into the locked
:class:`~companion.mesh.table.NeighbourTable` (a struct unpack and a dict update, microseconds).
A callback rather than a polled ``RingChannel(1)`` because every sample must be counted (a ring
would silently overwrite a malformed sample by the next good one), the receive time must be
stamped on arrival, and ages stay correct even when the loop does not poll. The callback's FIFO
(256) sits between Zenoh's RX thread and the Python thread, so the RX thread is never blocked by
a slow consumer. Commands are rare: they go to a polled ``RingChannel`` (never blocks RX, no
extra thread).

Shutdown: :meth:`Mesh.close` undeclares every subscriber explicitly before closing the session
(a live callback subscriber otherwise hangs interpreter exit, zenoh-python #434); it is also
registered to run before Python joins threads at exit. Use :func:`install_signal_handlers` in a
CLI so SIGTERM/SIGINT raise ``SystemExit``/``KeyboardInterrupt`` and ``finally``/``with`` close
the mesh. Never ``fork()`` after a session is open (use the ``spawn`` start method).
"""

from __future__ import annotations

import collections
import json
import os
import signal
import threading
import time
import weakref
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from companion.errors import UserError
from companion.mesh.messages import (
    AgentState,
    Command,
    CommandGate,
    CommandVerdict,
    DecodeError,
    DecodeReason,
    decode_command,
    encode_command,
    encode_state,
    new_nonce,
    parse_command_name,
)
from companion.mesh.security import (
    DEFAULT_OPERATOR,
    TlsIdentity,
    access_control_config,
    agent_name,
    identity_in,
    tls_link_config,
)
from companion.mesh.table import NeighbourTable, PeerView
from companion.status import Health, Phase

_FORBIDDEN_KEY_CHARS = set("/*$?#")
_TERMINAL_PHASES = frozenset({Phase.LANDED, Phase.ABORTED, Phase.FAILSAFE})

#: the own-state publisher's Zenoh ``express`` flag. On (kept): one TCP send per subscriber on
#: the caller's thread; off: ``put()`` hands the sample to Zenoh's transmit thread, which
#: batches it. Measured (docs/benchmarks.md, "Companion loop", `bench_mesh.py --state-express`):
#: off does not make ``put()`` cheaper for the caller (~145 us either way: the binding's cost)
#: and adds latency (p99 5 ms vs 1 ms), so it stays on
STATE_EXPRESS = True


class MeshError(UserError):
    """The Zenoh session could not be opened or used (one line: what failed and the fix)."""


def _check_chunk(value: str, what: str) -> None:
    if not value or any(c in _FORBIDDEN_KEY_CHARS for c in value) or value != value.strip():
        raise ValueError(
            f"{what} {value!r} is not usable in a Zenoh key (empty, spaces at the ends, or one of "
            "'/ * $ ? #')"
        )


@dataclass
class MeshConfig:
    """Zenoh session settings of one companion (or of the operator when ``agent_id`` is 0).

    ``prefix`` may contain '/' (several key chunks); ``mission`` is one key chunk.
    ``listen`` / ``connect``: Zenoh endpoints such as ``tcp/127.0.0.1:7447``.
    ``multicast_interface`` "" = multicast scouting off (tests, SITL); a name (e.g. "wlan0")
    turns multicast scouting with peer autoconnect on, on that interface (field).
    ``lease_ms``: link lease; a frozen peer or dead link is declared gone after about this.
    ``stale_after_ms`` / ``lost_after_ms``: neighbour table classification thresholds.
    ``max_future_ms``: a state whose sender time is further ahead of this host's wall clock is
    dropped (the agents' clocks must agree within it: NTP or GNSS time).
    ``tls``: this node's identity (fleet CA, certificate, key): every link is mutual TLS (only
    ``tls/`` locators are accepted) and the session enforces the fleet's access control on what
    it receives (:func:`companion.mesh.security.access_control_config` over ``acl_ids`` and
    ``operators``). None = plain TCP, no access control.
    ``command_window_ms``: an operator command is acted on only if its sender time is within
    this of the receiver's wall clock, and only once per nonce (:class:`CommandGate`).
    ``far_rate_hz``: rate of the far-rate (slow) state key; 0 = no slow key, every watched
    agent at the full rate (module docstring).
    """

    prefix: str
    mission: str
    agent_id: int
    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast_interface: str = ""
    lease_ms: int = 1000
    stale_after_ms: int = 250
    lost_after_ms: int = 1000
    scouting_delay_ms: int = 50
    timestamping: bool = False
    max_future_ms: int = 2000
    tls: TlsIdentity | None = None
    acl_ids: tuple[int, ...] = ()
    operators: tuple[str, ...] = (DEFAULT_OPERATOR,)
    command_window_ms: int = 5000
    far_rate_hz: float = 0.0

    def __post_init__(self) -> None:
        for chunk in self.prefix.split("/"):
            _check_chunk(chunk, "transport prefix chunk")
        _check_chunk(self.mission, "mission name")
        if self.mode not in ("peer", "client"):
            raise ValueError(f"mode {self.mode!r} must be 'peer' or 'client'")
        if self.agent_id < 0:
            raise ValueError("agent_id must be positive (0 = operator)")
        if self.lease_ms <= 0:
            raise ValueError("lease_ms must be > 0")
        if not 0 < self.stale_after_ms <= self.lost_after_ms:
            raise ValueError("need 0 < stale_after_ms <= lost_after_ms")
        if self.max_future_ms <= 0:
            raise ValueError("max_future_ms must be > 0")
        if self.command_window_ms <= 0:
            raise ValueError("command_window_ms must be > 0")
        if not 0.0 <= self.far_rate_hz <= 1000.0:
            raise ValueError("far_rate_hz must be in [0, 1000] (0 = off)")

    # key expressions
    @property
    def base_key(self) -> str:
        """``<prefix>/<mission>``."""
        return f"{self.prefix}/{self.mission}"

    def state_key(self, agent_id: int) -> str:
        """State key of ``agent_id``."""
        return f"{self.base_key}/agent/{agent_id}/state"

    def slow_state_key(self, agent_id: int) -> str:
        """Far-rate (slow) state key of ``agent_id``: ``.../agent/<id>/state/slow``."""
        return f"{self.base_key}/agent/{agent_id}/state/slow"

    def alive_key(self, agent_id: int) -> str:
        """Liveliness token key of ``agent_id``."""
        return f"{self.base_key}/alive/{agent_id}"

    @property
    def alive_pattern(self) -> str:
        """Key expression matching every agent's liveliness token."""
        return f"{self.base_key}/alive/*"

    @property
    def cmd_key(self) -> str:
        """Operator command key."""
        return f"{self.base_key}/cmd"

    def zenoh_config(self) -> zenoh.Config:
        """The ``zenoh.Config`` for this mesh (JSON5 built from the fields)."""
        scouting: dict[str, Any] = {"delay": self.scouting_delay_ms, "gossip": {"enabled": False}}
        if self.multicast_interface:
            scouting["multicast"] = {
                "enabled": True,
                "interface": self.multicast_interface,
                "ttl": 1,
                "autoconnect": {"peer": ["peer", "router"], "client": ["router"]},
                "listen": {"peer": True, "client": False},
            }
        else:
            scouting["multicast"] = {"enabled": False}
        conf: dict[str, Any] = {
            "mode": self.mode,
            "listen": {"endpoints": list(self.listen)},
            "connect": {"endpoints": list(self.connect)},
            "scouting": scouting,
            "timestamping": {"enabled": bool(self.timestamping)},
            "transport": {"link": {"tx": {"lease": int(self.lease_ms)}}},
        }
        if self.agent_id:
            conf["metadata"] = {"name": f"{self.base_key}/{self.agent_id}"}
        if self.tls is not None:
            conf["transport"]["link"]["tls"] = tls_link_config(self.tls)
            conf["transport"]["link"]["protocols"] = ["tls"]
            conf["access_control"] = access_control_config(
                self.base_key, self.acl_ids, self.operators
            )
        return zenoh.Config.from_json5(json.dumps(conf))


def _peer_endpoint(base_port: int, index: int, scheme: str = "tcp") -> str:
    return f"{scheme}/127.0.0.1:{base_port + index}"


def mesh_identity(
    mission: Any, agent_id: int | None, keys_dir: str | Path | None = None, operator: str = ""
) -> TlsIdentity | None:
    """The TLS identity of agent ``agent_id`` (None/0 = the operator ``operator``) for
    ``mission``, or None when the mesh is plain (``[transport] security = "none"`` and no
    ``keys_dir`` override). ``keys_dir`` (e.g. ``companion run --keys``) overrides the mission's
    ``transport.keys_dir`` and turns TLS on; a relative mission ``keys_dir`` is taken from the
    mission file's folder. Raises UserError (one line naming the field and file) when a file is
    missing or unreadable."""
    t = mission.transport
    src = str(getattr(mission, "path", "mission"))
    if keys_dir is None and t.security != "tls":
        return None
    if keys_dir is not None:
        where, folder = "--keys", Path(keys_dir)
    else:
        where = "transport.keys_dir"
        folder = Path(t.keys_dir)
        if not folder.is_absolute():
            folder = Path(src).parent / folder
    name = agent_name(agent_id) if agent_id else (operator or t.operators[0])
    if not agent_id and name not in t.operators:
        raise UserError(
            f"{src}: transport.operators: {name!r} is not an operator of the mission; "
            f"use one of {list(t.operators)} or add it"
        )
    ident = identity_in(folder, name)
    try:
        ident.check(f"{src}: {where}")
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return ident


def mesh_config_for(
    mission: Any,
    agent_id: int | None,
    base_port_override: int | None = None,
    watch_ids: Iterable[int] | None = None,
    keys_dir: str | Path | None = None,
    operator: str = "",
) -> MeshConfig:
    """Build the :class:`MeshConfig` of agent ``agent_id`` (None/0 = operator) from a Mission.

    Peer mode, ``multicast_interface`` empty (tests, SITL on one host): agent index i listens
    on ``tcp/127.0.0.1:(base_port + i)`` and connects directly to the endpoint of every agent
    it watches (``watch_ids``, default every other agent), because zenoh >= 1.9 peers do not
    relay: a sample only reaches a session it has a direct link to. ``[transport] endpoints``
    are added as extra connect endpoints. The operator connects to every agent.
    Peer mode with ``multicast_interface`` set (field, one drone per host): listen on
    ``tcp/0.0.0.0:(base_port + i)`` and discover peers by multicast scouting on that interface.
    Client mode: connect to the router ``endpoints``, listen on nothing.
    Lease and stale/lost thresholds come from ``[transport]``.
    Secure (``[transport] security = "tls"`` or a ``keys_dir`` override, see
    :func:`mesh_identity`): the same topology on ``tls/`` locators, with the agent's (or the
    operator's) certificate and the fleet's access control.
    """
    t = mission.transport
    name = mission.mission.name
    src = str(getattr(mission, "path", "mission"))
    ids = [int(a.id) for a in mission.agents]
    base_port = int(base_port_override if base_port_override is not None else t.base_port)
    own = int(agent_id or 0)
    if own and own not in ids:
        raise UserError(f"{src}: agents: no agent with id {own}; use one of {ids}")
    watch = [i for i in (ids if watch_ids is None else watch_ids) if i != own]
    tls = mesh_identity(mission, own, keys_dir, operator)
    scheme = "tcp" if tls is None else "tls"
    if tls is not None:
        if t.mode != "peer":
            raise UserError(
                f"{src}: transport.mode: a secure mesh needs direct peer links (a router would "
                'relay every agent under its own identity); use mode = "peer"'
            )
        bad = [e for e in t.endpoints if not e.startswith("tls/")]
        if bad:
            raise UserError(
                f"{src}: transport.endpoints: {bad[0]!r} is not a TLS locator on a secure mesh; "
                'write it as "tls/HOST:PORT"'
            )
    listen: list[str] = []
    connect: list[str] = []
    if t.mode == "peer":
        if own:
            idx = ids.index(own)
            host = "0.0.0.0" if t.multicast_interface else "127.0.0.1"
            listen.append(f"{scheme}/{host}:{base_port + idx}")
        if not t.multicast_interface:
            connect.extend(
                _peer_endpoint(base_port, ids.index(j), scheme) for j in watch if j in ids
            )
        connect.extend(e for e in t.endpoints if e not in connect)
    else:
        if not t.endpoints:
            raise UserError(
                f"{src}: transport.endpoints: client mode needs router endpoints; "
                'add e.g. endpoints = ["tcp/192.168.1.10:7447"] or use mode = "peer"'
            )
        connect.extend(t.endpoints)
    try:
        return MeshConfig(
            prefix=t.prefix,
            mission=name,
            agent_id=own,
            mode=t.mode,
            listen=listen,
            connect=connect,
            multicast_interface=t.multicast_interface,
            lease_ms=int(t.lease_ms),
            stale_after_ms=int(t.stale_after_ms),
            lost_after_ms=int(t.lost_after_ms),
            tls=tls,
            acl_ids=tuple(ids),
            operators=tuple(t.operators),
            command_window_ms=int(getattr(t, "command_window_ms", 5000)),
            far_rate_hz=float(getattr(t, "far_rate_hz", 0.0)),
        )
    except ValueError as exc:
        raise UserError(f"{src}: transport: {exc}; fix the mission name or [transport]") from None


# ---- process-exit safety ----------------------------------------------------------------

_open_meshes: weakref.WeakSet[Mesh] = weakref.WeakSet()


def _close_all_at_exit() -> None:
    for m in list(_open_meshes):
        try:
            m.close()
        except Exception:  # noqa: BLE001 - exit path: never raise
            pass


# threading._register_atexit runs before non-daemon threads are joined (plain atexit runs
# after, too late for zenoh's callback threads).
_register = getattr(threading, "_register_atexit", None)
if _register is not None:
    _register(_close_all_at_exit)


def install_signal_handlers() -> None:
    """Make SIGTERM raise ``SystemExit(143)`` and SIGINT ``KeyboardInterrupt`` in the main thread.

    So ``with Mesh(...)`` / ``finally`` blocks run and the session closes. After the first
    signal the default handler is restored, so a second signal stops a stuck process.
    Call from the main thread only (a no-op elsewhere).
    """
    if threading.current_thread() is not threading.main_thread():
        return

    def _term(signum: int, _frame: object) -> None:
        signal.signal(signum, signal.SIG_DFL)
        raise SystemExit(128 + signum)

    def _int(signum: int, _frame: object) -> None:
        signal.signal(signum, signal.SIG_DFL)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    signal.signal(signal.SIGINT, _int)


# ---- the mesh ---------------------------------------------------------------------------


class Mesh:
    """One companion's Zenoh mesh. Context manager; thread-safe; callbacks never raise.

    ``watch_ids``: agents whose states are subscribed (own id ignored). ``known_ids``: every
    agent of the mission (default ``watch_ids`` and the own id): liveliness tokens and samples
    of other ids are ignored and counted (``ignored_tokens``, ``ignored_unknown``), so a
    foreign node cannot grow the table or slow a lookup (see :mod:`companion.mesh.table` for
    the sequence rule and what remains possible without authentication). ``cfg.agent_id`` 0 =
    operator: no state publisher, no liveliness token, but commands can be sent and liveliness
    observed. ``full_rate_ids``: the watched agents received at the full rate from the start
    (default all; only with ``cfg.far_rate_hz`` > 0 may others be far: :meth:`set_full_rate`).
    """

    def __init__(
        self,
        cfg: MeshConfig,
        watch_ids: Iterable[int],
        known_ids: Iterable[int] | None = None,
        full_rate_ids: Iterable[int] | None = None,
    ) -> None:
        self.cfg = cfg
        self.agent_id = cfg.agent_id
        self.watch_ids = tuple(
            i for i in dict.fromkeys(int(x) for x in watch_ids) if i != cfg.agent_id
        )
        self.neighbours = NeighbourTable(
            self.watch_ids,
            own_id=cfg.agent_id or None,
            stale_after_ns=cfg.stale_after_ms * 1_000_000,
            lost_after_ns=cfg.lost_after_ms * 1_000_000,
            known_ids=known_ids,
            max_future_ns=cfg.max_future_ms * 1_000_000,
        )
        self._lock = threading.Lock()
        self._poll_lock = threading.Lock()  # serialises command polling (dedupe state)
        self._sub_lock = threading.Lock()  # serialises subscriber switches and close
        self._far_period_ns = (
            int(round(1e9 / cfg.far_rate_hz)) if cfg.far_rate_hz > 0 else 0
        )
        far_on = self._far_period_ns > 0 and full_rate_ids is not None
        full = set(self.watch_ids) if not far_on else {int(x) for x in full_rate_ids or ()}
        self._full: dict[int, bool] = {i: i in full for i in self.watch_ids}
        self._next_slow_ns = 0
        self._last_slow_key: tuple[int, bool] | None = None
        self._closed = False
        self._pid = os.getpid()
        self._seq = 0
        self._cmd_seq = 0
        self._own_counters = dict.fromkeys(
            (
                "published",
                "publish_errors",
                "commands_sent",
                "commands_received",
                "commands_malformed",
                "commands_duplicate",
                "commands_stale",
                "commands_future",
                "commands_obsolete",
                "callback_errors",
                "published_slow",  # states also put on the far-rate key
                "received_full",  # state samples delivered on full-rate keys
                "received_slow",  # state samples delivered on far-rate keys
                "rate_switches",  # watched agents moved between the two rates
            ),
            0,
        )
        self._cmd_gate = CommandGate(cfg.command_window_ms * 1_000_000)
        self._alive_events: collections.deque[tuple[int, bool, int]] = collections.deque(maxlen=256)
        self._subs: dict[int, Any] = {}
        self._pub: Any = None
        self._slow_pub: Any = None
        self._token: Any = None
        self._alive_sub: Any = None
        self._cmd_sub: Any = None
        self._doctor: Any = None
        try:
            self._session = zenoh.open(cfg.zenoh_config())
        except zenoh.ZError as exc:
            raise MeshError(
                f"zenoh: cannot open the session (listen {cfg.listen}, connect {cfg.connect}): "
                f"{exc}; choose another [transport] base_port or stop the process using it"
            ) from None
        _open_meshes.add(self)
        try:
            self._declare()
        except BaseException:
            self.close()
            raise

    def _declare(self) -> None:
        # Order matters: subscribers first, the liveliness token last. Declarations travel in
        # order on each link, so whoever sees our token already knows our subscriptions (an
        # operator that waits for the token and then sends a command is never too early).
        s = self._session
        cfg = self.cfg
        for aid in self.watch_ids:
            self._subs[aid] = self._subscribe(aid, self._full[aid])
            if not self._full[aid]:
                self.neighbours.set_far(aid, True, self._far_period_ns)
        self._cmd_sub = s.declare_subscriber(cfg.cmd_key, zenoh.handlers.RingChannel(64))
        self._alive_sub = s.liveliness().declare_subscriber(
            cfg.alive_pattern, self._on_alive, history=True
        )
        if self.agent_id:
            def state_publisher(key: str) -> Any:
                return s.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                           priority=zenoh.Priority.REAL_TIME,
                                           express=STATE_EXPRESS)

            self._pub = state_publisher(cfg.state_key(self.agent_id))
            if self._far_period_ns:  # the far-rate key: the same message, the same QoS
                self._slow_pub = state_publisher(cfg.slow_state_key(self.agent_id))
            self._token = s.liveliness().declare_token(cfg.alive_key(self.agent_id))

    def _subscribe(self, aid: int, full: bool) -> Any:
        key = self.cfg.state_key(aid) if full else self.cfg.slow_state_key(aid)
        return self._session.declare_subscriber(key, self._state_cb(aid, full))

    # ---- callbacks (run on zenoh's Python callback threads; must never raise) -------------

    def _state_cb(self, aid: int, full: bool = True):
        table = self.neighbours
        counter = "received_full" if full else "received_slow"

        def on_state(sample: zenoh.Sample) -> None:
            try:
                rx_ns = time.monotonic_ns()
                rx_wall = time.time_ns()
                table.offer(aid, sample.payload.to_bytes(), rx_ns, rx_wall, full_rate=full)
                self._bump(counter)
            except Exception:  # noqa: BLE001 - a callback must never raise
                self._bump("callback_errors")

        return on_state

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            last = str(sample.key_expr).rsplit("/", 1)[-1]
            aid = int(last) if last.isdecimal() and len(last) <= 10 else 0
            if aid <= 0:  # not an agent id (ids start at 1): counted as ignored
                self.neighbours.set_alive(0, False)
                return
            alive = sample.kind == zenoh.SampleKind.PUT
            now = time.monotonic_ns()
            known = self.neighbours.set_alive(aid, alive, now)
            if known and aid != self.agent_id:
                with self._lock:
                    self._alive_events.append((aid, alive, now))
        except Exception:  # noqa: BLE001 - a callback must never raise
            self._bump("callback_errors")

    def _bump(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._own_counters[name] += n

    # ---- publishing ---------------------------------------------------------------------

    def _check_usable(self) -> bool:
        if os.getpid() != self._pid:
            raise RuntimeError("a Mesh cannot be used in a forked child; open it after the fork")
        return not self._closed

    def next_state(
        self,
        pos_enu_m: Sequence[float] | np.ndarray,
        vel_enu_mps: Sequence[float] | np.ndarray,
        phase: Phase,
        health: Health,
        t_ns: int | None = None,
    ) -> AgentState:
        """Build this agent's next state (sequence +1, sender time ``time.time_ns()``)."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        return AgentState(
            agent_id=self.agent_id,
            seq=seq,
            t_ns=time.time_ns() if t_ns is None else t_ns,
            pos_enu_m=np.asarray(pos_enu_m, dtype=float),
            vel_enu_mps=np.asarray(vel_enu_mps, dtype=float),
            phase=phase,
            health=health,
        )

    def publish(self, state: AgentState) -> bool:
        """Publish this agent's state (DROP, REAL_TIME, express). Never blocks for long.

        With a far rate, the same payload also goes on the slow key when its deadline is due,
        the phase or the CONVERGED bit changed since the last slow put, or the phase is
        terminal (module docstring). Raises ValueError if ``state`` is not this agent's or not
        encodable (non-finite); after :meth:`close` it is a no-op. A Zenoh error is counted in
        ``publish_errors`` and returns False; True once handed to Zenoh.
        """
        if state.agent_id != self.agent_id or self._pub is None:
            raise ValueError(f"state of agent {state.agent_id} published by agent {self.agent_id}")
        payload = encode_state(state)
        if not self._check_usable():
            return False
        try:
            self._pub.put(payload)
        except zenoh.ZError:
            self._bump("publish_errors")
            return False
        self._bump("published")
        if self._slow_pub is not None:
            self._publish_slow(state, payload)
        return True

    def _publish_slow(self, state: AgentState, payload: bytes) -> None:
        now = time.monotonic_ns()
        key = (int(state.phase), bool(state.health & Health.CONVERGED))
        due = now >= self._next_slow_ns
        if not (due or key != self._last_slow_key or state.phase in _TERMINAL_PHASES):
            return
        if due:
            self._next_slow_ns += self._far_period_ns
            if self._next_slow_ns <= now:  # first put, or late by more than a period
                self._next_slow_ns = now + self._far_period_ns
        self._last_slow_key = key
        try:
            self._slow_pub.put(payload)
        except zenoh.ZError:
            self._bump("publish_errors")
            return
        self._bump("published_slow")

    # ---- rates --------------------------------------------------------------------------

    @property
    def far_rate_hz(self) -> float:
        """The far rate (Hz; 0: every watched agent is received at the full rate)."""
        return self.cfg.far_rate_hz if self._far_period_ns else 0.0

    @property
    def full_rate_ids(self) -> frozenset[int]:
        """The watched agents subscribed at the full rate now."""
        with self._sub_lock:
            return frozenset(i for i, f in self._full.items() if f)

    def set_full_rate(self, ids: Iterable[int]) -> int:
        """Receive the watched agents ``ids`` at the full rate and the others at the far rate.

        A no-op without a far rate (everything is full-rate). For each agent that changes, the
        new subscriber is declared before the old one is undeclared (no gap on this side); the
        table keeps the far thresholds of an agent switched to the full rate until its first
        full-rate sample (:meth:`NeighbourTable.set_far`). Ids not watched are ignored. Returns
        the number of agents switched (counted in ``rate_switches``). Call it from one thread
        (the control loop); a switch costs a subscriber declaration (tens of microseconds)."""
        if not self._far_period_ns:
            return 0
        want = {int(i) for i in ids}
        n = 0
        with self._sub_lock:
            if self._closed or not self._check_usable():
                return 0
            for aid, full in self._full.items():
                new = aid in want
                if new == full:
                    continue
                try:
                    sub = self._subscribe(aid, new)
                except zenoh.ZError:
                    self._bump("callback_errors")
                    continue
                old, self._subs[aid] = self._subs[aid], sub
                self._full[aid] = new
                self.neighbours.set_far(aid, not new, self._far_period_ns)
                try:
                    old.undeclare()
                except Exception:  # noqa: BLE001 - the new subscriber is in place
                    pass
                n += 1
        if n:
            self._bump("rate_switches", n)
        return n

    # ---- reading ------------------------------------------------------------------------

    def table(self, now_ns: int | None = None) -> dict[int, PeerView]:
        """Views of the watched agents at ``now_ns`` (``time.monotonic_ns()``, default now)."""
        views = self.neighbours.views(now_ns)
        return {i: views[i] for i in self.watch_ids if i in views}

    def relative_positions(
        self,
        own_pos_enu: Sequence[float] | np.ndarray,
        spec_ids: Sequence[int],
        now_ns: int | None = None,
        stale_after_ns: int | None = None,
    ) -> np.ndarray:
        """r_ij = q_j - q_i (ENU m), (N, 3) in ``spec_ids`` order; NaN rows = unknown/stale/lost."""
        return self.neighbours.relative_positions(own_pos_enu, spec_ids, now_ns, stale_after_ns)

    def alive(self) -> set[int]:
        """Ids whose liveliness token is present (own id excluded)."""
        return self.neighbours.alive_ids() - {self.agent_id}

    def poll_liveliness_events(self) -> list[tuple[int, bool, int]]:
        """Token changes since the last poll: (agent id, alive?, monotonic ns), oldest first.

        For logging ("neighbour_lost" / "neighbour_back"); the table already reflects them.
        Keeps the last 256 events between polls.
        """
        with self._lock:
            out = list(self._alive_events)
            self._alive_events.clear()
        return out

    @property
    def counters(self) -> dict[str, int]:
        """Table counters (received, accepted, dropped_*, ...) plus publish/command counters."""
        c = self.neighbours.counters()
        with self._lock:
            c.update(self._own_counters)
        return c

    def wait_for_peers(self, ids: Iterable[int], timeout_s: float) -> set[int]:
        """Wait up to ``timeout_s`` until every id in ``ids`` has a liveliness token.

        Returns the subset present when it returns (all of them, or what was there at timeout).
        """
        want = set(ids) - {self.agent_id}
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            present = self.alive() & want
            if present == want or time.monotonic() >= deadline:
                return present
            time.sleep(0.01)

    def wait_for_states(self, ids: Iterable[int], timeout_s: float) -> set[int]:
        """Wait up to ``timeout_s`` until every id in ``ids`` has a FRESH sample; returns those."""
        want = set(ids) - {self.agent_id}
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            views = self.neighbours.views()
            fresh = {i for i in want if i in views and views[i].usable}
            if fresh == want or time.monotonic() >= deadline:
                return fresh
            time.sleep(0.01)

    # ---- commands -----------------------------------------------------------------------

    def send_command(self, cmd: str, target: int = 0, repeats: int = 1) -> Command:
        """Send an operator command ("start", "land", "abort") to ``target`` (0 = everyone).

        The same message (one random nonce, sender time now) is put ``repeats`` times
        (receivers act on it once and count the rest in ``commands_duplicate``), which covers a
        lost sample under DROP congestion control. Raises ValueError for an unknown command.
        """
        kind = parse_command_name(cmd)
        with self._lock:
            self._cmd_seq += 1
            seq = self._cmd_seq
        c = Command(kind=kind, sender=self.agent_id, target=target, seq=seq,
                    t_ns=time.time_ns(), nonce=new_nonce())
        payload = encode_command(c)
        if not self._check_usable():
            return c
        for _ in range(max(1, repeats)):
            try:
                self._session.put(
                    self.cfg.cmd_key,
                    payload,
                    priority=zenoh.Priority.REAL_TIME,
                    congestion_control=zenoh.CongestionControl.DROP,
                    express=True,
                )
            except zenoh.ZError:
                self._bump("publish_errors")
        self._bump("commands_sent")
        return c

    def poll_command_messages(self) -> list[Command]:
        """Commands received since the last poll that apply to this agent (oldest first).

        Dropped and counted: malformed (``commands_malformed``), version 1 (no nonce:
        ``commands_obsolete``), sender time outside ``command_window_ms`` of this host's wall
        clock (``commands_stale`` / ``commands_future``), a (sender, nonce) already accepted
        (``commands_duplicate``: repeats and replays). The nonce memory is bounded."""
        with self._poll_lock:
            return self._poll_commands_locked()

    def _poll_commands_locked(self) -> list[Command]:
        out: list[Command] = []
        if self._closed or self._cmd_sub is None:
            return out
        while True:
            try:
                sample = self._cmd_sub.try_recv()
            except zenoh.ZError:
                break
            if sample is None:
                break
            try:
                c = decode_command(sample.payload.to_bytes())
            except DecodeError as exc:
                obsolete = exc.reason == DecodeReason.OBSOLETE
                self._bump("commands_obsolete" if obsolete else "commands_malformed")
                continue
            verdict = self._cmd_gate.check(c, time.time_ns())
            if verdict != CommandVerdict.ACCEPT:
                self._bump(f"commands_{verdict}")
                continue
            self._bump("commands_received")
            if self.agent_id == 0 or c.applies_to(self.agent_id):
                out.append(c)
        return out

    def poll_commands(self) -> list[str]:
        """Names ("start", "land", "abort") of the commands received since the last poll."""
        return [c.name for c in self.poll_command_messages()]

    # ---- preflight ----------------------------------------------------------------------

    def serve_doctor(self, info: Any) -> None:
        """Answer ``companion doctor`` on ``<base>/agent/<id>/doctor`` with ``info`` (a
        :class:`companion.mesh.doctor.DoctorInfo`) until :meth:`close`. Once; agents only."""
        if self._doctor is not None or not self.agent_id or not self._check_usable():
            return
        from companion.mesh.doctor import declare_doctor_queryable

        self._doctor = declare_doctor_queryable(self._session, self.cfg.base_key, info)

    # ---- shutdown -----------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._closed

    def close(self) -> None:
        """Undeclare everything, then close the session. Idempotent; never raises; bounded."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if os.getpid() != self._pid:
            return  # a forked child must not touch the parent's session
        with self._sub_lock:
            subs = list(self._subs.values())
            self._subs.clear()
        items = [*subs, self._alive_sub, self._cmd_sub, self._doctor, self._token, self._pub,
                 self._slow_pub]
        for obj in items:
            if obj is None:
                continue
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001 - best effort; the session close follows
                pass
        try:
            self._session.close()
        except Exception:  # noqa: BLE001
            pass
        _open_meshes.discard(self)

    def __enter__(self) -> Mesh:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - safety net only
        try:
            if not self._closed:
                self.close()
        except Exception:  # noqa: BLE001
            pass


def send_operator_command(
    mission: Any,
    cmd: str,
    target: int = 0,
    base_port_override: int | None = None,
    timeout_s: float = 3.0,
    repeats: int = 3,
    keys_dir: str | Path | None = None,
    operator: str = "",
) -> set[int]:
    """Send ``cmd`` to the agents of ``mission`` from a short-lived operator session.

    Waits up to ``timeout_s`` for the agents' liveliness tokens (so the links are up), sends
    the command ``repeats`` times, and returns the ids that were present (reached). On a secure
    mesh the session uses the operator identity ``operator`` (default: the mission's first
    ``[transport] operators``) from the keys directory (``keys_dir`` overrides the mission's).
    """
    parse_command_name(cmd)  # ValueError before opening anything
    cfg = mesh_config_for(mission, None, base_port_override, keys_dir=keys_dir, operator=operator)
    ids = [int(a.id) for a in mission.agents]
    with Mesh(cfg, watch_ids=(), known_ids=ids) as mesh:
        present = mesh.wait_for_peers(ids if target == 0 else [target], timeout_s)
        if present:
            mesh.send_command(cmd, target=target, repeats=repeats)
            time.sleep(0.05)  # let the express puts leave before the session closes
        return present
