"""`koi export FILE --format foxglove -o OUT.mcap` or `--format csv -o DIR`.

foxglove: the same session with JSON messages (message encoding `json`) and JSON schemas (encoding
`jsonschema`, `koi.proto.schemas` in its JSON form: binary fields as base64 strings), which Foxglove
and similar viewers decode (they do not decode msgpack). Times, channels, metadata and
attachments are kept. Beside them, Foxglove's well-known types (schemas copied from Foxglove's own
package, see `foxglove_schemas/README.md`), so that the 3D panel shows the fish swim along its path:
`foxglove/<fish>/pose` (foxglove.PoseInFrame of each pose, frame `tank`, z = 0, the heading as a
rotation about z), `foxglove/scene` (foxglove.SceneUpdate: the tank's outline as a line loop at the
start, and each path as a line strip of its Bezier curve when it is set), and `foxglove/tf`
(foxglove.FrameTransform: `tank` placed at the origin of `world`); times are {sec, nsec}.
`OUT.layout.json` beside the file is a Foxglove layout (a 3D panel following `tank`, a plot of
d and the actions, the raw messages) to import with the file. csv: one CSV per key (file name = the key with '/' as '.'), a row per
message: log_time, publish_time, then the message's fields (arrays as JSON).
"""

from __future__ import annotations

import argparse
import base64
import csv
import json
import math
import sys
from pathlib import Path

import msgpack
from mcap.writer import Writer

from importlib import resources

import numpy as np

from koi.proto.schemas import schema_bytes
from koi.services.guidance.bezier import evaluate
from koi.services.guidance.curves import TANK
from koi.services.helpfmt import HelpFormatter
from koi.services.record.mcapfile import Recording, RecordingError, open_recording

FOXGLOVE_TYPES = ("PoseInFrame", "SceneUpdate", "FrameTransform")
TANK_FRAME = "tank"


def to_json_value(v):
    if isinstance(v, (bytes, bytearray)):
        return base64.b64encode(bytes(v)).decode()
    if isinstance(v, dict):
        return {str(k): to_json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_json_value(x) for x in v]
    return v


def body_of(payload: bytes) -> dict | None:
    try:
        b = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return None
    return b if isinstance(b, dict) else None


def foxglove_schema(name: str) -> bytes:
    """Foxglove's JSON Schema of foxglove.<name> (PoseInFrame, SceneUpdate, FrameTransform)."""
    return resources.files("koi.services.record").joinpath("foxglove_schemas", f"{name}.json").read_bytes()


def fox_time(t: float) -> dict:
    """Unix seconds as Foxglove's {sec, nsec}."""
    ns = max(0, int(round(t * 1e9)))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def pose_in_frame(body: dict) -> dict | None:
    """foxglove.PoseInFrame of a Koi pose: frame tank, z = 0, yaw as a rotation about +z."""
    try:
        x, y, yaw, stamp = float(body["x"]), float(body["y"]), float(body["yaw"]), float(body["stamp"])
    except (KeyError, TypeError, ValueError):
        return None
    return {"timestamp": fox_time(stamp), "frame_id": TANK_FRAME,
            "pose": {"position": {"x": x, "y": y, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}}


def _line(points, color, loop: bool, thickness: float) -> dict:
    return {"type": 1 if loop else 0, "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                               "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "thickness": thickness, "scale_invariant": False,
            "points": [{"x": float(px), "y": float(py), "z": 0.0} for px, py in points],
            "color": {"r": color[0], "g": color[1], "b": color[2], "a": 1.0}, "colors": [], "indices": []}


def scene_entity(t: float, entity_id: str, lines: list[dict], metadata: dict | None = None) -> dict:
    return {"timestamp": fox_time(t), "frame_id": TANK_FRAME, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": True, "metadata": [{"key": k, "value": str(v)} for k, v in (metadata or {}).items()],
            "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": lines, "triangles": [], "texts": [],
            "models": []}


def tank_scene(t: float) -> dict:
    w, h = TANK
    outline = _line([(0, 0), (w, 0), (w, h), (0, h)], (0.3, 0.3, 0.3), loop=True, thickness=0.02)
    return {"deletions": [], "entities": [scene_entity(t, "tank", [outline], {"size_m": f"{w} x {h}"})]}


def path_scene(t: float, body: dict) -> dict | None:
    """A path message as a scene entity `path/<fish>`: its Bezier curve as a line strip."""
    try:
        P = np.asarray(body["control_points"], dtype=np.float64)
        (B,) = evaluate(P, np.linspace(0.0, 1.0, 200))
    except Exception:
        return None
    fish = str(body.get("fish", "fish"))
    line = _line(B.tolist(), (0.12, 0.47, 0.71), loop=False, thickness=0.015)
    return {"deletions": [], "entities": [scene_entity(t, f"path/{fish}", [line], {"path_id": body.get("id")})]}


def tank_transform(t: float) -> dict:
    return {"timestamp": fox_time(t), "parent_frame_id": "world", "child_frame_id": TANK_FRAME,
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def layout(prefix: str, fish: list[str]) -> dict:
    """A Foxglove layout: the 3D panel following the tank frame, a plot of d and the actions of the
    first fish, and the raw messages."""
    first = fish[0] if fish else "fish1"
    topics = {"foxglove/scene": {"visible": True}, "foxglove/tf": {"visible": True}}
    topics.update({f"foxglove/{f}/pose": {"visible": True, "type": "arrow", "axisScale": 1, "arrowScale": [0.2, 0.05, 0.05]}
                   for f in fish})
    return {
        "configById": {
            "3D!koi": {"followTf": TANK_FRAME, "followMode": "follow-none", "topics": topics,
                       "cameraState": {"distance": 4.0, "perspective": False, "phi": 0.0, "thetaOffset": 0.0,
                                       "target": [TANK[0] / 2, TANK[1] / 2, 0.0], "targetOrientation": [0, 0, 0, 1]},
                       "scene": {"enableStats": False}, "layers": {"grid": {"layerId": "foxglove.Grid", "visible": True,
                                                                            "frameId": TANK_FRAME, "size": 4, "divisions": 8}}},
            "Plot!koi": {"title": f"{first}: d (m) and the action's u (rad)", "paths": [
                {"value": f"{prefix}/{first}/obs.d", "enabled": True, "timestampMethod": "receiveTime"},
                {"value": f"{prefix}/{first}/action.u", "enabled": True, "timestampMethod": "receiveTime"}],
                "showLegend": True, "legendDisplay": "floating"},
            "RawMessages!koi": {"topicPath": f"{prefix}/{first}/obs"},
        },
        "globalVariables": {}, "userNodes": {},
        "layout": {"first": "3D!koi", "second": {"first": "Plot!koi", "second": "RawMessages!koi", "direction": "column"},
                   "direction": "row", "splitPercentage": 62},
    }


def export_foxglove(rec: Recording, out: Path) -> int:
    """Write the Foxglove file (and OUT.layout.json); returns the number of messages written."""
    n = 0
    fish: list[str] = []
    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="koi export")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        fox = {name: w.register_schema(f"foxglove.{name}", "jsonschema", foxglove_schema(name)) for name in FOXGLOVE_TYPES}

        def put(topic: str, schema_id: int, body: dict, t: float, publish: float | None = None, seq: int = 0) -> None:
            nonlocal n
            ch = channels.get(topic)
            if ch is None:
                ch = channels[topic] = w.register_channel(topic, "json", schema_id)
            w.add_message(ch, log_time=int(t * 1e9), data=json.dumps(to_json_value(body)).encode(),
                          publish_time=int((t if publish is None else publish) * 1e9), sequence=seq)
            n += 1

        started = False
        for m in rec.messages():
            body = body_of(m.payload)
            if body is None:
                continue  # not a map: nothing a JSON viewer could show
            if not started:
                put("foxglove/tf", fox["FrameTransform"], tank_transform(m.log_time), m.log_time)
                put("foxglove/scene", fox["SceneUpdate"], tank_scene(m.log_time), m.log_time)
                started = True
            sid = 0
            if m.type:
                sid = schemas.get(m.type)
                if sid is None:
                    sid = schemas[m.type] = w.register_schema(f"koi.{m.type}", "jsonschema",
                                                              schema_bytes(m.type, json_form=True))
            put(m.topic, sid, body, m.log_time, m.publish_time, m.sequence)
            if m.type == "pose" and (pif := pose_in_frame(body)) is not None:
                name = str(body.get("fish", "fish"))
                if name not in fish:
                    fish.append(name)
                put(f"foxglove/{name}/pose", fox["PoseInFrame"], pif, m.log_time, m.publish_time)
            elif m.type == "path" and (scene := path_scene(m.log_time, body)) is not None:
                put("foxglove/scene", fox["SceneUpdate"], scene, m.log_time)
        for md in rec.metadata_records:
            w.add_metadata(md.name, dict(md.metadata))
        for a in rec.attachments:
            w.add_attachment(a.log_time, a.create_time, a.name, a.media_type, bytes(a.data))
        w.finish()
    layout_path(out).write_text(json.dumps(layout(rec.prefix, fish), indent=1))
    return n


def layout_path(out: Path) -> Path:
    """OUT.layout.json beside OUT.mcap."""
    return out.with_name((out.name[:-len(".mcap")] if out.name.endswith(".mcap") else out.name) + ".layout.json")


def export_csv(rec: Recording, out: Path) -> dict[str, int]:
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[dict]] = {}
    for m in rec.messages():
        body = body_of(m.payload)
        if body is None:
            continue
        row = {"log_time": m.log_time, "publish_time": m.publish_time}
        for k, v in body.items():
            v = to_json_value(v)
            row[str(k)] = json.dumps(v) if isinstance(v, (list, dict)) else v
        rows.setdefault(m.topic, []).append(row)
    counts = {}
    for topic, rs in rows.items():
        fields: list[str] = []
        for r in rs:
            for k in r:
                if k not in fields:
                    fields.append(k)
        with open(out / (topic.replace("/", ".") + ".csv"), "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=fields)
            wr.writeheader()
            wr.writerows(rs)
        counts[topic] = len(rs)
    return counts


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi export", description=__doc__.split("\n\n")[0])
    ap.add_argument("file", metavar="FILE", help="recording (.mcap)")
    ap.add_argument("--format", choices=("foxglove", "csv"), required=True,
                    help="foxglove: an MCAP of JSON messages and Foxglove's schemas; csv: one CSV file per key")
    ap.add_argument("-o", "--out", required=True, metavar="OUT", help="OUT.mcap (foxglove) or a folder (csv)")
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    rec = open_recording(a.file, "export")
    try:
        if a.format == "foxglove":
            n = export_foxglove(rec, Path(a.out))
            print(f"wrote {n} JSON messages to {a.out} and a Foxglove layout to {layout_path(Path(a.out))}")
        else:
            counts = export_csv(rec, Path(a.out))
            print(f"wrote {len(counts)} CSV files ({sum(counts.values())} rows) to {a.out}/")
    except RecordingError as exc:
        print(f"koi export: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
