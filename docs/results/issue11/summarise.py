#!/usr/bin/env python3
"""Issue 11's table from `pilcod experiment --report` files.

Usage: summarise.py REPORT_DIR OUT_DIR
Writes OUT_DIR/runs/<name>.json (each run's per-iteration numbers, small)
and prints the markdown table of docs/results.md. A run counts as solved
from its first solved iteration on only if it stays solved; "within 15 %"
compares predicted and actual cost-to-go at every solved iteration.
"""
import json, os, sys, glob

src, out = sys.argv[1], sys.argv[2]
os.makedirs(os.path.join(out, "runs"), exist_ok=True)
rows = {}
for path in sorted(glob.glob(os.path.join(src, "*.json"))):
    name = os.path.basename(path)[:-5]
    r = json.load(open(path))
    wall = None
    done = os.path.join(src, name + ".done")
    if os.path.exists(done):
        wall = float(open(done).read().strip())
    its = []
    for it in r["iterations"]:
        rel = it["relations"][0] if it["relations"] else None
        learned = rel.get("learned") if rel else None
        its.append({
            "iteration": it["iteration"],
            "n": it["training_set_size"],
            "actual": round(it["actual_cost_to_go"], 3),
            "predicted": round(it["predicted_cost_to_go"], 3),
            "solved": it["solved"],
            "warnings": it["warnings"],
            "sigma_kappa": it["sigma_kappa"],
            "law_residual_rms": rel and rel.get("law_residual_rms"),
            "learned_improvement": rel and rel.get("learned_improvement"),
            "learned": learned and {"terms": learned["terms"],
                                    "coefficients": learned["coefficients"],
                                    "std_errors": learned["std_errors"]},
            "train_s": round(it["train_seconds"], 2),
            "optimise_s": round(it["optimise_seconds"], 2),
        })
    rec = {"name": name, "system": r["system"], "method": r["method"],
           "relation": r["relation"], "seed": r["seed"], "horizon": r["horizon"],
           "random_cost_to_go": r["random_cost_to_go"], "wall_s": wall,
           "iterations": its}
    json.dump(rec, open(os.path.join(out, "runs", name + ".json"), "w"), indent=1)
    key = (r["system"], r["method"], r["relation"] if r["method"] != "standard" else "-")
    rows.setdefault(key, []).append(rec)

print("| system | method | relation | seeds | solved at the end | first solved iteration by seed | solved iterations with predicted within 15 % of actual (worst) | last iteration: actual, predicted (median) | warnings (iterations) | learned a, b ± se (last iteration, by seed) | median wall s |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for key, recs in rows.items():
    recs.sort(key=lambda r: r["seed"])
    first = []
    end = 0
    dev = 0.0
    within = solved_its = 0
    lasts = []
    warn = 0
    learned = []
    walls = []
    for r in recs:
        its = r["iterations"]
        f = next((it["iteration"] for it in its if it["solved"]), None)
        first.append(f"{r['seed']}: {f if f else '—'}")
        end += its[-1]["solved"] if its else 0
        for it in its:
            if it["solved"]:
                e = abs(it["predicted"] / it["actual"] - 1)
                dev = max(dev, e)
                solved_its += 1
                within += e <= 0.15
            warn += bool(it["warnings"])
        if its:
            lasts.append((its[-1]["actual"], its[-1]["predicted"]))
            l = its[-1]["learned"]
            if l:
                c, s = l["coefficients"], l["std_errors"]
                learned.append(f"{c[0]:.3f}±{s[0]:.3f}, {c[1]:.3f}±{s[1]:.3f}")
        if r["wall_s"]:
            walls.append(r["wall_s"])
    med = lambda v: sorted(v)[len(v) // 2] if v else float("nan")
    n_its = sum(len(r["iterations"]) for r in recs)
    print(f"| {key[0]} | {key[1]} | {key[2]} | {len(recs)} | {end}/{len(recs)} | {', '.join(first)} | {within}/{solved_its} ({100*dev:.0f} %) | "
          f"{med([a for a, _ in lasts]):.1f}, {med([p for _, p in lasts]):.1f} | {warn}/{n_its} | {'; '.join(learned) or '—'} | {med(walls):.0f} |")
