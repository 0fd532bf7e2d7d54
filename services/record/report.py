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
import time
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
            "start": ((poses[key][0].x, poses[key][0].y, poses[key][0].yaw) if 0 in poses[key] else None),
            "duration_s": float(o[ks[-1]].stamp - o[ks[0]].stamp),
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

    from koi.services.guidance.metrics import R_STAR
    from koi.services.up.plots import draw_tank

    out = {}
    fig, ax = plt.subplots(figsize=(8.5, 4.5), dpi=90)
    tracks = []
    if run["track"]:
        t = np.asarray(run["track"])
        tracks.append((t[:, 0], t[:, 1], "fish (every pose)", "tab:red"))
    starts = [run["start"]] if run.get("start") else []
    draw_tank(ax, run["control_points"], tracks, starts, path_label=f"path {run['path_id']}")
    ax.set_title(f"{run['fish']} run {run['run']}: e_bar {run['e_bar']:.3f} m, e_max {run['e_max']:.3f} m, "
                 f"k_o {run['k_o']}")
    fig.tight_layout()
    out["trajectory"] = _png(fig)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.5, 2.6), dpi=90)
    ax.plot(run["k"], run["d"], "-o", ms=2.5)
    ax.axhline(R_STAR, color="0.6", ls=":")
    ax.axhline(-R_STAR, color="0.6", ls=":")
    ax.set_xlabel("step k")
    ax.set_ylabel("d (m)")
    ax.set_title(f"cross-track error d at each step (dotted: +-R* = {R_STAR} m)")
    fig.tight_layout()
    out["error"] = _png(fig)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.5, 2.2), dpi=90)
    ks = [k for k, m in zip(run["k"], run["m"]) if m is not None]
    ax.step(ks, [m for m in run["m"] if m is not None], where="post")
    ax.set_yticks(range(7))
    ax.set_xlabel("step k")
    ax.set_ylabel("action m")
    ax.set_title("action m (0..6) taken at each step")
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


STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto; max-width: 60em;
       color: #222; line-height: 1.45; padding: 0 1em; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } h2 { font-size: 1.2em; margin-top: 2em; border-top: 1px solid #ddd;
padding-top: 1em; } .meta { color: #666; margin-top: 0; } .warn { background: #fff3cd; border: 1px solid #e0c36a;
padding: 0.6em 1em; border-radius: 4px; } table { border-collapse: collapse; margin: 1em 0; }
th, td { padding: 0.3em 0.8em; text-align: right; border-bottom: 1px solid #e5e5e5; }
th { background: #f4f6f8; text-align: center; } td.l { text-align: left; } .summary { display: flex; gap: 1em;
flex-wrap: wrap; } .card { background: #f4f6f8; border-radius: 6px; padding: 0.6em 1em; min-width: 8em; }
.card b { display: block; font-size: 1.3em; } img { max-width: 100%; }
"""


def overall(runs: list[dict]) -> dict:
    """The session in a few numbers: runs, mean e_bar / e_max / k_o, completion."""
    if not runs:
        return {"runs": 0}
    return {"runs": len(runs), "steps": int(sum(len(r["k"]) - 1 for r in runs)),
            "e_bar": float(np.mean([r["e_bar"] for r in runs])), "e_max": float(np.mean([r["e_max"] for r in runs])),
            "k_o": float(np.mean([r["k_o"] for r in runs])),
            "completion": float(np.mean([r["reason"] == "end_of_path" for r in runs]))}


def write_report(rec: Recording, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    runs, bad = runs_of(rec)
    rng = rec.time_range()
    sess = rec.session()
    total = overall(runs)
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(rng[0])) if rng else "no messages"
    duration = (rng[1] - rng[0]) if rng else 0.0
    esc = html.escape
    parts = [f"<h1>Koi session {esc(rec.path.name)}</h1>",
             f"<p class='meta'>Recorded {esc(started)}, {duration:.1f} s long"
             + (f", on {esc(str(sess.get('host')))}, prefix {esc(str(sess.get('prefix')))}, Koi "
                f"{esc(str(sess.get('koi_version')))} ({esc(str(sess.get('git_revision')) or 'no git')})" if sess else "")
             + f". Report written {esc(time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()))}.</p>"]
    if rec.truncated:
        parts.append(f"<p class='warn'><b>The file is truncated</b> ({esc(rec.problem or '')}); this report covers what "
                     f"is readable (<code>koi recover</code> rewrites the file whole).</p>")
    for w in rec.warnings:
        if "truncated" not in w:
            parts.append(f"<p class='warn'>{esc(w)}</p>")
    if runs:
        cards = [("runs", f"{total['runs']}"), ("steps", f"{total['steps']}"), ("mean e_bar", f"{total['e_bar']:.3f} m"),
                 ("mean e_max", f"{total['e_max']:.3f} m"), ("mean k_o", f"{total['k_o']:.1f} steps"),
                 ("reached the end", f"{total['completion']:.0%}")]
        parts.append("<div class='summary'>" + "".join(f"<div class='card'><b>{v}</b>{k}</div>" for k, v in cards)
                     + "</div>")
    else:
        parts.append("<p class='warn'>No runs: the file holds no observations of a run.</p>")
    parts.append("<table><tr><th>fish</th><th>run</th><th>path</th><th>steps</th><th>duration (s)</th>"
                 "<th>e_bar (m)</th><th>e_max (m)</th><th>k_o (steps)</th><th>end</th></tr>")
    for r in runs:
        parts.append(f"<tr><td class='l'>{esc(r['fish'])}</td><td>{r['run']}</td><td class='l'>{esc(r['path_id'])}</td>"
                     f"<td>{len(r['k']) - 1}</td><td>{r['duration_s']:.1f}</td><td>{r['e_bar']:.3f}</td>"
                     f"<td>{r['e_max']:.3f}</td><td>{r['k_o']}</td><td class='l'>{esc(str(r['reason']))}</td></tr>")
    parts.append("</table>")
    for r in runs:
        figs = figures(r)
        parts.append(f"<h2>{esc(r['fish'])} run {r['run']}</h2><p>{esc(summary_text(r))}</p>")
        for name in ("trajectory", "error", "actions"):
            parts.append(f'<img alt="{name}" src="data:image/png;base64,{figs[name]}"><br>')
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>Koi report: " + esc(rec.path.name)
            + f"</title><style>{STYLE}</style></head><body>" + "\n".join(parts) + "</body></html>")
    (out / "report.html").write_text(page)
    doc = {"file": str(rec.path), "truncated": rec.truncated, "undecodable": bad, "start_time": rng[0] if rng else None,
           "duration_s": duration, "summary": total,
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
