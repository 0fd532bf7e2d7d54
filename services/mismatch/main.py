"""`koi mismatch FILES... [--model FILE | --engine physics [--fish-model FILE]] --out DIR [--json]`

Compares closed-loop recordings with the simulator, says which physics it leaves out, models it
and shows the fit before and after on held-out runs (`analyse.py` has the method). Writes
DIR/mismatch.json (schema below), DIR/corrected.json (always: a surrogate model file, schema 2,
with the effects found; with --engine physics a fish-model file with its effects block set) and
DIR/report.html. Exit 0 when analysed (whatever was found), 2 on bad input.

mismatch.json (schema 1):
  inputs: [{file, prefix, runs, poses, actions, truncated}]
  simulator: {engine, model, table_source, fish_model?}
  effects: strongest first, [] when nothing significant is missing; each {name, sentence, params
    (SI, as the vocabulary names them), where ({region, time, lag_s, actions, band_m}), evidence
    {statistic, value, threshold, p_value, explained_share}}
  unexplained: [{shape, where, explained_share}]
  fit: {held_out_runs, one_step, rollout_5s, rollout_10s} with {before, after} each
    {position_m: {median, p95}, heading_rad: {median, p95}}; null with `fit_reason` under 4 runs
  corrected_model: the absolute path of corrected.json
  selection: every candidate tried in each round (name, variant, z, share, size, chosen)
  not_expressible: (--engine physics) effects found that the fish model has no knob for
  warnings: what the reader said about the files
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from koi.services.helpfmt import HelpFormatter
from koi.services.mismatch.analyse import Z_MIN, Analysis, unexplained
from koi.services.mismatch.data import MismatchInputError, load
from koi.services.sim.effects import PARAMS
from koi.services.sim.fishmodel import FishModel, FishModelError
from koi.services.sim.surrogate import ModelError, SurrogateModel

SCHEMA = 1
STATISTIC = "held-out reduction of the robust step loss, z over held-out steps (3 folds by run)"


def _deg(rad: float) -> float:
    return math.degrees(rad) % 360.0


def wall_of(region) -> str:
    from koi.services.guidance.curves import TANK

    x0, x1, y0, y1 = region
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    d = {"bottom (y = 0)": cy, "top (y = %.1f)" % TANK[1]: TANK[1] - cy, "left (x = 0)": cx,
         "right (x = %.1f)" % TANK[0]: TANK[0] - cx}
    return min(d, key=d.get)


def _pickup(p: dict) -> str:
    t = p.get("pickup_s", 0.0)
    return f" (a fish released at rest takes it up over about {t:.1f} s)" if t >= 0.5 else ""


def describe(name: str, p: dict, table: SurrogateModel) -> tuple[str, dict]:
    """The sentence and `where` of an effect with parameters p."""
    if name == "current":
        speed = math.hypot(p["vx"], p["vy"])
        return (f"A current of {100 * speed:.1f} cm/s towards {_deg(math.atan2(p['vy'], p['vx'])):.0f} deg drifts "
                f"the fish in every run{_pickup(p)}", {})
    if name == "pump_current":
        shape = "a circulation cell, strongest" if p["shape"] == "cell" else "a jet"
        return (f"A pump current ({shape}) of up to {100 * p['peak_speed']:.1f} cm/s towards {_deg(p['direction']):.0f} deg "
                f"flows along the {wall_of(p['region'])} wall{_pickup(p)}", {"region": p["region"]})
    if name == "actuation_delay":
        return (f"Commands act {1000 * p['lag_s']:.0f} ms late: the start of every step still follows the previous "
                "command", {"lag_s": p["lag_s"]})
    if name == "yaw_inertia":
        return (f"{100 * p['carry']:.0f} % of each step's turn carries into the next step (yaw inertia)",
                {"lag_s": table.h})
    if name == "turn_speed_loss":
        return (f"Turning costs forward speed: a step loses {100 * p['loss_per_rad']:.0f} % of its length per radian "
                "it turns", {})
    if name == "speed_dependent_turning":
        return (f"A slow fish turns less than the table says: the turn scales with (v / V_max)^{p['gain']:.2f}", {})
    if name == "wall_effect":
        push = p["push_speed"]
        return (f"Within {100 * p['band_m']:.0f} cm of a wall the fish is slowed by up to {100 * p['slowdown']:.0f} % and "
                f"pushed {'away from' if push >= 0 else 'towards'} it at up to {100 * abs(push):.1f} cm/s",
                {"band_m": p["band_m"]})
    if name == "battery_fade":
        what = "Speed and turning fade" if p.get("turn_share", 1.0) >= 0.5 else "Speed fades (turns keep their size)"
        return (f"{what} by {100 * p['fraction_lost']:.0f} % over the session "
                f"({p['t0']:.0f} to {p['t1']:.0f} s): the battery runs down", {"time": [p["t0"], p["t1"]]})
    if name == "actuator_bias":
        r, slip = p["rad_per_step"], p.get("slip_rad", 0.0)
        track = (f", and the fish swims {abs(math.degrees(slip)):.1f} deg to the "
                 f"{'left' if slip > 0 else 'right'} of its heading (a bent body)" if abs(slip) >= 0.005 else "")
        return (f"Every step turns {abs(r):.3f} rad ({abs(math.degrees(r)):.1f} deg) more to the "
                f"{'left (counter-clockwise)' if r > 0 else 'right (clockwise)'} than the table says{track}", {})
    if name == "table_misfit":
        parts = [f"the fish swims {100 * p['speed_factor']:.0f} % of the table's distance per step"]
        parts += [f"action m={a['m']} turns {100 * a['turn_factor']:.0f} % of its table turn" for a in p["actions"]]
        where = {"actions": [a["m"] for a in p["actions"]]} if p["actions"] else {}
        return "The table itself is off: " + "; ".join(parts), where
    return name, {}


def params_of(name: str, p: dict) -> dict:
    """The params object of mismatch.json: the vocabulary's parameters (numbers, SI)."""
    keep = {"current": ("vx", "vy", "pickup_s"), "pump_current": ("peak_speed", "direction", "pickup_s"),
            "actuation_delay": ("lag_s",),
            "yaw_inertia": ("carry",), "turn_speed_loss": ("loss_per_rad",), "speed_dependent_turning": ("gain",),
            "wall_effect": ("band_m", "slowdown", "push_speed"), "battery_fade": ("fraction_lost", "turn_share"),
            "actuator_bias": ("rad_per_step", "slip_rad"), "table_misfit": ("speed_factor", "actions")}[name]
    return {k: p.get(k, PARAMS[name].get(k)) for k in keep}


def clean_fish(fish_model: FishModel) -> FishModel:
    """The fish model with its effects off (what the recordings are compared with)."""
    from koi.services.sim.fishmodel import Effects as FishEffects

    return fish_model.with_effects(**{f: getattr(FishEffects(), f) for f in ("current", "delay", "battery", "joint_bias",
                                                                              "added_drag", "walls")})


def comparison_table(args, fish_model: FishModel | None, table: SurrogateModel) -> SurrogateModel:
    """The table to compare with: --model / Table 1, or the table koi experiment fits to the
    effect-free physics fish (with --engine physics the runs are also replayed on that fish, whose
    step-by-step motion then stands in for the table's entries: `reference.py`). The fitted table
    is cached under $XDG_CACHE_HOME/koi/mismatch/ (~/.cache), keyed by the fish model and table."""
    if args.engine != "physics":
        return table
    from koi.services.sim.experiment import physics_runs, protocol
    from koi.services.sim.fit import fit

    import hashlib
    import os

    clean = clean_fish(fish_model)
    key = hashlib.sha256(json.dumps([clean.to_dict(), table.to_dict()], sort_keys=True).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "koi" / "mismatch" / f"table-{key}.json"
    try:
        return SurrogateModel.load(cache)
    except (ModelError, OSError):
        pass
    runs = protocol(lambda acts: physics_runs(clean, table.X, acts), 0)
    fitted = fit(runs, table.h, table, f"fitted by koi experiment to the effect-free physics fish ({clean.name})").model
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(fitted.to_dict()))
        tmp.replace(cache)
    except OSError:
        pass  # no cache: fitted again next time
    return fitted


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="koi mismatch", formatter_class=HelpFormatter,
                                 description="Find where recordings and the simulator differ, name the physics the "
                                             "simulator leaves out, model it and show the fit improve on held-out runs.")
    ap.add_argument("files", nargs="+", metavar="FILE.mcap", help="recordings of closed-loop runs")
    ap.add_argument("--model", metavar="FILE", help="surrogate table to compare with (default: Table 1)")
    ap.add_argument("--engine", choices=("surrogate", "physics"), default="surrogate",
                    help="physics: compare with the physics fish (the table koi experiment fits to it) and write "
                         "corrected.json as a fish-model file")
    ap.add_argument("--fish-model", metavar="FILE", help="with --engine physics: the fish model (default: shipped)")
    ap.add_argument("--prefix", help="key prefix to read (default: found from each file)")
    ap.add_argument("--fish", help="analyse only this fish (default: every fish in the files)")
    ap.add_argument("--out", required=True, metavar="DIR", help="output folder")
    ap.add_argument("--json", action="store_true", help="print mismatch.json instead of the sentences")
    ap.add_argument("--max-effects", type=int, default=4, metavar="N", help="most effects to name (default 4)")
    ap.add_argument("--no-report", action="store_true", help="skip report.html")
    return ap


def run(args) -> dict:
    t_start = time.time()
    table = SurrogateModel.load(args.model) if args.model else SurrogateModel.default()
    if table.effects:
        table = table.with_effects({})  # compare with the table; its effects are what we look for
    fish_model = None
    if args.engine == "physics":
        fish_model = FishModel.load(args.fish_model) if args.fish_model else FishModel.default()
    elif args.fish_model:
        raise MismatchInputError("--fish-model needs --engine physics")
    for f in args.files:
        if not Path(f).is_file():
            raise MismatchInputError(f"{f}: no such file")
    runs, inputs, warnings = load(args.files, fish=args.fish, prefix=args.prefix)
    ref = comparison_table(args, fish_model, table)
    clean = clean_fish(fish_model) if fish_model is not None else None
    an = Analysis(runs, ref, reference=clean)
    an.select(max_effects=args.max_effects)
    found = an.corrected_effects()
    shares = an.shares() if an.model else {}
    effects = []
    for c in an.chosen:
        p = found[c.cand.name]
        sentence, where = describe(c.cand.name, p, ref)
        effects.append({"name": c.cand.name, "sentence": sentence, "params": params_of(c.cand.name, p), "where": where,
                        "evidence": {"statistic": STATISTIC, "value": round(c.z, 3), "threshold": Z_MIN,
                                     "p_value": c.p, "explained_share": round(shares.get(c.cand.name, c.share), 4)},
                        "variant": c.cand.variant or None})
    effects.sort(key=lambda e: -e["evidence"]["explained_share"])
    fit = an.fit_report()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    corrected = out / "corrected.json"
    not_expr: list[str] = []
    if args.engine == "physics":
        from koi.services.mismatch.physics_map import to_physics

        fm, not_expr = to_physics(fish_model, ref.X, found, ref.h, an.runs)
        body = fm.to_dict()
        body["name"] = (fish_model.name or "fish") + " (corrected by koi mismatch)"
        body.setdefault("calibration", {})
        body["calibration"] = dict(body["calibration"], mismatch={"found": found, "not_expressible": not_expr})
    else:
        body = ref.with_effects(found).to_dict()
        body["source"] = f"{ref.source} + effects found by koi mismatch" if found else ref.source
    corrected.write_text(json.dumps(body, indent=1) + "\n")
    doc = {
        "schema": SCHEMA,
        "inputs": inputs,
        "simulator": {"engine": args.engine, "model": str(Path(args.model).resolve()) if args.model else "embedded Table 1",
                      "table_source": ref.source,
                      **({"fish_model": str(Path(args.fish_model).resolve()) if args.fish_model else "embedded"}
                         if args.engine == "physics" else {})},
        "effects": effects,
        "unexplained": unexplained(ref, an.effects_all, an.steps),
        "fit": fit,
        "corrected_model": str(corrected.resolve()),
        "selection": an.log,
        "steps": len(an.steps),
        "runs": an.n_runs,
        "seconds": None,
        "warnings": warnings,
    }
    if fit is None:
        doc["fit_reason"] = f"{an.n_runs} run(s): a held-out fit needs at least 4 runs (a third of them, at least 2, held out)"
    if args.engine == "physics":
        doc["not_expressible"] = not_expr
    if not args.no_report:
        from koi.services.mismatch.report import write_report

        write_report(out / "report.html", doc, an, ref)
    doc["seconds"] = round(time.time() - t_start, 2)
    (out / "mismatch.json").write_text(json.dumps(doc, indent=1, default=_plain) + "\n")
    return doc


def _plain(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.max_effects < 0:
        print("koi mismatch: error: --max-effects must be >= 0", file=sys.stderr)
        return 2
    try:
        doc = run(args)
    except (MismatchInputError, ModelError, FishModelError) as exc:
        print(f"koi mismatch: error: {exc}", file=sys.stderr)
        return 2
    for w in doc["warnings"]:
        print(f"koi mismatch: warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(doc, indent=1, default=_plain))
        return 0
    n = doc["runs"]
    print(f"{n} runs, {doc['steps']} steps from {len(doc['inputs'])} file(s), compared with {doc['simulator']['table_source']}")
    if not doc["effects"]:
        print("Nothing significant is missing from the simulator.")
    for e in doc["effects"]:
        print(f"- {e['sentence']}")
    for u in doc["unexplained"]:
        print(f"- unexplained: {u['shape']}")
    fit = doc["fit"]
    if fit:
        b, a = fit["one_step"]["before"]["position_m"]["median"], fit["one_step"]["after"]["position_m"]["median"]
        print(f"held-out one-step position error (median): {1000 * b:.1f} mm before, {1000 * a:.1f} mm after "
              f"({fit['held_out_runs']} held-out runs)")
    else:
        print(f"fit: {doc['fit_reason']}")
    print(f"corrected model: {doc['corrected_model']}")
    print(f"outputs in {args.out}/ ({doc['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
