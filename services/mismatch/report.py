"""DIR/report.html of `koi mismatch`: one offline page, images embedded (PNG as data: URIs).

Residuals (measured - simulated, end of each step from its measured start) before and after the
correction: over time, over the tank, by action and by lag (the heading residual through the
step, split by whether the command turned more to the left or to the right than the last one);
open-loop rollouts of a held-out run before and after; the sentence for each effect.
"""

from __future__ import annotations

import base64
import html
import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from koi.services.guidance.curves import TANK  # noqa: E402
from koi.services.mismatch.analyse import residual_table, rollout  # noqa: E402
from koi.services.mismatch.data import TAUS  # noqa: E402
from koi.services.mismatch.model import Fitter  # noqa: E402


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def write_report(path, doc: dict, an, table) -> None:
    s = an.steps
    before = residual_table(table, {}, s)
    after = residual_table(table, an.effects_all, s)
    imgs = []

    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for r, label, c in ((before, "before", "tab:red"), (after, "after", "tab:blue")):
        ok = r["ok"]
        ax[0].plot(r["t"][ok], 1000 * np.hypot(r["ex"][ok], r["ey"][ok]), ".", ms=2, color=c, label=label)
        ax[1].plot(r["t"][ok], r["eyaw"][ok], ".", ms=2, color=c)
    ax[0].set_ylabel("position residual, mm")
    ax[1].set_ylabel("heading residual, rad")
    ax[1].set_xlabel("session time, s")
    ax[0].legend()
    imgs.append(("Residuals over time (one step from its measured start)", _png(fig)))

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ok_b = before["ok"]
    p95 = float(np.percentile(np.hypot(before["ex"][ok_b], before["ey"][ok_b]), 95)) if ok_b.any() else 0.01
    gain = max(1.0, round(0.25 / max(p95, 1e-4)))  # the larger residuals drawn about 0.25 m long
    for ax_, r, label in ((axes[0], before, "before"), (axes[1], after, "after")):
        ok = r["ok"]
        ax_.add_patch(plt.Rectangle((0, 0), *TANK, fill=False, lw=1.5, color="0.3"))
        ax_.quiver(r["x"][ok], r["y"][ok], r["ex"][ok], r["ey"][ok], angles="xy", scale_units="xy", scale=1.0 / gain,
                   width=0.003)
        ax_.set_aspect("equal")
        ax_.set_xlim(-0.1, TANK[0] + 0.1)
        ax_.set_ylim(-0.1, TANK[1] + 0.1)
        ax_.set_title(f"{label}: position residual per step (arrows x{gain:.0f})")
    imgs.append(("Residuals over the tank", _png(fig)))

    fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
    for j, (r, label) in enumerate(((before, "before"), (after, "after"))):
        ok = r["ok"]
        along = r["ex"] * np.cos(s.yaw0) + r["ey"] * np.sin(s.yaw0)
        mh = [np.mean(r["eyaw"][ok & (r["m"] == m)]) if np.any(ok & (r["m"] == m)) else np.nan for m in range(7)]
        ma = [1000 * np.mean(along[ok & (r["m"] == m)]) if np.any(ok & (r["m"] == m)) else np.nan for m in range(7)]
        ax[0].bar(np.arange(7) + 0.4 * j - 0.2, mh, 0.4, label=label)
        ax[1].bar(np.arange(7) + 0.4 * j - 0.2, ma, 0.4, label=label)
    ax[0].set_title("mean heading residual by action, rad")
    ax[1].set_title("mean along-track residual by action, mm")
    for a in ax:
        a.set_xlabel("action m")
        a.legend()
    imgs.append(("Residuals by action", _png(fig)))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    f = Fitter(table, s, an.t_end)
    dA = table.A[s.m, s.k % 2] - np.where(s.m_prev >= 0, table.A[np.maximum(s.m_prev, 0), s.k % 2], 0.0)
    for eff, label, ls in (({}, "before", "-"), (an.effects_all, "after", "--")):
        res = f.raw_residuals(eff) * np.array([0.01, 0.01, 0.03])
        for sign, c in ((1, "tab:green"), (-1, "tab:purple")):
            sel = (np.sign(dA) == sign) & (np.abs(dA) > 0.05)
            if sel.sum() > 3:
                prof = [0.0] + [float(np.mean(res[sel][s.ok[sel][:, j], j, 2])) for j in range(len(TAUS))]
                ax.plot(np.concatenate([[0], TAUS]) * table.h, prof, ls, color=c,
                        label=f"{label}, command turned {'left' if sign > 0 else 'right'} of the last")
    ax.set_xlabel("time into the step, s")
    ax.set_ylabel("heading residual, rad")
    ax.legend(fontsize=7)
    imgs.append(("Residuals by lag: the heading through a step after a change of command", _png(fig)))

    held = [i for i in range(an.n_runs) if an.held[i]] or list(range(an.n_runs))
    best = None
    for ri in held:
        n = int(np.sum(s.run == ri))
        if n >= 10 and (best is None or n > best[1]):
            best = (ri, n)
    if best is not None:
        K = min(best[1], 40)
        rb = rollout(table, {}, s, best[0], K, with_path=True)
        ra = rollout(table, an.effects_all, s, best[0], K, with_path=True)
        if rb is not None and ra is not None:
            fig, ax = plt.subplots(figsize=(7, 5))
            ax.add_patch(plt.Rectangle((0, 0), *TANK, fill=False, lw=1.5, color="0.3"))
            ax.plot(rb[3][:, 0], rb[3][:, 1], "k.-", label="measured")
            ax.plot(rb[2][:, 0], rb[2][:, 1], "r.-", label=f"before ({1000 * rb[0]:.0f} mm after {K} steps)")
            ax.plot(ra[2][:, 0], ra[2][:, 1], "b.-", label=f"after ({1000 * ra[0]:.0f} mm)")
            ax.set_aspect("equal")
            ax.legend(fontsize=8)
            imgs.append((f"Open-loop rollout of held-out run {s.runs[best[0]].run} under its recorded actions", _png(fig)))

    rows = "".join(f"<li><b>{html.escape(e['name'])}</b>: {html.escape(e['sentence'])} "
                   f"(z = {e['evidence']['value']:.1f}, explains {100 * e['evidence']['explained_share']:.0f} % of the "
                   f"held-out residual)</li>" for e in doc["effects"]) or "<li>Nothing significant is missing.</li>"
    un = "".join(f"<li>{html.escape(u['shape'])} ({100 * u['explained_share']:.0f} %)</li>" for u in doc["unexplained"])
    fit = doc["fit"]
    if fit:
        trs = "".join(
            f"<tr><td>{k}</td><td>{1000 * fit[k]['before']['position_m']['median']:.1f} / "
            f"{1000 * fit[k]['before']['position_m']['p95']:.1f}</td><td>{1000 * fit[k]['after']['position_m']['median']:.1f}"
            f" / {1000 * fit[k]['after']['position_m']['p95']:.1f}</td><td>{fit[k]['before']['heading_rad']['median']:.3f}"
            f"</td><td>{fit[k]['after']['heading_rad']['median']:.3f}</td></tr>"
            for k in ("one_step", "rollout_5s", "rollout_10s") if fit.get(k) and fit[k].get("before"))
        fit_html = ("<table border=1 cellpadding=4><tr><th></th><th>position before, mm (median / p95)</th>"
                    "<th>after</th><th>heading before, rad (median)</th><th>after</th></tr>" + trs + "</table>"
                    f"<p>{fit['held_out_runs']} held-out runs.</p>")
    else:
        fit_html = f"<p>{html.escape(doc.get('fit_reason', ''))}</p>"
    body = "".join(f"<h2>{html.escape(t)}</h2><img src='{src}'>" for t, src in imgs)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>koi mismatch</title></head><body>"
            f"<h1>koi mismatch</h1><p>{doc['runs']} runs, {doc['steps']} steps; simulator: "
            f"{html.escape(doc['simulator']['table_source'])}</p><h2>What the simulator leaves out</h2><ul>{rows}</ul>"
            + (f"<h2>Unexplained</h2><ul>{un}</ul>" if un else "")
            + f"<h2>Fit on held-out runs</h2>{fit_html}{body}</body></html>")
    with open(path, "w") as fh:
        fh.write(page)

