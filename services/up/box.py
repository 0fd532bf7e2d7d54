"""What a lab-in-a-box recording says about the chain (pure: a recording in, figures out).

Per step k of each run, from the messages' own stamps (all processes on one clock):
- capture -> pose: the tracker's pose that guidance's step tick used (the last one received before
  the obs) from its `stamp` (the frame's capture time: in the box the sim's truth instant, so the
  synthetic camera's rendering is in it, as a real camera's exposure and transfer would be) to
  the recorder's receipt of it;
- pose -> obs: that pose's receipt to the obs's `stamp` (guidance waits for its step tick);
- obs -> action: the obs's `stamp` to the action's `stamp` (the policy);
- action -> frame: the action's `stamp` to the firmware applying its COMMAND (`applied`, matched
  by k: the radio's framing, the serial link, the emulator);
- frame -> ACK: the radio's round trip of a COMMAND to its ACK (`telemetry.rtt_s`, the last
  acknowledged one at each telemetry message);
- capture -> frame: the whole way from a frame's exposure to the fish applying the command it led to.
Medians and 99th percentiles in ms. Also: where the poses came from (`source`), telemetry count,
frames the sim rendered as truth against the poses the tracker published.
"""

from __future__ import annotations

import bisect

import numpy as np

from koi.services.record.mcapfile import Recording


def _pct(values) -> dict:
    v = np.asarray(values, dtype=np.float64) * 1000
    if len(v) == 0:
        return {"n": 0, "p50_ms": None, "p99_ms": None}
    return {"n": int(len(v)), "p50_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99))}


def chain(paths) -> dict:
    """The latency chain and the sources over the recordings `paths` (one session, possibly rotated)."""
    poses, obs, actions, applied, rtts = [], {}, {}, {}, []
    sources: dict[str, int] = {}
    truth = telemetry = 0
    for path in paths:
        rec = Recording(path)
        for m in rec.messages():
            kind = m.type
            try:
                msg = m.decode()
            except Exception:
                continue
            if kind == "pose" and m.topic.endswith("/pose"):
                sources[msg.source] = sources.get(msg.source, 0) + 1
                poses.append((msg.stamp, m.log_time))
            elif kind == "pose":
                truth += 1
            elif kind == "obs":
                obs[(msg.run, msg.k)] = msg.stamp
            elif kind == "action":
                actions[(msg.run, msg.k)] = msg.stamp
            elif kind == "applied" and msg.mode == 0:
                applied.setdefault(msg.k, []).append(msg.stamp)
            elif kind == "telemetry":
                telemetry += 1
                if msg.rtt_s is not None:
                    rtts.append(msg.rtt_s)
    poses.sort(key=lambda p: p[1])  # by receipt: guidance's tick takes the last pose that has arrived
    received_at = [p[1] for p in poses]
    stages = {name: [] for name in ("capture_to_pose", "pose_to_obs", "obs_to_action", "action_to_frame",
                                    "capture_to_frame")}
    for (run, k), t_obs in obs.items():
        i = bisect.bisect_right(received_at, t_obs) - 1
        if i < 0:
            continue
        capture, received = poses[i]
        stages["capture_to_pose"].append(received - capture)
        stages["pose_to_obs"].append(t_obs - received)
        t_act = actions.get((run, k))
        if t_act is None:
            continue
        stages["obs_to_action"].append(t_act - t_obs)
        later = [t for t in applied.get(k % 65536, []) if t >= t_act]
        if later:
            stages["action_to_frame"].append(min(later) - t_act)
            stages["capture_to_frame"].append(min(later) - capture)
    out = {name: _pct(v) for name, v in stages.items()}
    out["frame_to_ack"] = _pct(rtts)
    return {"latency": out, "pose_sources": sources, "telemetry": telemetry, "truth_frames": truth,
            "tracker_poses": sources.get("tracker", 0)}


def text(doc: dict) -> str:
    lat = doc["latency"]
    rows = [("capture -> pose", "capture_to_pose"), ("pose -> obs", "pose_to_obs"), ("obs -> action", "obs_to_action"),
            ("action -> frame", "action_to_frame"), ("frame -> ACK", "frame_to_ack"), ("capture -> frame", "capture_to_frame")]
    lines = ["latency chain (ms): stage, p50, p99, samples"]
    for label, key in rows:
        s = lat[key]
        if s["n"]:
            lines.append(f"  {label:<16} {s['p50_ms']:8.1f} {s['p99_ms']:8.1f} {s['n']:6d}")
        else:
            lines.append(f"  {label:<16}        -        -      0")
    src = ", ".join(f"{k} {v}" for k, v in sorted(doc["pose_sources"].items())) or "none"
    dropped = doc["truth_frames"] - doc["tracker_poses"]
    lines.append(f"poses by source: {src}; telemetry messages: {doc['telemetry']}; frames rendered {doc['truth_frames']}, "
                 f"tracked {doc['tracker_poses']} ({dropped} dropped)")
    return "\n".join(lines)
