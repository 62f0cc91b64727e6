"""Live acceleration input for ``tiltmpc run --input URL``: a UDP receiver, a buffer ordered by
packet time, and the feed the live MPC reads its reference from at every tick.

Sources: ``outsim://HOST:PORT`` (OutSim / OutSimPack2, see :mod:`drivers.outsim` for the frames
and the conversion to the car-frame specific force) and ``udp://HOST:PORT`` (lines
``t,a_lat[,a_long]`` in SI).  The roll axis renders ``a_lat``, the pitch axis ``a_long``; a
two-channel problem both (a reading then needs both: one without ``a_long`` is ``no_channel``).
The longitudinal channel has a buffer of its own filed in lockstep with the main one (the same
times and arrivals, so the same decisions), read by :meth:`LiveInputFeed.longitudinal`.

Packet time orders everything (the sender's clock, not the arrival):

* a packet newer than all before is *fresh*: appended, and its arrival restarts the stale timer;
* an older one within the kept history (``history_s``) is inserted in place (``reordered``);
  one older than that is ``old`` and dropped; one with a time already held is a ``duplicate``;
* a datagram that does not decode (wrong size, non-finite or absurd values, bad text) is
  ``malformed``: counted and ignored;
* after the input went stale, a packet far older than the last one (> 1 s) starts a new session
  (the sender restarted its clock): the history is cleared and the clocks re-aligned;
* a packet ahead of the newest by more than 1 s beyond the host time since that one arrived is a
  *jump* (a bursting sender's packets each step a sample ahead): while live it is dropped and
  counted (``future``: one absurd time set the clock offset for the whole session and made every
  later packet ``old``); after the input went stale it starts a new session, so a sender that
  really jumped ahead is followed again after ``stale_s``.

The sender's clock maps to the host's by the least-delayed packet of a session,
``offset = min(rx - t)``; at host time T the sender time is ``T - offset``, and the MPC's
reference over its horizon is the predictor of ``tiltmpc.methods.predict`` run on the samples so far
(the live MPC has no preview).  Input states at a tick: ``waiting`` (nothing yet; the platform
holds home), ``live``, ``stale`` (no fresh packet for more than ``stale_s``: the reference is 0,
so the MPC washes the tilt out to neutral within every cap, and follows again as soon as a fresh
packet arrives).  The feed is ``finished`` when the input has been stale for ``end_after_s``,
when nothing arrived within ``wait_s``, or after ``duration_s`` of live time.

Ticks (drivers.pacing): a tick starts when the packet carrying its time has arrived (the grid
locked on the packets at the first one), not later than ``tick_wait_s`` after its deadline; a
stale or waiting input runs on the deadline grid.

Latency (run_summary.json ``input_latency_ms_p50/_p99/_max``): packet received -> setpoint frame
written.  For every packet that a setpoint used as its newest sample (once: the first setpoint
that used it), from the packet's arrival to that setpoint's frame handed to the transport (before
the log line).  The arrival is the kernel's receive timestamp (``input_rx_clock`` "kernel"), so
the time the datagram waited for the receiver thread counts; where there is none, the receiver
thread's clock when ``recv`` returned ("thread").  It is the packet's age when the tick starts
(``input_age_ms_*``, over every live tick) plus the tick's own work, its start to the frame
written (``input_processing_ms_*``: predictor, MPC step, setpoint checks, encoding; of it,
``input_processing_cpu_ms_*`` is the controller thread's own CPU time, the rest is waiting for a
CPU).  A live tick with no packet newer than the previous tick's (the sender paused or stopped,
or sends slower than the ticks) has no packet of its own to count: ``input_ticks_no_new_packet``
counts those, and their age is in ``input_age_ms_*``.
"""
from __future__ import annotations

import math
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from tiltmpc.errors import ProblemError

from .outsim import PacketError, decode_lines, decode_outsim, parse_url

STATES = ("waiting", "live", "stale")


@dataclass(frozen=True)
class LiveInputConfig:
    stale_s: float = 0.2          # [s] no fresh packet for longer: wash out to home
    end_after_s: float = 3.0      # [s] stale this long after having been live: the run ends
    wait_s: float = 30.0          # [s] nothing at all for this long from the start: the run ends
    duration_s: float | None = None   # [s] live time after which the run ends (None: until the input ends)
    history_s: float = 12.0       # [s] samples kept for the predictor and reordering
    restart_jump_s: float = 1.0   # [s] a stale input coming back this far in the past is a new session
    tick_wait_s: float = 0.01     # [s] a tick waits this long past its deadline for its packet (drivers.pacing)
    #: factor on every reading (both channels): a simulator sends the car's whole acceleration and
    #: the problem's ``[signal] scale`` (the thesis' x0.5) is the platform's share; None: 1 here, the
    #: problem's in ``tiltmpc run`` (the 20 g bound applies to the reading before it)
    scale: float | None = None

    def __post_init__(self):
        for k in ("stale_s", "end_after_s", "wait_s", "history_s", "restart_jump_s"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ProblemError(f"live input {k} = {v!r} s must be a positive number of seconds")
        w = self.tick_wait_s
        if not (isinstance(w, (int, float)) and math.isfinite(w) and 0 <= w <= 0.1):
            raise ProblemError(f"live input tick_wait_s = {w!r} s must lie in [0, 0.1] s")
        if self.scale is not None and not (isinstance(self.scale, (int, float)) and math.isfinite(self.scale)
                                           and self.scale > 0):
            raise ProblemError(f"live input scale = {self.scale!r} must be a positive finite number")
        if self.end_after_s < self.stale_s:
            raise ProblemError(f"live input end_after_s = {self.end_after_s} s must be >= stale_s = {self.stale_s} s")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ProblemError(f"live input duration = {self.duration_s!r} s must be > 0 s")


class InputBuffer:
    """Samples of one channel ordered by packet time (see the module docstring); not locked."""

    def __init__(self, config: LiveInputConfig):
        self.cfg = config
        self.t = np.zeros(0)
        self.a = np.zeros(0)
        self.offset = math.inf          # host - sender clock [s], least-delayed packet of the session
        self.last_fresh_rx = -math.inf  # [s, host] arrival of the newest packet
        self.period = math.inf          # [s] the input's own sample period (running mean of fresh steps)
        self.first_rx = None
        self.sessions = 0
        self.counts = {k: 0 for k in ("datagrams", "samples", "accepted", "reordered", "duplicate", "old", "malformed",
                                      "restarts", "no_channel", "future")}
        self.record: list[tuple[int, float, float]] = []   # (session, t, a) of every accepted sample
        self.session_start = None       # (sender time, arrival) of the session's first packet
        self.offsets: dict[int, float] = {}                 # session -> its final clock offset [s]
        self.raw_prev = None            # (sender time, arrival) of the previous packet of any kind
        self.clock_sums = [0.0, 0.0]    # sender and host seconds between packets close in host time

    @property
    def newest(self) -> float:
        return float(self.t[-1]) if self.t.size else -math.inf

    def clock_ratio(self, min_span_s: float = 1.0) -> float | None:
        """Sender seconds per host second, summed over the steps between consecutive packets (of
        any kind) that arrived within ``stale_s`` of each other and whose time did not go back by
        ``restart_jump_s``, once those steps span ``min_span_s`` of host time; else None.  About 1 for
        a sender whose time is in seconds, 1000 for milliseconds read as seconds (whose packets are
        dropped as jumps ahead, so no session spans a second); a pause (a game paused, its clock
        frozen) or a restart does not count (over the whole session a pause read 0.4)."""
        ds, dh = self.clock_sums
        return ds / dh if dh >= min_span_s else None

    def add(self, t: float, a: float, rx: float) -> str:
        """File one sample (sender time ``t`` [s], value ``a`` [m/s^2], arrival ``rx`` [s, host])."""
        if not math.isfinite(a):
            self.counts["no_channel"] += 1
            return "no_channel"
        if self.raw_prev is not None:
            ds, dh = t - self.raw_prev[0], rx - self.raw_prev[1]
            if 0.0 <= dh <= self.cfg.stale_s and ds > -self.cfg.restart_jump_s:
                self.clock_sums[0] += ds
                self.clock_sums[1] += dh
        self.raw_prev = (t, rx)
        quiet = rx - self.last_fresh_rx             # host time since the newest sample arrived
        back = ahead = False
        if self.t.size:
            back = t < self.newest - self.cfg.restart_jump_s
            ahead = t > self.newest + quiet + self.cfg.restart_jump_s
        if (back or ahead) and quiet > self.cfg.stale_s:
            self.t, self.a, self.offset = np.zeros(0), np.zeros(0), math.inf
            self.counts["restarts"] += 1
        elif ahead:
            self.counts["future"] += 1
            return "future"
        if self.t.size and t <= self.newest:
            i = int(np.searchsorted(self.t, t))
            if i < self.t.size and abs(self.t[i] - t) < 1e-9:
                kind = "duplicate"
            elif t < self.newest - self.cfg.history_s:
                kind = "old"
            else:
                self.t, self.a = np.insert(self.t, i, t), np.insert(self.a, i, a)
                self.record.append((self.sessions, t, a))
                kind = "reordered"
            self.counts[kind] += 1
            return kind
        if not self.t.size:
            self.sessions += 1
            self.period = math.inf
            self.session_start = (t, rx)
        else:
            step = t - self.newest
            self.period = step if not math.isfinite(self.period) else 0.9 * self.period + 0.1 * step
        self.offset = min(self.offset, rx - t)
        self.offsets[self.sessions] = self.offset
        self.t, self.a = np.append(self.t, t), np.append(self.a, a)
        keep = int(np.searchsorted(self.t, t - self.cfg.history_s))
        if keep > 0:
            self.t, self.a = self.t[keep:], self.a[keep:]
        self.last_fresh_rx = rx
        self.first_rx = rx if self.first_rx is None else self.first_rx
        self.record.append((self.sessions, t, a))
        self.counts["accepted"] += 1
        return "accepted"


class LiveInputFeed:
    """The live MPC's reference source for live input (same ``window`` call as ``SignalFeed``).

    ``ingest(datagram, rx)`` files a datagram (the receiver thread calls it; tests may call it on
    a simulated clock); ``window`` reads the state at ``clock()``.
    """

    def __init__(self, kind: str, axis: str, config: LiveInputConfig = LiveInputConfig(), options=None,
                 clock=time.monotonic, two_channel: bool = False):
        if kind not in ("outsim", "udp"):
            raise ProblemError(f"live input kind {kind!r} must be 'outsim' or 'udp'")
        if two_channel and axis != "roll":
            raise ProblemError(f"a two-channel live input renders the lateral by roll and the longitudinal by "
                               f"pitch; axis = {axis!r}")
        self.kind, self.axis, self.cfg, self.clock = kind, axis, config, clock
        self.options = dict(options or {})
        self.buf = InputBuffer(config)
        self.buf_long = InputBuffer(config) if two_channel else None
        self._last_window = None      # (host time, state, offset, longitudinal samples) of the last window()
        self.lock = threading.RLock()
        self.news = threading.Condition(self.lock)   # notified for every datagram filed (drivers.pacing)
        self.preview_s = 0.0
        self.known_until = -math.inf
        self.start = clock()
        self.state = "waiting"
        self.finished = False
        self.end_reason = ""
        self._live_since = None
        self._pending = None
        self._rx0 = None
        self.latency_ms, self.processing_ms, self.age_ms = [], [], []
        self.processing_cpu_ms = []   # the controller thread's CPU time in the same span [ms]
        self._counted_rx = -math.inf  # arrival of the newest packet a latency was counted for
        self.no_new_packet = 0        # live ticks that had no packet newer than the previous tick's
        self.rx_clock = "caller"      # who stamps arrivals: "kernel", "thread" (UdpReceiver) or the caller
        self.ticks = {s: 0 for s in STATES}
        self.stale_episodes = 0

    # -- input side ---------------------------------------------------------------------------
    def ingest(self, data: bytes, rx: float) -> None:
        """Decode and file one datagram received at host time ``rx`` [s]."""
        try:
            if self.kind == "outsim":
                readings, bad = [decode_outsim(data, self.options.get("opts"),
                                               self.options.get("gravity_included", False))], 0
            else:
                readings, bad = decode_lines(data)
        except PacketError:
            readings, bad = [], 1
        k = self.cfg.scale if self.cfg.scale is not None else 1.0
        with self.lock:
            self.buf.counts["datagrams"] += 1
            # an empty datagram carries no reading: malformed (it was counted in no class at all)
            self.buf.counts["malformed"] += bad if (readings or bad) else 1
            self.buf.counts["samples"] += len(readings)
            for r in readings:
                if r.t is None:              # no sender time in the packet: its arrival is its time
                    self._rx0 = rx if self._rx0 is None else self._rx0
                    t = rx - self._rx0
                else:
                    t = r.t
                if self.buf_long is None:
                    self.buf.add(t, k * (r.a_lat if self.axis == "roll" else r.a_long), rx)
                elif not math.isfinite(r.a_long):
                    self.buf.counts["no_channel"] += 1
                else:
                    self.buf.add(t, k * r.a_lat, rx)
                    self.buf_long.add(t, k * r.a_long, rx)
            self.news.notify_all()

    # -- controller side ----------------------------------------------------------------------
    def idle_tick(self) -> None:
        """A tick that held home waiting for the first packet without asking for a window (the
        live MPC's idle path): counted in ``input_waiting_ticks`` as a window's tick is."""
        self.ticks["waiting"] += 1

    def window(self, t_now: float, config) -> np.ndarray:
        """The MPC reference a(T + k dt), k = 1..N [m/s^2] at host time T = clock() (``t_now``, the
        trajectory time, is not used: the input has its own clock)."""
        from tiltmpc.methods.mpc import preview_window

        now = self.clock()
        state = self.poll(now)
        self.ticks[state] += 1
        with self.lock:
            b = self.buf
            t, a, offset, rx = b.t.copy(), b.a.copy(), b.offset, b.last_fresh_rx
            # the longitudinal samples of this same moment: a datagram filed later is the next tick's
            lon = None if self.buf_long is None else (self.buf_long.t.copy(), self.buf_long.a.copy())
        self._last_window = (now, state, offset, lon)
        if state != "live" or t.size == 0:
            self._pending = None
            return np.zeros(config.steps)
        self._pending = (rx, now, time.thread_time())
        t_now_sender = now - offset
        self.known_until = max(self.known_until, float(t[-1]))
        return preview_window(t, a, t_now_sender, config)

    def longitudinal(self) -> "LongitudinalView":
        """The longitudinal channel's reference source (a two-channel feed only)."""
        if self.buf_long is None:
            raise ProblemError("this live input carries one channel")
        return LongitudinalView(self)

    def window_long(self, config) -> np.ndarray:
        """The longitudinal reference of the tick whose :meth:`window` was called last (same host
        time and input state: both channels of a tick see the same packets)."""
        from tiltmpc.methods.mpc import preview_window

        if self._last_window is None or self._last_window[3] is None:
            return np.zeros(config.steps)
        now, state, offset, (t, a) = self._last_window
        if state != "live" or t.size == 0:
            return np.zeros(config.steps)
        return preview_window(t, a, now - offset, config)

    def snapshot(self) -> dict:
        """The newest packet: sender time ``t`` [s] (None before any), arrival ``rx`` [s, host],
        clock ``offset`` (host - sender) [s], ``session`` and the input's ``period`` [s]."""
        with self.lock:
            b = self.buf
            return {"t": float(b.t[-1]) if b.t.size else None, "rx": b.last_fresh_rx, "offset": b.offset,
                    "session": b.sessions, "period": b.period}

    def poll(self, now: float | None = None) -> str:
        """Update and return the input state at host time ``now`` (default: the clock)."""
        now = self.clock() if now is None else now
        with self.lock:
            b = self.buf
            age = now - b.last_fresh_rx
            state = "waiting" if b.first_rx is None else ("stale" if age > self.cfg.stale_s else "live")
        self._update_state(state, now, age)
        return state

    def _why_none(self) -> str:
        """Why datagrams that arrived gave no sample (empty where none arrived or some were used)."""
        c = self.buf.counts
        if c["no_channel"] and not c["accepted"]:
            need = ("both values (t,a_lat,a_long)" if self.buf_long is not None else "the lateral value (t,a_lat)"
                    if self.axis == "roll" else "the longitudinal value (t,a_lat,a_long)")
            return (f": {c['no_channel']} packet(s) carried no value for this problem's {self.axis} channel, "
                    f"which reads {need}")
        return ""

    def _update_state(self, state: str, now: float, age: float) -> None:
        if state == "stale" and self.state == "live":
            self.stale_episodes += 1
        self.state = state
        if state == "live" and self._live_since is None:
            self._live_since = now
        if state == "waiting" and now - self.start > self.cfg.wait_s:
            self.finished, self.end_reason = True, f"no input within {self.cfg.wait_s:g} s{self._why_none()}"
        elif state == "stale" and age > self.cfg.end_after_s:
            self.finished, self.end_reason = True, f"input ended: no packet for {self.cfg.end_after_s:g} s"
        elif self.cfg.duration_s is not None and self._live_since is not None \
                and now - self._live_since >= self.cfg.duration_s:
            self.finished, self.end_reason = True, f"duration {self.cfg.duration_s:g} s reached"

    def sent(self, i: int, t_written: float) -> None:
        """The setpoint of the last window was written at host time ``t_written`` [s]."""
        if self._pending is not None:
            rx, t_tick, cpu0 = self._pending
            if rx > self._counted_rx:         # the first setpoint that used this packet
                self.latency_ms.append((t_written - rx) * 1e3)
                self._counted_rx = rx
            else:
                self.no_new_packet += 1
            self.processing_ms.append((t_written - t_tick) * 1e3)
            self.processing_cpu_ms.append((time.thread_time() - cpu0) * 1e3)
            self.age_ms.append((t_tick - rx) * 1e3)
            self._pending = None

    def reference(self, host_times, longitudinal: bool = False) -> np.ndarray:
        """The received signal (the longitudinal channel's with ``longitudinal``) at host times [s]
        (0 outside the samples: the platform was at home)."""
        buf = self.buf_long if longitudinal else self.buf
        with self.lock:
            rec = sorted((t + self.buf.offsets[k], a) for k, t, a in buf.record)
        if not rec:
            return np.zeros(np.shape(host_times))
        ht, a = np.array(rec).T
        return np.interp(host_times, ht, a, left=0.0, right=0.0)

    def sample_span_host(self) -> tuple[float, float] | None:
        """Host times [s] of the earliest and the latest sample received (None before any): the span
        the received signal is known over (after the last packet nothing is known of it)."""
        with self.lock:
            rec = [t + self.buf.offsets[k] for k, t, _ in self.buf.record]
        return (min(rec), max(rec)) if rec else None

    def stats(self) -> dict:
        def pct(x, q):
            return float(np.percentile(x, q)) if len(x) else None

        with self.lock:
            c = dict(self.buf.counts)
            sessions, ratio = self.buf.sessions, self.buf.clock_ratio()
        out = {f"input_{k}": v for k, v in c.items()}
        out.update(input_clock_ratio=ratio, input_kind=self.kind, input_sessions=sessions, input_rx_clock=self.rx_clock,
                   input_ticks_no_new_packet=self.no_new_packet, input_stale_episodes=self.stale_episodes,
                   input_end_reason=self.end_reason, input_stale_s=self.cfg.stale_s,
                   **{f"input_{s}_ticks": n for s, n in self.ticks.items()})
        for name, xs in (("latency", self.latency_ms), ("processing", self.processing_ms), ("age", self.age_ms),
                         ("processing_cpu", self.processing_cpu_ms)):
            out.update({f"input_{name}_ms_p50": pct(xs, 50), f"input_{name}_ms_p99": pct(xs, 99),
                        f"input_{name}_ms_max": float(max(xs)) if xs else None})
        return out


#: Linux: the kernel stamps each datagram on arrival (CLOCK_REALTIME); elsewhere the thread does
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)


class UdpReceiver:
    """A bound UDP socket and the thread that feeds its datagrams to a :class:`LiveInputFeed`.

    A datagram's arrival time is the kernel's receive timestamp (``SO_TIMESTAMPNS``, mapped to
    the monotonic clock) where the system gives one, else the receiver thread's clock when
    ``recv`` returned: the kernel's counts the time the datagram waited for this thread (for the
    interpreter lock, on a loaded host) as latency, the thread's would hide it.
    """

    def __init__(self, host: str, port: int, feed: LiveInputFeed):
        self.feed = feed
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)   # bursts: best effort
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise ProblemError(f"cannot listen for live input on {host}:{port}: {exc.strerror or exc}") from None
        self.sock.settimeout(0.05)
        self.kernel_stamps = False
        if SO_TIMESTAMPNS is not None:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.kernel_stamps = True
            except OSError:
                pass
        feed.rx_clock = "kernel" if self.kernel_stamps else "thread"
        self.address = self.sock.getsockname()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="tiltmpc-live-input", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        space = socket.CMSG_SPACE(16) if self.kernel_stamps else 0
        while not self._stop.is_set():
            try:
                data, anc, _, _ = self.sock.recvmsg(2048, space)
            except socket.timeout:
                continue
            except OSError:
                return
            self.feed.ingest(data, self._arrival(anc, time.monotonic(), time.time()))

    @staticmethod
    def _arrival(anc, mono: float, real: float) -> float:
        """[s, monotonic] of a datagram: its kernel stamp (realtime, moved by real - mono read just
        after recv), kept within the last second before ``mono`` (a clock step makes it ``mono``)."""
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
                sec, nsec = struct.unpack("qq", data[:16])
                rx = sec + nsec * 1e-9 - (real - mono)
                return rx if mono - 1.0 <= rx <= mono else mono
        return mono

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=1.0)
        self.sock.close()


class LongitudinalView:
    """The longitudinal channel of a two-channel :class:`LiveInputFeed`, with the ``window`` call of
    a feed (read after the lateral's in each tick)."""

    def __init__(self, feed: LiveInputFeed):
        self.feed = feed
        self.preview_s = 0.0

    def window(self, t_now: float, config) -> np.ndarray:
        return self.feed.window_long(config)


def open_input(url: str, axis: str, config: LiveInputConfig = LiveInputConfig(), two_channel: bool = False):
    """(feed, receiver) listening on ``url`` (outsim://HOST:PORT or udp://HOST:PORT)."""
    kind, host, port, options = parse_url(url)
    feed = LiveInputFeed(kind, axis, config, options, two_channel=two_channel)
    return feed, UdpReceiver(host, port, feed)
