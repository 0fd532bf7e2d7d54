"""Proof of `koi mismatch` on concealed-effect sessions (issue: sim-to-real).

Each session is 20 closed-loop LOS path-following runs generated on a virtual clock in the lab's
layout (`koi.services.mismatch.sessions`: camera noise 3 mm / 0.02 rad, 2 % dropped frames, a
tracker's filter lag, the head's yaw with the beat, gaps while the fish is carried back; poses
without k, run or t) by

- the surrogate (Table 1) with one vocabulary effect added, analysed against Table 1, and
- the physics fish with one of its own effects on, analysed with --engine physics (every run
  replayed on the effect-free physics fish); its effects map to the vocabulary as
  current -> current, pump -> pump_current, delay -> actuation_delay, battery -> battery_fade,
  joint_bias -> actuator_bias, added_drag -> table_misfit, walls -> wall_effect,

every effect at full and at half of a plausible lab magnitude (drawn at random per session), and
sessions with no effect. A cell's score: the right name among those found, the location within the
outside check's tolerances, false alarms (anything named on a none session), and the held-out
one-step and 5 s rollout position errors before/after, with 95 % intervals (Wilson for rates,
bootstrap of the median for errors). Effects found on effect-free physics sessions are reported
as the baseline and not scored. Tune on seeds below 100 (this project tuned on 0-3, 10-13, 0-59 and
0-9); report on seeds >= 1000.

    python bench/mismatch_bench.py --sessions 20 --workers 2 --out runs/mismatch-bench
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
import zlib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

SURROGATE_EFFECTS = ("current", "pump_current", "actuation_delay", "yaw_inertia", "turn_speed_loss",
                     "speed_dependent_turning", "wall_effect", "battery_fade", "actuator_bias", "table_misfit")
PHYSICS_EFFECTS = ("current", "pump", "delay", "battery", "joint_bias", "added_drag", "walls")
PHYSICS_NAME = {"current": "current", "pump": "pump_current", "delay": "actuation_delay", "battery": "battery_fade",
                "joint_bias": "actuator_bias", "added_drag": "table_misfit", "walls": "wall_effect"}
WALL_MARGIN = 0.12  # sessions of wall and pump effects swim nearer the walls


def wall_band(wall: str, width: float):
    return {"bottom": [0.0, 3.0, 0.0, width], "top": [0.0, 3.0, 2.0 - width, 2.0], "left": [0.0, width, 0.0, 2.0],
            "right": [3.0 - width, 3.0, 0.0, 2.0]}[wall]


def draw_surrogate(name: str, scale: float, rng) -> dict:
    """A vocabulary effect at a plausible lab magnitude times `scale`."""
    if name == "current":
        sp, d = scale * rng.uniform(0.015, 0.03), rng.uniform(-math.pi, math.pi)
        return {name: {"vx": sp * math.cos(d), "vy": sp * math.sin(d)}}
    if name == "pump_current":
        wall = rng.choice(["bottom", "top", "left", "right"])
        along = 0.0 if wall in ("bottom", "top") else math.pi / 2
        d = along + (math.pi if rng.random() < 0.5 else 0.0)
        return {name: {"peak_speed": scale * rng.uniform(0.04, 0.06), "direction": d,
                       "region": wall_band(wall, rng.uniform(0.5, 0.7)), "falloff_m": 0.15}}
    if name == "actuation_delay":
        return {name: {"lag_s": scale * rng.uniform(0.1, 0.2)}}
    if name == "yaw_inertia":
        return {name: {"carry": scale * rng.uniform(0.25, 0.4)}}
    if name == "turn_speed_loss":
        return {name: {"loss_per_rad": scale * rng.uniform(0.5, 0.8)}}
    if name == "speed_dependent_turning":
        return {name: {"gain": scale * rng.uniform(1.0, 2.0)}}
    if name == "wall_effect":
        return {name: {"band_m": 0.3, "slowdown": scale * rng.uniform(0.3, 0.5), "push_speed": scale * rng.uniform(0.01, 0.03)}}
    if name == "battery_fade":
        return {name: {"fraction_lost": scale * rng.uniform(0.15, 0.3), "t0": 0.0, "t1": 360.0}}
    if name == "actuator_bias":
        return {name: {"rad_per_step": scale * rng.uniform(0.02, 0.04) * rng.choice([-1, 1])}}
    if name == "table_misfit":
        m = int(rng.choice([0, 1, 5, 6]))
        return {name: {"speed_factor": 1 - scale * rng.uniform(0.1, 0.2),
                       "actions": [{"m": m, "turn_factor": 1 - scale * rng.uniform(0.4, 0.6)}]}}
    raise ValueError(name)


def draw_physics(name: str, scale: float, rng) -> dict:
    from koi.services.sim.fishmodel import Battery, Current, Walls

    if name == "current":
        sp, d = scale * rng.uniform(0.015, 0.03), rng.uniform(-math.pi, math.pi)
        return {"current": Current(kind="uniform", velocity=(sp * math.cos(d), sp * math.sin(d)))}
    if name == "pump":
        return {"current": Current(kind="pump", speed=scale * rng.uniform(0.03, 0.05), sense=float(rng.choice([-1, 1])))}
    if name == "delay":
        return {"delay": scale * rng.uniform(0.1, 0.2)}
    if name == "battery":
        # full: the beat's amplitude falls by 0.4-0.6 over 360 s, which costs this fish 9-14 % of its
        # speed by the session's end under LOS (physics_speed_lost on seeds 3000-3009; the surrogate's
        # cell: 15-30 %); the half, 0.2-0.3, 4.5-8.5 %
        return {"battery": Battery(amplitude_drop=scale * rng.uniform(0.4, 0.6), frequency_drop=0.0, over_s=360.0)}
    if name == "joint_bias":
        b = scale * rng.uniform(0.03, 0.05) * rng.choice([-1, 1])
        return {"joint_bias": (b, b, b)}
    if name == "added_drag":
        return {"added_drag": scale * rng.uniform(0.0005, 0.001)}
    if name == "walls":
        return {"walls": Walls()}
    raise ValueError(name)


def located(name: str, truth: dict, found: dict, engine: str) -> bool | None:
    """Within the outside check's tolerances (None where the issue names none)."""
    p = found.get("params", {})
    if engine == "surrogate":
        t = truth.get(name)
        if name == "current":
            err = math.hypot(p["vx"] - t["vx"], p["vy"] - t["vy"]) / math.hypot(t["vx"], t["vy"])
            return err <= 0.35
        if name == "pump_current":
            fw = found["where"].get("region")
            return fw is not None and _wall(fw) == _wall(t["region"]) and _angle(p["direction"], t["direction"]) < math.pi / 4
        if name == "actuation_delay":
            return abs(p["lag_s"] - t["lag_s"]) <= 0.07
        if name == "actuator_bias":
            return p["rad_per_step"] * t["rad_per_step"] > 0 and abs(p["rad_per_step"] / t["rad_per_step"] - 1) <= 0.4
        if name == "table_misfit":
            named = {a["m"] for a in p["actions"]}
            return t["actions"][0]["m"] in named and abs(p["speed_factor"] - t["speed_factor"]) <= 0.05
        if name == "battery_fade":
            return abs(p["fraction_lost"] / t["fraction_lost"] - 1) <= 0.4
        return None
    if name == "current":
        v = truth["current"].velocity
        return math.hypot(p["vx"] - v[0], p["vy"] - v[1]) / math.hypot(*v) <= 0.35
    if name == "pump_current":
        fw = found["where"].get("region")
        if fw is None:
            return False
        sense = truth["current"].sense  # +1 counter-clockwise: +x along the bottom wall, -x along the top
        want = {"bottom": 0.0, "top": math.pi, "right": math.pi / 2, "left": -math.pi / 2}[_wall(fw)]
        want = want if sense > 0 else want + math.pi
        return _angle(p["direction"], want) < math.pi / 4
    if name == "actuation_delay":
        return abs(p["lag_s"] - truth["delay"]) <= 0.07
    if name == "actuator_bias":
        return None  # a joint bias's sign of turn depends on the fish's geometry: reported, not scored
    if name == "battery_fade":
        return abs(p["fraction_lost"] / truth["speed_lost"] - 1) <= 0.4
    if name == "table_misfit":
        return p["speed_factor"] < 1
    return None


def physics_speed_lost(battery, session: Path) -> float:
    """The share of forward speed a physics fish with `battery` has lost by the session's last step
    (the vocabulary's `fraction_lost`): the distance over the session's runs, each replayed under
    its recorded actions (`reference.replay_distance`), by the fish with the amplitude drop the fade
    has reached by then against the fresh fish's (the bench draws no frequency drop)."""
    from koi.services.mismatch.data import load
    from koi.services.mismatch.reference import replay_distance
    from koi.services.sim.fishmodel import FishModel
    from koi.services.sim.surrogate import SurrogateModel

    assert battery.frequency_drop == 0.0
    runs, _, _ = load([session])
    t_end = max(float(r.t.max()) - r.t_session0 for r in runs)
    reached = battery.amplitude_drop * min(t_end / battery.over_s, 1.0)
    d = replay_distance(FishModel.default(), SurrogateModel.default().X, runs, [0.0, reached])
    return float(1.0 - d[1] / d[0])


def _wall(region) -> str:
    x0, x1, y0, y1 = region
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    d = {"bottom": cy, "top": 2.0 - cy, "left": cx, "right": 3.0 - cx}
    return min(d, key=d.get)


def _angle(a, b) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def one(job) -> dict:
    try:
        return _one(job)
    except Exception as exc:  # one broken session must not lose the others: it is counted as a miss
        engine, effect, scale, seed = job
        return {"engine": engine, "effect": effect, "name": PHYSICS_NAME.get(effect, effect) if engine == "physics"
                else effect, "scale": scale, "seed": seed, "rc": None, "error": repr(exc)[:500], "found": [],
                "named": False, "located": None}


def _one(job) -> dict:
    engine, effect, scale, seed = job
    from koi.services.mismatch.main import main as mismatch_main
    from koi.services.mismatch.sessions import SessionSpec, generate
    from koi.services.sim.fishmodel import FishModel
    from koi.services.sim.surrogate import SurrogateModel

    rng = np.random.default_rng([seed, 5, zlib.crc32(effect.encode()), int(scale * 10)])  # crc32: str hash() varies per process
    table = SurrogateModel.default()
    margin = WALL_MARGIN if effect in ("wall_effect", "pump_current", "pump", "walls") else 0.3
    if engine == "surrogate":
        truth = draw_surrogate(effect, scale, rng) if effect != "none" else {}
        spec = SessionSpec(runs=20, seed=seed, model=table.with_effects(truth), margin=margin)
        name = effect
    else:
        truth = draw_physics(effect, scale, rng) if effect != "none" else {}
        spec = SessionSpec(runs=20, seed=seed, engine="physics", fish_model=FishModel.default().with_effects(**truth),
                           margin=margin)
        name = PHYSICS_NAME.get(effect, "none")
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "session.mcap"
        t0 = time.time()
        generate(spec, f)
        if engine == "physics" and "battery" in truth:
            truth["speed_lost"] = physics_speed_lost(truth["battery"], f)
        t1 = time.time()
        args = [str(f), "--out", str(Path(tmp) / "out"), "--no-report"]
        if engine == "physics":
            args += ["--engine", "physics"]
        import contextlib
        import io

        with contextlib.redirect_stdout(io.StringIO()):
            rc = mismatch_main(args)
        doc = json.loads((Path(tmp) / "out" / "mismatch.json").read_text()) if rc == 0 else None
        t2 = time.time()
    res = {"engine": engine, "effect": effect, "name": name, "scale": scale, "seed": seed, "rc": rc,
           "gen_s": t1 - t0, "analyse_s": t2 - t1, "found": [], "named": False, "located": None}
    if doc is None:
        return res
    res["found"] = [e["name"] for e in doc["effects"]]
    res["seconds"] = doc["seconds"]
    # the first round's evidence for the local effects (their bar is the one tuned on these)
    res["first_round"] = [{k: e[k] for k in ("name", "variant", "z", "share", "size")} for e in doc.get("selection", [])
                          if e["round"] == 1 and e["name"] in ("wall_effect", "pump_current")]
    hit = [e for e in doc["effects"] if e["name"] == name]
    res["named"] = bool(hit)
    if hit:
        loc = located(name, truth, hit[0], engine)
        res["located"] = None if loc is None else bool(loc)
        res["params"] = hit[0]["params"]
    if doc["fit"]:
        res["one_step"] = {k: doc["fit"]["one_step"][k]["position_m"]["median"] for k in ("before", "after")}
        r5 = doc["fit"]["rollout_5s"]
        if r5.get("before"):
            res["rollout_5s"] = {k: r5[k]["position_m"]["median"] for k in ("before", "after")}
    res["truth"] = json.loads(json.dumps(truth, default=lambda o: o.__dict__))
    return res


def wilson(k: int, n: int) -> tuple[float, float]:
    if n == 0:
        return (float("nan"), float("nan"))
    z = 1.96
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, c - h), min(1.0, c + h)


def boot_median(v, rng) -> tuple[float, float, float]:
    v = np.asarray(v)
    if len(v) == 0:
        return (float("nan"),) * 3
    b = np.median(rng.choice(v, (2000, len(v))), axis=1)
    return float(np.median(v)), float(np.percentile(b, 2.5)), float(np.percentile(b, 97.5))


def summarise(results: list[dict]) -> str:
    rng = np.random.default_rng(0)
    lines = ["| engine | effect | magnitude | n | named right (95 % CI) | located right | false alarms / other names | "
             "one-step mm before -> after (median, 95 % CI of after) | 5 s rollout mm before -> after | s per session |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    cells: dict = {}
    for r in results:
        cells.setdefault((r["engine"], r["effect"], r["scale"]), []).append(r)
    for (engine, effect, scale), rs in sorted(cells.items(), key=lambda kv: (kv[0][0], kv[0][1] == "none", kv[0][1], -kv[0][2])):
        n = len(rs)
        if effect == "none":
            fa = sum(1 for r in rs if r["found"])
            lo, hi = wilson(fa, n)
            named, loc = "-", "-"
            others = f"{fa}/{n} ({100 * lo:.0f}-{100 * hi:.0f} %)" + (" baseline: " + ", ".join(
                sorted({x for r in rs for x in r["found"]})) if engine == "physics" and fa else "")
        else:
            k = sum(r["named"] for r in rs)
            lo, hi = wilson(k, n)
            named = f"{k}/{n} ({100 * lo:.0f}-{100 * hi:.0f} %)"
            ls = [r["located"] for r in rs if r["named"] and r["located"] is not None]
            loc = f"{sum(ls)}/{len(ls)}" if ls else "n/a"
            wrong = sorted({x for r in rs for x in r["found"] if x != r["name"]})
            others = ", ".join(wrong) or "none"
        errors = sum(1 for r in rs if r.get("error"))
        if errors:
            others += f" ({errors} failed to run)"
        ob = [r["one_step"]["before"] * 1000 for r in rs if "one_step" in r]
        oa = [r["one_step"]["after"] * 1000 for r in rs if "one_step" in r]
        rb = [r["rollout_5s"]["before"] * 1000 for r in rs if "rollout_5s" in r]
        ra = [r["rollout_5s"]["after"] * 1000 for r in rs if "rollout_5s" in r]
        mb, (ma, alo, ahi) = (np.median(ob) if ob else float("nan")), boot_median(oa, rng)
        secs = np.median([r.get("seconds", float("nan")) for r in rs])
        mag = {1.0: "full", 0.5: "half", 0.0: "-"}.get(scale, str(scale))
        lines.append(f"| {engine} | {effect} | {mag} | {n} | {named} | {loc} | {others} | {mb:.1f} -> {ma:.1f} "
                     f"({alo:.1f}-{ahi:.1f}) | {np.median(rb) if rb else float('nan'):.0f} -> "
                     f"{np.median(ra) if ra else float('nan'):.0f} | {secs:.1f} |")
    return "\n".join(lines)


def read_results(path: Path) -> list[dict]:
    """The sessions of a results.json (a list) or of a results.jsonl (one per line)."""
    text = path.read_text()
    return [json.loads(line) for line in text.splitlines() if line.strip()] if path.suffix == ".jsonl" else json.loads(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=20, help="sessions per cell (default 20)")
    ap.add_argument("--physics-sessions", type=int, default=None, help="sessions per physics cell (default: --sessions)")
    ap.add_argument("--seed0", type=int, default=1000, help="first seed (tuning used 0-99; default 1000)")
    ap.add_argument("--engines", default="surrogate,physics")
    ap.add_argument("--effects", default=None, help="comma-separated subset of effects (default: all, and none)")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    ap.add_argument("--out", default="runs/mismatch-bench")
    ap.add_argument("--summarise", nargs="+", metavar="results.json",
                    help="only print the table of earlier runs (results.json, or the results.jsonl a run writes as it goes)")
    a = ap.parse_args(argv)
    if a.summarise:
        print(summarise([r for f in a.summarise for r in read_results(Path(f))]))
        return 0
    jobs = []
    chosen = set(a.effects.split(",")) if a.effects else None
    for engine in a.engines.split(","):
        effects = SURROGATE_EFFECTS if engine == "surrogate" else PHYSICS_EFFECTS
        n = a.sessions if engine == "surrogate" or a.physics_sessions is None else a.physics_sessions
        for effect in (*effects, "none"):
            if chosen and effect not in chosen:
                continue
            # the physics fish's walls have no magnitude: one cell (a half would be the same sessions)
            scales = (0.0,) if effect == "none" else (1.0,) if (engine, effect) == ("physics", "walls") else (1.0, 0.5)
            for scale in scales:
                for i in range(n):
                    jobs.append((engine, effect, scale, a.seed0 + i))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.jsonl").unlink(missing_ok=True)
    t0 = time.time()
    results = []
    with ProcessPoolExecutor(a.workers) as ex:
        for r in ex.map(one, jobs, chunksize=1):
            results.append(r)
            with open(out / "results.jsonl", "a") as f:  # as they come: a stopped run keeps what it did
                f.write(json.dumps(r) + "\n")
            print(f"[{len(results)}/{len(jobs)}] {r['engine']} {r['effect']} x{r['scale']} seed {r['seed']}: "
                  f"found {r['found']} named {r['named']} located {r['located']}", flush=True)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    table = summarise(results)
    (out / "table.md").write_text(table + "\n")
    print(table)
    print(f"{len(jobs)} sessions in {time.time() - t0:.0f} s with {a.workers} workers")
    return 0


if __name__ == "__main__":
    sys.exit(main())
