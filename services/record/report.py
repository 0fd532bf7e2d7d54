"""`koi report FILE [--out DIR]`: what happened in a recorded session, per run.

For each run (fish, run) it takes the observations (d, reward, termination), the poses that
started steps, the actions and the path they were computed on, and gives e_bar / e_max / k_o
(`koi.services.guidance.metrics`), a trajectory plot with the path, the error over time, the actions
taken and a short text summary; `report.html` shows them together with the images embedded, so
it reads offline; `report.json` has the numbers.
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from koi.proto import DecodeError
from koi.services.guidance import metrics
from koi.services.record.mcapfile import Recording, open_recording
from koi.services.helpfmt import HelpFormatter


def runs_of(rec: Recording) -> tuple[list[dict], int]:
    """One dict per (fish, run) with its steps, path and outcome; and the count of undecodable messages."""
    paths: dict[str, list] = {}
    obs: dict = defaultdict(dict)
    poses: dict = defaultdict(dict)
    track: dict = defaultdict(list)
    actions: dict = defaultdict(dict)
    bad = 0
    for m in rec.messages():
        if m.type not in ("path", "obs", "pose", "action"):
            continue
        try:
            msg = m.decode()
        except DecodeError:
            bad += 1
            continue
        if m.type == "path":
            paths[msg.id] = msg.control_points
        elif m.type == "obs":
            obs[(msg.fish, msg.run)][msg.k] = msg
        elif m.type == "pose" and msg.run is not None:
            track[(msg.fish, msg.run)].append((msg.x, msg.y))
            if msg.k is not None:
                poses[(msg.fish, msg.run)][msg.k] = msg
        elif m.type == "action":
            actions[(msg.fish, msg.run)][msg.k] = msg
    runs = []
    for key in sorted(obs):
        o = obs[key]
        ks = sorted(o)
        last = o[ks[-1]]
        d = [o[k].d for k in ks]
        runs.append({
            "fish": key[0], "run": key[1], "path_id": last.path_id, "control_points": paths.get(last.path_id),
            "k": ks, "d": d, "reward": [o[k].reward for k in ks],
            "m": [actions[key][k].m if k in actions[key] else None for k in ks],
            "policies": sorted({a.policy for a in actions[key].values()}),
            "xy": [(poses[key][k].x, poses[key][k].y) if k in poses[key] else None for k in ks],
            "track": track[key], "done": last.done, "reason": last.reason, **metrics.summary(d),
            "episode_reward": float(np.mean([o[k].reward for k in ks[1:]])) if len(ks) > 1 else None,
        })
    return runs, bad


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode()


def figures(run: dict) -> dict[str, str]:
    """Base64 PNGs: trajectory, error over time, actions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from koi.services.guidance.bezier import evaluate
    from koi.services.guidance.curves import TANK
    from koi.services.guidance.metrics import R_STAR

    out = {}
    fig, ax = plt.subplots(figsize=(6.5, 4.5), dpi=90)
    ax.add_patch(plt.Rectangle((0, 0), *TANK, fill=False, lw=2, color="0.3"))
    if run["control_points"]:
        (B,) = evaluate(np.asarray(run["control_points"], dtype=np.float64), np.linspace(0, 1, 400))
        ax.plot(B[:, 0], B[:, 1], "--", color="tab:blue", label=f"path {run['path_id']}")
    if run["track"]:
        t = np.asarray(run["track"])
        ax.plot(t[:, 0], t[:, 1], "-", color="tab:red", lw=1, label="fish")
        ax.plot(t[:1, 0], t[:1, 1], "k^", label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    out["trajectory"] = _png(fig)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.5, 2.6), dpi=90)
    ax.plot(run["k"], run["d"], "-o", ms=2.5)
    ax.axhline(R_STAR, color="0.6", ls=":")
    ax.axhline(-R_STAR, color="0.6", ls=":")
    ax.set_xlabel("step k")
    ax.set_ylabel("d (m)")
    fig.tight_layout()
    out["error"] = _png(fig)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.5, 2.2), dpi=90)
    ks = [k for k, m in zip(run["k"], run["m"]) if m is not None]
    ax.step(ks, [m for m in run["m"] if m is not None], where="post")
    ax.set_yticks(range(7))
    ax.set_xlabel("step k")
    ax.set_ylabel("action m")
    fig.tight_layout()
    out["actions"] = _png(fig)
    plt.close(fig)
    return out


def summary_text(run: dict) -> str:
    end = {"end_of_path": "reached the end of the path", "off_path": "left the path",
           "time_limit": "ran out of time", None: "had not finished when the recording ended"}[run["reason"]]
    return (f"Fish {run['fish']}, run {run['run']} on path {run['path_id']}: {len(run['k']) - 1} steps, {end}. "
            f"e_bar {run['e_bar']:.3f} m, e_max {run['e_max']:.3f} m, k_o {run['k_o']}. "
            f"Policies: {', '.join(run['policies']) or 'none recorded'}.")


def write_report(rec: Recording, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    runs, bad = runs_of(rec)
    parts = [f"<h1>Koi session {html.escape(rec.path.name)}</h1>"]
    sess = rec.session()
    if sess:
        parts.append(f"<p>Recorded on {html.escape(str(sess.get('host')))}, prefix {html.escape(str(sess.get('prefix')))}, "
                     f"Koi {html.escape(str(sess.get('koi_version')))} ({html.escape(str(sess.get('git_revision')) or 'no git')}).</p>")
    if rec.truncated:
        parts.append(f"<p><b>The file is truncated</b> ({html.escape(rec.problem or '')}); this report covers what is readable.</p>")
    parts.append("<table border=1 cellpadding=4><tr><th>fish</th><th>run</th><th>path</th><th>steps</th>"
                 "<th>e_bar (m)</th><th>e_max (m)</th><th>k_o</th><th>end</th></tr>")
    for r in runs:
        parts.append(f"<tr><td>{html.escape(r['fish'])}</td><td>{r['run']}</td><td>{html.escape(r['path_id'])}</td>"
                     f"<td>{len(r['k']) - 1}</td><td>{r['e_bar']:.3f}</td><td>{r['e_max']:.3f}</td><td>{r['k_o']}</td>"
                     f"<td>{html.escape(str(r['reason']))}</td></tr>")
    parts.append("</table>")
    for r in runs:
        figs = figures(r)
        parts.append(f"<h2>{html.escape(r['fish'])} run {r['run']}</h2><p>{html.escape(summary_text(r))}</p>")
        for name in ("trajectory", "error", "actions"):
            parts.append(f'<img alt="{name}" src="data:image/png;base64,{figs[name]}"><br>')
    page = "<!doctype html><html><head><meta charset='utf-8'><title>Koi report</title></head><body>" + "\n".join(parts) + "</body></html>"
    (out / "report.html").write_text(page)
    doc = {"file": str(rec.path), "truncated": rec.truncated, "undecodable": bad,
           "runs": [{k: v for k, v in r.items() if k not in ("track",)} for r in runs]}
    (out / "report.json").write_text(json.dumps(doc, indent=1))
    return doc


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi report", description=__doc__.split("\n\n")[0])
    ap.add_argument("file", metavar="FILE", help="recording (.mcap)")
    ap.add_argument("--out", metavar="DIR", help="output folder (default: FILE without .mcap, plus _report)")
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    rec = open_recording(a.file, "report")
    out = Path(a.out) if a.out else Path(a.file).with_name(Path(a.file).stem + "_report")
    doc = write_report(rec, out)
    for r in doc["runs"]:
        print(summary_text(r))
    print(f"{len(doc['runs'])} runs; report in {out}/report.html")
    return 0


if __name__ == "__main__":
    sys.exit(main())
