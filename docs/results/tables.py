#!/usr/bin/env python3
"""Markdown tables for docs/results.md from a study's summary.json.

    python3 docs/results/tables.py docs/results/pendulum/summary.json

Every number is read from the summary; nothing is computed here except
formatting, µs conversion and the per-seed first-solved list.
"""
import json
import sys


def fmt(v, digits=1):
    return "—" if v is None else f"{v:.{digits}f}"


def box(b):
    if not b:
        return "—"
    return f"{b['median']:.1f} [{b['q1']:.1f}, {b['q3']:.1f}]"


def us(v):
    return "—" if v is None else f"{v * 1e6:.0f}"


def main(path):
    s = json.load(open(path))
    print(f"Command: `{s['command']}`  ")
    print(
        f"Wall time of the invocation: {s['invocation_wall_s']:.0f} s on {s['threads']} threads; "
        f"sum of run wall times {s['run_wall_s_total']:.0f} thread-s; "
        f"runs computed {s['runs_computed_now']}, reused {s['runs_reused']}.\n"
    )
    for g in s["groups"]:
        label = g["method"] if g["sigma_kappa"] == "none" else f"{g['method']} (Σκ {g['sigma_kappa']})"
        rnd = g.get("random_cost_to_go") or {}
        print(
            f"**{label}** — {g['runs']} runs, {len(g['failed'])} failed, "
            f"median run wall time {fmt(g['run_wall_s_median'], 0)} s, "
            f"random-rollout cost-to-go median {fmt(rnd.get('median'))}"
        )
        fs = g.get("first_solved") or []
        if fs:
            items = ", ".join(f"{seed}: {'—' if it is None else it}" for seed, it in fs)
            print(f"\nFirst solved iteration by seed: {items}")
        print()
        print("| it | n | solved | actual median [q1, q3] | predicted median [q1, q3] | σ_κ median | train s | optimise s | iteration s | step µs | step+Jacobians µs |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for it in g["iterations"]:
            sk = it.get("sigma_kappa_median") or []
            sk = "—" if not sk else ", ".join(f"{v:.1e}" for v in sk)
            print(
                f"| {it['iteration']} | {fmt(it['training_set_size'], 0)} | {it['solved']}/{it['runs']} "
                f"| {box(it['actual'])} | {box(it['predicted'])} | {sk} "
                f"| {fmt(it['train_s_median'])} | {fmt(it['optimise_s_median'])} "
                f"| {fmt(it.get('iteration_s_median'))} "
                f"| {us(it['predict_step_s_median'])} | {us(it['predict_step_jacobians_s_median'])} |"
            )
        print()


if __name__ == "__main__":
    main(sys.argv[1])
