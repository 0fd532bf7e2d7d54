"""The fish's firmware in software, pure: the STM32's side of the radio link, given chunks from the
port and the time. `koi radio emulate` (services/radio/emulate.py) wraps it with a port and Zenoh.

It parses frames with the checks of the format (frames.Receiver), ACKs each accepted COMMAND on
acceptance, sends TELEMETRY every second, and runs the project's CPG (koi.services.sim.cpg, eq.
1-2): from a COMMAND's acceptance X_c = u for h/2, then 0 until the next one. It starts stopped and
swims only on a COMMAND of mode 0 (mode 2: swims with u = 0); mode 1, or a HEARTBEAT with state 1
or 2, stops it (the CPG's amplitude targets go to 0); with no valid frame for LINK_TIMEOUT_S it
stops itself (TELEMETRY state 2, link_lost).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from koi.services.radio import frames as F
from koi.services.sim import cpg

LINK_TIMEOUT_S = 1.0
TELEMETRY_S = 1.0
CPG_DT = 0.01
"""The firmware's CPG integration step, s."""


@dataclass
class FirmwareCore:
    key: bytes | None = None
    params: cpg.CPGParams = field(default_factory=cpg.CPGParams)
    battery_mv: int = 7400
    seq: F.SeqCounter = field(default_factory=F.SeqCounter)
    state: int = 1  # TELEMETRY state: 0 swimming, 1 stopped, 2 stopped by its own link timeout
    u_mrad: int = 0
    mode: int = F.MODE_STOP
    k: int = 0
    frame_seq: int = 0  # seq of the COMMAND applied now
    accepted_at: float | None = None
    last_valid_at: float | None = None
    last_telemetry_at: float = -1e9
    cpg_t: float | None = None
    changes: int = 0  # how many times what it applies changed (the emulator publishes each)

    def __post_init__(self):
        self.rx = F.Receiver(F.TO_FISH, self.key)
        self.cpg_state = cpg.CPGState.rest(())
        self.bias = self.params.bias()

    @property
    def swimming(self) -> bool:
        return self.state == 0

    def u(self) -> float:
        """The input u (rad) it applies now."""
        return self.u_mrad / 1000.0

    def _frame(self, body) -> bytes:
        return F.to_wire(F.encode(body, self.seq.take(), self.key))

    def _apply(self, u_mrad: int, mode: int, state: int, k: int, frame_seq: int, now: float) -> None:
        # every accepted swim COMMAND is a change (its offset stroke starts at its acceptance); a
        # repeated stop or straight is not
        if mode == F.MODE_SWIM or (u_mrad, mode, state) != (self.u_mrad, self.mode, self.state):
            self.changes += 1
        self.u_mrad, self.mode, self.state, self.k, self.frame_seq = u_mrad, mode, state, k, frame_seq
        self.accepted_at = now

    def on_chunk(self, chunk: bytes | None, now: float) -> list[bytes]:
        """Frames to write back (an ACK for an accepted COMMAND)."""
        self.advance(now)
        if chunk is None:
            self.rx.bad_frame("length")
            return []
        try:
            frame = self.rx.accept(chunk, now)
        except F.FrameError:
            return []
        self.last_valid_at = now
        body = frame.body
        if isinstance(body, F.Command):
            if body.mode == F.MODE_SWIM:
                self._apply(body.u_mrad, F.MODE_SWIM, 0, body.k, frame.seq, now)
            elif body.mode == F.MODE_STRAIGHT:
                self._apply(0, F.MODE_STRAIGHT, 0, body.k, frame.seq, now)
            else:
                self._apply(0, F.MODE_STOP, 1, body.k, frame.seq, now)
            return [self._frame(F.Ack(frame.seq, self.u_mrad, self.mode))]
        if isinstance(body, F.Heartbeat) and body.state in (1, 2) and self.state == 0:
            self._apply(0, F.MODE_STOP, 1, self.k, self.frame_seq, now)
        return []

    def tick(self, now: float) -> list[bytes]:
        """Frames due now (TELEMETRY every second); the link timeout."""
        self.advance(now)
        if self.state == 0 and (self.last_valid_at is None or now - self.last_valid_at >= LINK_TIMEOUT_S):
            self._apply(0, F.MODE_STOP, 2, self.k, self.frame_seq, now)
        out = []
        if now - self.last_telemetry_at >= TELEMETRY_S:
            self.last_telemetry_at = now
            out.append(self._frame(F.Telemetry(self.battery_mv, self.state, self.rx.rx_ok % 65536,
                                               self.rx.rx_bad % 65536)))
        return out

    # --- the CPG ----------------------------------------------------------------------------------
    def advance(self, now: float) -> None:
        """Integrate the CPG up to `now` (s): eq. 2's offset from the last acceptance, amplitudes 0
        while stopped."""
        if self.cpg_t is None:
            self.cpg_t = now
            return
        p = self.params if self.swimming else dataclasses.replace(self.params, R=(0.0, 0.0, 0.0))
        h = self.params.h
        while self.cpg_t + CPG_DT <= now + 1e-12:
            since = self.cpg_t - self.accepted_at if self.accepted_at is not None else h
            X_c = np.asarray(self.u() if (self.swimming and since < h / 2) else 0.0)
            self.cpg_state = cpg.step_rk4(self.cpg_state, X_c, CPG_DT, p, self.bias)
            self.cpg_t += CPG_DT

    def joint_angles(self) -> list[float]:
        """The servo targets now (rad), from the CPG."""
        return [float(v) for v in cpg.joint_angles(self.cpg_state)]
