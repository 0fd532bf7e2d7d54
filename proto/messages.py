"""Message types of the wire contract, one dataclass each.

Units are SI, angles in radians counter-clockwise from the tank's +x axis, positions in the
tank frame (origin at a corner, x along the 3 m side, y along the 2 m side). `stamp` is Unix
time in seconds when the content was true. `proto/README.md` documents every field.

A field with no default is required on the wire; a field whose type admits None may be sent as
nil. The codec (`koi.proto.codec`) checks every field against these annotations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

SCHEMA_VERSION = 1
"""Version of every message defined here; sent as the `schema` field."""

POSE_SOURCES = ("sim", "camera-sim", "tracker", "replay")
"""Who produced a pose: the simulator's own truth, a simulated camera, the real tracker, a replay."""

REASONS = ("off_path", "end_of_path", "time_limit")
"""Why a run ended (`Obs.reason`); None while the run goes on."""

FISH_STATES = ("swimming", "stopped", "link_lost")
"""What the fish's firmware reports (`Telemetry.state`): link_lost = stopped by its own link timeout."""
LINK_STATES = ("ok", "lost")
GATEWAY_STATES = ("armed", "failsafe", "disarmed")
MODES = (0, 1, 2)
"""Command modes: 0 swim, 1 stop (the CPG's amplitudes go to 0), 2 straight (swim with u = 0)."""


@dataclass
class Pose:
    """The fish's pose: centre of gravity (x, y) in metres and heading yaw in radians."""

    fish: str
    seq: int
    stamp: float
    x: float
    y: float
    yaw: float
    source: str
    k: int | None = None
    """Step index when this pose starts step k of run `run`; None for poses between steps."""
    run: int | None = None
    t: float | None = None
    """Simulated seconds since the reset (simulated poses only)."""
    quality: float | None = None
    """The tracker's confidence in [0, 1]: 1 measured with both markers, lower when bridged by the
    filter or partly seen; None from sources without one."""
    joints: list | None = None
    """The joint angles phi_1..3 (rad) of a simulated fish, on `truth` (for the synthetic camera)."""


@dataclass
class Obs:
    """Observation s_k = [t_a, v, d, alpha, beta] computed from the pose that starts step k."""

    fish: str
    run: int
    k: int
    stamp: float
    t_a: int
    v: float
    d: float
    alpha: float
    beta: float
    reward: float
    done: bool
    reason: str | None
    path_id: str
    seq: int | None = None
    s_left: float | None = None
    pose_seq: int | None = None


@dataclass
class Action:
    """The command for step k: action index m (0..6) into X^1..X^7 and u = X^(m+1) in radians."""

    fish: str
    run: int
    k: int
    stamp: float
    m: int
    u: float
    policy: str
    seq: int | None = None


@dataclass
class Path:
    """The desired path: a Bezier curve given by its control points [[x, y], ...] in metres."""

    fish: str
    id: str
    control_points: list
    seq: int | None = None


@dataclass
class Reset:
    """Place the fish at rest at (x, y, yaw) and start run `run` at k = 0."""

    fish: str
    run: int
    x: float
    y: float
    yaw: float
    seq: int | None = None


@dataclass
class Task:
    """The task in force for a fish, as its task setter answers on `<prefix>/<fish>/task`: the path
    and, while a run is going, its number, the reset's stamp and the last step k it saw. A service
    that starts (or restarts) asks for it to rejoin the run in progress."""

    fish: str
    path_id: str
    control_points: list
    run: int | None = None
    reset_stamp: float | None = None
    k: int | None = None
    stamp: float | None = None


@dataclass
class Arm:
    """Arm the radio gateway for run `run` (nil: for the run of the next action), as a reset does."""

    fish: str
    stamp: float
    seq: int | None = None
    run: int | None = None


@dataclass
class Telemetry:
    """The radio link and the fish's firmware as the gateway sees them."""

    fish: str
    stamp: float
    seq: int
    frame_seq: int
    battery_v: float
    state: str
    rx_ok: int
    rx_bad: int
    link: str
    gateway: str
    last_ack_seq: int | None = None
    rtt_s: float | None = None
    trips: int = 0


@dataclass
class Applied:
    """What the fish's firmware applies now (u in rad, mode), published on every change."""

    fish: str
    stamp: float
    seq: int
    frame_seq: int
    k: int
    u: float
    mode: int


@dataclass
class PolicyUpdate:
    """A learned policy for the policy services serving `name`, sent on `<prefix>/policy/<name>`.

    blob: the policy file's bytes, a Koi checkpoint (`format` "koi-checkpoint", policy.pt) or an
    ONNX model (`format` "onnx", policy.onnx); sha256: hex digest of blob; version: the policy's
    version (it appears in every action it decides)."""

    name: str
    version: str
    format: str
    sha256: str
    blob: bytes
    stamp: float
    source: str = ""


POLICY_FORMATS = ("koi-checkpoint", "onnx")


@dataclass
class Info:
    """Reply of a service's info queryable: what it is, how it is configured, what it counted."""

    service: str
    instance: str
    version: str
    config: dict
    counters: dict = field(default_factory=dict)
    state: dict = field(default_factory=dict)


MESSAGE_TYPES: dict[str, type] = {
    "pose": Pose,
    "obs": Obs,
    "action": Action,
    "path": Path,
    "reset": Reset,
    "task": Task,
    "arm": Arm,
    "telemetry": Telemetry,
    "applied": Applied,
    "policy": PolicyUpdate,
    "info": Info,
}
"""Message type by its name; the name is also the last chunk of its per-fish key expression."""
