"""The neighbour table: latest state per agent, drop counters, liveliness, ages, and r_ij.

Pure and thread-safe (one lock, no Zenoh inside): the Zenoh layer feeds it raw payloads from its
receive threads, the control loop reads views and relative positions from its own thread.

Clocks: ``rx_ns`` / ``now_ns`` are the receiver's ``time.monotonic_ns()`` (ages never compare
two machines' clocks); ``t_ns`` inside a state is the sender's ``time.time_ns()`` and is used
only to order samples and, on one host or with synced clocks, to measure latency.

Ordering rule (per agent), designed so that no forged or replayed packet can lock a genuine
publisher out for longer than ``resync_after_ns`` (default half of ``stale_after_ns``, so the
genuine agent does not even turn stale). For a sample ``s`` after the last accepted one ``p``:

1. **far future**: ``s.t_ns`` more than ``max_future_ns`` (2 s) after the receiver's wall clock
   is dropped (``dropped_future``) before anything else: a maximal timestamp never enters.
   (This asks the agents' clocks to agree within ``max_future_ns``: NTP or GNSS time.)
2. **in sequence**: ``0 < s.seq - p.seq <= seq_window + seq_rate_hz * dt`` (``dt``: receive time
   since ``p``; a genuine publisher cannot advance faster): accepted.
3. **publisher restart** (``publisher_restarts``): ``s.seq <= p.seq`` and (the liveliness token
   was lost since ``p``, or ``s.t_ns > p.t_ns``: a restarted process counts again from 1 with a
   later clock).
4. **resync** (``stream_resyncs``): nothing was accepted for ``resync_after_ns``: the sample is
   accepted whatever its seq. This is the bounded recovery: a forged ``seq = 2^64-1`` packet
   (or one far ahead in sequence, or claiming a near-future time) is superseded by the genuine
   stream at most ``resync_after_ns`` after the last forged packet.
5. otherwise dropped: ``dropped_out_of_order`` (not newer: a duplicate, a reordered or replayed
   old sample) or ``dropped_seq_jump`` (ahead of the window: forged, or a stream not ours).

Not authenticated: anyone who can publish on the mesh can still spoof an agent id with a
plausible packet (seq + 1, time now), and a continuous spoofer keeps its phantom state in the
table. Authentication (Zenoh TLS + access control) is the answer to that; this rule only
guarantees that the genuine publisher recovers in bounded time once forged packets stop, and
that a replayed old packet is not accepted while the genuine publisher is alive (one exception:
just after the publisher restarted, a replayed pre-restart packet whose seq is within the window
ahead of the new count is taken, and the next genuine sample supersedes it by rule 3).

Unknown ids: only ``known_ids`` (the mission's agents; default ``watch_ids`` and ``own_id``)
have entries. Samples and liveliness tokens of any other id are counted (``ignored_unknown``,
``ignored_tokens``) and dropped: memory and every lookup stay O(number of mission agents) whatever
a foreign node declares.

Classification (per agent, at ``now_ns``): UNKNOWN (no sample, token never lost), FRESH (age
<= stale_after), STALE (age <= lost_after), LOST (older, or its liveliness token disappeared
after the latest sample arrived). An agent received at the far rate (:meth:`NeighbourTable.set_far`,
see :mod:`companion.mesh.selection`) has both thresholds longer by its far period: one far
period between samples is its normal gap, not staleness.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from companion.mesh.messages import AgentState, DecodeError, DecodeReason, decode_state

COUNTER_NAMES = (
    "received",  # every payload offered to the table (good or bad)
    "accepted",
    "dropped_malformed",  # wrong size, unknown version, field out of range
    "dropped_miskeyed",  # id in the payload differs from the key's id
    "dropped_out_of_order",  # seq not newer (duplicate, reordered, replayed)
    "dropped_nonfinite",  # NaN/inf position or velocity
    "publisher_restarts",  # sequence reset accepted (see module docstring)
    "liveliness_lost",  # token disappearances of known agents
    "dropped_future",  # sender time too far ahead of the receiver's wall clock
    "dropped_seq_jump",  # seq ahead of the plausible window
    "stream_resyncs",  # accepted after resync_after_ns without an accepted sample
    "ignored_unknown",  # samples of ids not in the mission
    "ignored_tokens",  # liveliness changes of ids not in the mission
)

_REASON_COUNTER = {
    DecodeReason.SIZE: "dropped_malformed",
    DecodeReason.VERSION: "dropped_malformed",
    DecodeReason.FIELD: "dropped_malformed",
    DecodeReason.MISKEYED: "dropped_miskeyed",
    DecodeReason.NONFINITE: "dropped_nonfinite",
}


class PeerStatus(IntEnum):
    """Usability of an agent's latest sample."""

    UNKNOWN = 0  # nothing received yet
    FRESH = 1  # age <= stale_after: usable by the control law
    STALE = 2  # stale_after < age <= lost_after: not used, the agent may come back
    LOST = 3  # age > lost_after, or its liveliness token disappeared


@dataclass(frozen=True)
class PeerView:
    """What the table knows about one agent at ``now_ns``.

    ``age_ns`` = now - monotonic receive time of the latest sample (None if none);
    ``alive`` = its liveliness token is present (None if never seen either way);
    ``latency_ns`` = receive wall time - sender ``t_ns`` of the latest sample (same-host or
    clock-synced setups only);
    ``slow`` = the agent is received at the far rate (its latest sample came on, or since it came
    the agent was switched to, the far-rate stream: :meth:`NeighbourTable.set_far`); the stale
    and lost thresholds of a far agent are longer by its far period.
    """

    agent_id: int
    state: AgentState | None
    rx_ns: int | None
    age_ns: int | None
    alive: bool | None
    status: PeerStatus
    latency_ns: int | None
    slow: bool = False

    @property
    def usable(self) -> bool:
        """True if the control law may use this agent's state (FRESH)."""
        return self.status == PeerStatus.FRESH


class _Entry:
    __slots__ = ("state", "rx_ns", "rx_wall_ns", "alive", "lost_at_ns", "reset_pending", "slow",
                 "slack_ns", "pending_full")

    def __init__(self) -> None:
        self.state: AgentState | None = None
        self.rx_ns: int | None = None
        self.rx_wall_ns: int | None = None
        self.alive: bool | None = None
        self.lost_at_ns: int | None = None  # monotonic time the token disappeared
        self.reset_pending = False  # token lost since the last accepted sample
        self.slow = False  # received at the far rate (or switched to full, no full sample yet)
        self.slack_ns = 0  # added to the stale / lost thresholds while slow
        self.pending_full = False  # switched to the full rate; slow until a full-rate sample


class NeighbourTable:
    """Latest sample per agent, thread-safe.

    ``watch_ids``: agents whose views are always reported (UNKNOWN until heard). ``own_id``:
    this agent (its row in relative positions is 0). ``known_ids``: every id the table keeps
    (default ``watch_ids`` plus ``own_id``); anything else is ignored and counted.
    ``max_future_ns``, ``resync_after_ns`` (default ``stale_after_ns // 2``), ``seq_window``,
    ``seq_rate_hz``: the ordering rule of the module docstring.
    """

    def __init__(
        self,
        watch_ids: Iterable[int] = (),
        own_id: int | None = None,
        stale_after_ns: int = 250_000_000,
        lost_after_ns: int = 1_000_000_000,
        clock: Callable[[], int] = time.monotonic_ns,
        wall_clock: Callable[[], int] = time.time_ns,
        known_ids: Iterable[int] | None = None,
        max_future_ns: int = 2_000_000_000,
        resync_after_ns: int | None = None,
        seq_window: int = 1000,
        seq_rate_hz: float = 1000.0,
    ) -> None:
        if stale_after_ns <= 0 or lost_after_ns < stale_after_ns:
            raise ValueError("need 0 < stale_after_ns <= lost_after_ns")
        self.watch_ids = tuple(dict.fromkeys(int(i) for i in watch_ids))
        self.own_id = own_id
        self.stale_after_ns = int(stale_after_ns)
        self.lost_after_ns = int(lost_after_ns)
        self._clock = clock
        self._wall_clock = wall_clock
        self._lock = threading.Lock()
        known = set(self.watch_ids if known_ids is None else (int(i) for i in known_ids))
        known.update(self.watch_ids)
        if own_id is not None:
            known.add(int(own_id))
        self.known_ids = frozenset(known)
        self.max_future_ns = int(max_future_ns)
        self.resync_after_ns = int(
            stale_after_ns // 2 if resync_after_ns is None else resync_after_ns
        )
        self.seq_window = int(seq_window)
        self.seq_rate_per_ns = float(seq_rate_hz) * 1e-9
        self._entries: dict[int, _Entry] = {i: _Entry() for i in sorted(self.known_ids)}
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)
        self.last_drop_reason: str | None = None

    # ---- feeding -------------------------------------------------------------------------

    def offer(
        self,
        key_agent_id: int,
        payload: bytes | bytearray | memoryview,
        rx_ns: int | None = None,
        rx_wall_ns: int | None = None,
        full_rate: bool = True,
    ) -> bool:
        """Decode a payload received on agent ``key_agent_id``'s state key and insert it.

        Returns True if accepted. Never raises on bad payloads: they are counted and dropped.
        ``rx_ns`` (monotonic) and ``rx_wall_ns`` default to the table's clocks now.
        ``full_rate``: it came on the full-rate key (False: the far-rate key); the first
        full-rate sample after :meth:`set_far` (``far=False``) ends the far thresholds.
        """
        rx_ns = self._clock() if rx_ns is None else rx_ns
        rx_wall_ns = self._wall_clock() if rx_wall_ns is None else rx_wall_ns
        try:
            state = decode_state(payload, key_agent_id)
        except DecodeError as exc:
            with self._lock:
                self._counters["received"] += 1
                self._counters[_REASON_COUNTER.get(exc.reason, "dropped_malformed")] += 1
                self.last_drop_reason = str(exc)
            return False
        return self._insert(state, rx_ns, rx_wall_ns, count_received=True, full_rate=full_rate)

    def insert(
        self, state: AgentState, rx_ns: int | None = None, rx_wall_ns: int | None = None
    ) -> bool:
        """Insert an already-decoded state (e.g. from another sensing source); True if accepted."""
        if not (np.all(np.isfinite(state.pos_enu_m)) and np.all(np.isfinite(state.vel_enu_mps))):
            with self._lock:
                self._counters["received"] += 1
                self._counters["dropped_nonfinite"] += 1
            return False
        rx_ns = self._clock() if rx_ns is None else rx_ns
        rx_wall_ns = self._wall_clock() if rx_wall_ns is None else rx_wall_ns
        return self._insert(state, rx_ns, rx_wall_ns, count_received=True)

    def _insert(self, s: AgentState, rx_ns: int, rx_wall_ns: int, count_received: bool,
                full_rate: bool = True) -> bool:
        with self._lock:
            if count_received:
                self._counters["received"] += 1
            e = self._entries.get(s.agent_id)
            if e is None:
                self._counters["ignored_unknown"] += 1
                self.last_drop_reason = f"unknown: agent {s.agent_id} is not in the mission"
                return False
            why = self._order(e, s, rx_ns, rx_wall_ns)
            if why is not None:
                self._counters[why] += 1
                self.last_drop_reason = f"{why}: agent {s.agent_id} seq {s.seq} t_ns {s.t_ns}"
                return False
            e.state = s
            e.rx_ns = rx_ns
            e.rx_wall_ns = rx_wall_ns
            e.reset_pending = False
            if full_rate and e.pending_full:
                e.pending_full = e.slow = False
                e.slack_ns = 0
            self._counters["accepted"] += 1
            return True

    def _order(self, e: _Entry, s: AgentState, rx_ns: int, rx_wall_ns: int) -> str | None:
        """The ordering rule (module docstring): None to accept, else the drop counter name."""
        if s.t_ns - rx_wall_ns > self.max_future_ns:
            return "dropped_future"
        prev = e.state
        if prev is None or e.rx_ns is None:
            return None
        dt = max(0, rx_ns - e.rx_ns)
        ahead = s.seq - prev.seq
        if 0 < ahead <= self.seq_window + self.seq_rate_per_ns * dt:
            return None
        if ahead <= 0 and (e.reset_pending or s.t_ns > prev.t_ns):
            self._counters["publisher_restarts"] += 1
            return None
        if dt >= self.resync_after_ns:
            self._counters["stream_resyncs"] += 1
            return None
        return "dropped_out_of_order" if ahead <= 0 else "dropped_seq_jump"

    def set_alive(self, agent_id: int, alive: bool, now_ns: int | None = None) -> bool:
        """Record a liveliness token appearing (True) or disappearing (False) for ``agent_id``.

        Returns False (and counts ``ignored_tokens``) for an id not in ``known_ids``."""
        now_ns = self._clock() if now_ns is None else now_ns
        with self._lock:
            e = self._entries.get(agent_id)
            if e is None:
                self._counters["ignored_tokens"] += 1
                return False
            if alive:
                e.alive = True
            else:
                if e.alive:
                    self._counters["liveliness_lost"] += 1
                e.alive = False
                e.lost_at_ns = now_ns
                e.reset_pending = True
        return True

    def set_far(self, agent_id: int, far: bool, far_period_ns: int = 0) -> None:
        """Record that ``agent_id`` is now received at the far rate (``far``, one sample per
        ``far_period_ns``) or at the full rate. Far: its stale and lost thresholds grow by
        ``far_period_ns`` at once (its latest sample is fresh; the next one is due within a far
        period). Full: they stay longer until the first full-rate sample arrives (the far
        sample in the table keeps its far thresholds; a full-rate stream that never comes
        ages it out: stale, then lost, at the far thresholds). Unknown ids are ignored."""
        with self._lock:
            e = self._entries.get(agent_id)
            if e is None:
                return
            if far:
                e.slow, e.pending_full, e.slack_ns = True, False, max(0, int(far_period_ns))
            elif e.slow:
                e.pending_full = True

    # ---- reading -------------------------------------------------------------------------

    def _view(self, agent_id: int, e: _Entry, now_ns: int, stale_after_ns: int) -> PeerView:
        if e.state is None or e.rx_ns is None:
            status = PeerStatus.LOST if e.alive is False else PeerStatus.UNKNOWN
            return PeerView(agent_id, None, None, None, e.alive, status, None, e.slow)
        age = now_ns - e.rx_ns
        if e.alive is False and e.lost_at_ns is not None and e.rx_ns <= e.lost_at_ns:
            status = PeerStatus.LOST
        elif age > self.lost_after_ns + e.slack_ns:
            status = PeerStatus.LOST
        elif age > stale_after_ns + e.slack_ns:
            status = PeerStatus.STALE
        else:
            status = PeerStatus.FRESH
        latency = None if e.rx_wall_ns is None else e.rx_wall_ns - e.state.t_ns
        return PeerView(agent_id, e.state, e.rx_ns, age, e.alive, status, latency, e.slow)

    def view(self, agent_id: int, now_ns: int | None = None) -> PeerView:
        """The view of one agent at ``now_ns`` (monotonic ns; default now)."""
        now_ns = self._clock() if now_ns is None else now_ns
        with self._lock:
            e = self._entries.get(agent_id) or _Entry()
            return self._view(agent_id, e, now_ns, self.stale_after_ns)

    def views(self, now_ns: int | None = None) -> dict[int, PeerView]:
        """Views of every watched agent and every agent heard from, at ``now_ns``."""
        now_ns = self._clock() if now_ns is None else now_ns
        with self._lock:
            return {
                i: self._view(i, e, now_ns, self.stale_after_ns)
                for i, e in self._entries.items()
                if i != self.own_id
            }

    def alive_ids(self) -> set[int]:
        """Agents whose liveliness token is currently present."""
        with self._lock:
            return {i for i, e in self._entries.items() if e.alive}

    def counters(self) -> dict[str, int]:
        """A copy of the counters (names in ``COUNTER_NAMES``)."""
        with self._lock:
            return dict(self._counters)

    def relative_positions(
        self,
        own_pos_enu: Sequence[float] | np.ndarray,
        spec_ids: Sequence[int],
        now_ns: int | None = None,
        stale_after_ns: int | None = None,
    ) -> np.ndarray:
        """Relative positions r_ij = q_j - q_i (ENU m), (N, 3), in the order of ``spec_ids``.

        Row j is NaN when agent ``spec_ids[j]`` is unknown, stale (older than
        ``stale_after_ns``, default the table's) or lost; the row of ``own_id`` is 0. This is
        the one place where r_ij is formed from exchanged positions.
        """
        now_ns = self._clock() if now_ns is None else now_ns
        stale = self.stale_after_ns if stale_after_ns is None else int(stale_after_ns)
        own = np.asarray(own_pos_enu, dtype=float).reshape(3)
        out = np.full((len(spec_ids), 3), np.nan)
        with self._lock:
            for j, aid in enumerate(spec_ids):
                if aid == self.own_id:
                    out[j] = 0.0
                    continue
                e = self._entries.get(aid)
                if e is None:
                    continue
                v = self._view(aid, e, now_ns, stale)
                if v.status == PeerStatus.FRESH and v.state is not None:
                    out[j] = v.state.pos_enu_m - own
        return out
