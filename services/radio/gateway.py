"""The radio gateway's logic, pure: what to send to the fish and what to report, given actions,
resets, arms, done observations, frames from the fish and the time. `koi radio`
(services/radio/service.py) wraps it with the serial port and Zenoh.

States: **disarmed** at start. A reset for a new run, or an arm, arms it for that run (an arm
without a run: for the run of the next action). An action is sent iff armed, of the armed run,
and its k above the last k sent in that run: one COMMAND, mode 0, at once; else it is ignored.
At the obs with `done` of the armed run it disarms (no trip). **Failsafe**: while armed, when no
valid action came for `failsafe_s`, it trips: a stop COMMAND (mode 1, or 2 with
`failsafe_mode` straight) at once, latched until the next reset or arm. While armed it sends a
HEARTBEAT (state 0) 0.2 s after its last frame; while in failsafe or disarmed it repeats the stop
COMMAND every 0.2 s, so a lost frame cannot leave the fish swimming. The link is `lost` after 2.5 s
without a valid frame from the fish.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from koi.services.radio import frames as F

HEARTBEAT_S = 0.2
LINK_LOST_S = 2.5


@dataclass
class GatewayCore:
    failsafe_s: float = 1.0
    failsafe_mode: int = F.MODE_STOP
    key: bytes | None = None
    seq: F.SeqCounter = field(default_factory=F.SeqCounter)
    state: str = "disarmed"
    armed_run: int | None = None
    any_run: bool = False  # armed by an arm without a run: the next action's run becomes the armed run
    last_k: int | None = None
    last_action_at: float = 0.0
    last_write_at: float = -1e9
    last_rx_at: float | None = None
    trips: int = 0
    sent: dict = field(default_factory=dict)  # seq -> (time sent, k) of COMMANDs not yet acked
    last_ack_seq: int | None = None
    rtt_s: float | None = None
    fish_telemetry: F.Telemetry | None = None
    telemetry_seq: int = 0
    counters: dict = field(default_factory=dict)

    def __post_init__(self):
        self.rx = F.Receiver(F.TO_GATEWAY, self.key)

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    # --- what goes out ----------------------------------------------------------------------------
    def _frame(self, body, now: float) -> bytes:
        seq = self.seq.take()
        if isinstance(body, F.Command):
            self.sent[seq] = (now, body.k)
            if len(self.sent) > 64:  # unacked commands are not kept for ever
                self.sent.pop(next(iter(self.sent)))
        self.last_write_at = now
        self.count("tx.frames")
        return F.to_wire(F.encode(body, seq, self.key))

    def stop_command(self) -> F.Command:
        mode = self.failsafe_mode if self.state == "failsafe" else F.MODE_STOP
        return F.Command(self.last_k % 65536 if self.last_k is not None else 0, F.M_NONE, 0, mode)

    # --- inputs -----------------------------------------------------------------------------------
    def arm(self, run: int | None, now: float) -> bool:
        """Arm for `run` (None: the next action's); True if that changed the state."""
        changed = self.state != "armed" or self.armed_run != run
        self.state, self.armed_run, self.any_run = "armed", run, run is None
        self.last_k, self.last_action_at = None, now
        return changed

    def on_reset(self, run: int, now: float) -> bool:
        return self.arm(run, now)

    def on_action(self, run: int, k: int, m: int, u: float, now: float) -> bytes | None:
        """The COMMAND frame to write for an action, or None (counted `ignored.action`)."""
        if self.state == "armed" and self.any_run:
            self.armed_run, self.any_run = run, False
        if self.state != "armed" or run != self.armed_run or (self.last_k is not None and k <= self.last_k):
            self.count("ignored.action")
            return None
        try:
            body = F.Command(F.k_wire(k), int(m), F.u_to_mrad(u), F.MODE_SWIM)
            body.check()
        except (ValueError, F.FrameError):
            self.count("ignored.action")
            return None
        self.last_k, self.last_action_at = k, now
        self.count("sent.action")
        return self._frame(body, now)

    def on_done(self, run: int, now: float) -> bytes | None:
        """The done obs of the armed run disarms (no trip): a stop COMMAND at once."""
        if self.state == "armed" and run == self.armed_run:
            self.state = "disarmed"
            return self._frame(self.stop_command(), now)
        return None

    def tick(self, now: float) -> tuple[list[bytes], bool]:
        """Frames due now, and whether it tripped (then telemetry goes out at once)."""
        out, tripped = [], False
        if self.state == "armed" and now - self.last_action_at >= self.failsafe_s:
            self.state = "failsafe"
            self.trips += 1
            tripped = True
            self.count("trips")
            out.append(self._frame(self.stop_command(), now))
        elif now - self.last_write_at >= HEARTBEAT_S:
            if self.state == "armed":
                out.append(self._frame(F.Heartbeat(0), now))
            else:
                out.append(self._frame(self.stop_command(), now))
        return out, tripped

    def on_chunk(self, chunk: bytes | None, now: float) -> F.Frame | None:
        """A chunk from the fish: the accepted frame, or None (counted per reason)."""
        if chunk is None:
            self.rx.bad_frame("length")
            self.count("bad.length")
            return None
        try:
            frame = self.rx.accept(chunk, now)
        except F.FrameError as exc:
            self.count(f"bad.{exc.reason}")
            return None
        self.last_rx_at = now
        if isinstance(frame.body, F.Ack):
            self.count("acked")
            self.last_ack_seq = frame.body.acked_seq
            sent = self.sent.pop(frame.body.acked_seq, None)
            if sent is not None:
                self.rtt_s = now - sent[0]
        elif isinstance(frame.body, F.Telemetry):
            self.fish_telemetry = frame.body
        return frame

    def link(self, now: float) -> str:
        return "ok" if self.last_rx_at is not None and now - self.last_rx_at < LINK_LOST_S else "lost"

    def telemetry(self, fish: str, stamp: float, now: float):
        """The telemetry message of the moment (proto Telemetry)."""
        from koi.proto import Telemetry

        t = self.fish_telemetry
        self.telemetry_seq += 1
        return Telemetry(fish, stamp, self.telemetry_seq, self.rx.last_seq if self.rx.last_seq is not None else 0,
                         (t.battery_mv / 1000.0) if t else 0.0, F.FISH_STATES[t.state] if t else "stopped",
                         t.rx_ok if t else 0, t.rx_bad if t else 0, self.link(now), self.state,
                         self.last_ack_seq, self.rtt_s, self.trips)
