"""Speed of batched episodes (`explore_batch`) against episodes one by one, compile included.

    python experiments/batch_speed.py [--quick] [--steps 10] [--sweep-steps 5] [--json docs/results/batch_speed.json]

Two measurements, each in fresh processes with a cold persistent compilation cache (a new folder):

1. Throughput: B = 1, 4, 16 magician episodes (castle_60m, seeds 0 .. B-1, start = seed mod 5, the preset's
   N_b / N_d) as one lockstep batch in one process: episode-steps per second after the first step (the
   compile), the first step's time (compile, once per batch shape), and the process's peak resident memory,
   in total and per episode (and the marginal memory of one more episode, between B = 1 and the largest B).
2. An 8-episode (N_b, N_d) grid on castle_60m (seed 0): one `explore_batch` in one process against the same
   episodes one by one, each its own ``magijax explore`` process (as a grid ran before batching): wall time
   of the whole grid from outside, compile included; the ratio is the speed-up.

``--grid-only`` skips the throughput sweep (e.g. ``--grid-only --steps 100`` for 100-step episodes).
``--host-devices N``: JAX CPU devices per process (`config.use_host_devices`; default: the cores, as the CLI
does), so a batch's shards run in parallel. ``--quick`` uses the tiny preset and B = 1, 2, 4 (a smoke run, no figures). Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GRID = [(1, 1), (2, 2), (5, 5), (10, 10), (2, 5), (5, 2), (10, 5), (5, 10)]  # (N_b, N_d)


def child(args) -> None:
    """Run one batch in this process and print its figures as JSON."""
    from magijax.config import enable_compilation_cache, use_host_devices

    use_host_devices()  # $MAGIJAX_HOST_DEVICES, set by the parent
    from magijax.explore import explore_batch

    enable_compilation_cache()
    specs = json.loads(args.specs)
    t = time.perf_counter()
    eps = explore_batch(specs, steps=args.steps, preset=args.preset)
    wall = time.perf_counter() - t
    step_s = eps[0].step_s
    print(json.dumps({"wall_s": wall, "compile_s": eps[0].compile_s, "first_step_s": float(step_s[0]),
                      "later_steps_s": float(step_s[1:].sum()), "batch": eps[0].batch,
                      "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                      "devices": eps[0].devices, "final_coverage": [e.final_coverage for e in eps]}))


def run_child(specs, steps, preset, cache, devices) -> dict:
    env = dict(os.environ, MAGIJAX_COMPILE_CACHE=cache, MAGIJAX_HOST_DEVICES=str(devices))
    cmd = [sys.executable, __file__, "_child", "--specs", json.dumps(specs), "--steps", str(steps), "--preset", preset]
    t = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(out.stderr[-3000:])
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    rec["process_s"] = time.perf_counter() - t
    return rec


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd")
    c = sub.add_parser("_child")
    c.add_argument("--specs")
    c.add_argument("--steps", type=int)
    c.add_argument("--preset")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=10, help="steps of each grid episode (default 10)")
    ap.add_argument("--sweep-steps", type=int, default=5, help="steps of the throughput sweep (default 5)")
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--grid-only", action="store_true", help="only the grid comparison (e.g. with --steps 100)")
    ap.add_argument("--host-devices", type=int, default=None,
                    help="JAX CPU devices per process (config.use_host_devices; default: the cores)")
    args = ap.parse_args()
    if args.cmd == "_child":
        return child(args)
    preset = "tiny" if args.quick else "cpu"
    from magijax.config import use_host_devices

    devices = use_host_devices(args.host_devices)
    sizes = (1, 2, 4) if args.quick else (1, 4, 16)
    steps, sweep_steps = (3, 2) if args.quick else (args.steps, args.sweep_steps)
    head = (f"castle_60m, magician, {preset} preset | {platform.machine()} {os.cpu_count()} cores, "
            f"{devices} host device(s) per process, load {os.getloadavg()[0]:.2f} at start, {time.strftime('%Y-%m-%d')}")
    print(head, flush=True)
    results = {"machine": head, "sweep": [], "grid": {}}
    if not args.grid_only:
        sweep(results, sizes, sweep_steps, preset, devices)
    grid_run(results, steps, preset, devices)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


def sweep(results, sizes, sweep_steps, preset, devices) -> None:
    print(f"\nThroughput ({sweep_steps} steps per episode, one lockstep batch per process):\n")
    print("| B | first step (compile) s | episode-steps / s after it | peak RSS MB | per episode MB |")
    print("|---|---|---|---|---|")
    for b in sizes:
        specs = [dict(scene="castle_60m", policy="magician", seed=s) for s in range(b)]
        with tempfile.TemporaryDirectory() as cache:
            r = run_child(specs, sweep_steps, preset, cache, devices)
        r["B"] = b
        r["episode_steps_per_s"] = b * sweep_steps / r["later_steps_s"]
        results["sweep"].append(r)
        print(f"| {b} | {r['first_step_s']:.1f} | {r['episode_steps_per_s']:.3f} | {r['maxrss_mb']:.0f} | "
              f"{r['maxrss_mb'] / b:.0f} |", flush=True)
    lo, hi = results["sweep"][0], results["sweep"][-1]
    marginal = (hi["maxrss_mb"] - lo["maxrss_mb"]) / (hi["B"] - lo["B"])
    results["marginal_mb_per_episode"] = marginal
    print(f"\nmarginal memory of one more episode in a batch: {marginal:.0f} MB")


def grid_run(results, steps, preset, devices) -> None:

    grid = [dict(scene="castle_60m", policy="magician", seed=0, n_beams=nb, horizon=nd) for nb, nd in GRID]
    print(f"\n{len(grid)}-episode (N_b, N_d) grid, {steps} steps each, compile included:\n", flush=True)
    with tempfile.TemporaryDirectory() as cache:
        batched = run_child(grid, steps, preset, cache, devices)
    one_by_one = []
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as outs:
        env = dict(os.environ, MAGIJAX_COMPILE_CACHE=cache, MAGIJAX_HOST_DEVICES=str(devices))
        for nb, nd in GRID:
            cmd = [sys.executable, "-m", "magijax.cli", "explore", "--scene", "castle_60m", "--policy", "magician",
                   "--seed", "0", "--steps", str(steps), "--preset", preset, "--nb", str(nb), "--nd", str(nd),
                   "--quiet", "--out", str(Path(outs) / f"{nb}_{nd}")]
            t = time.perf_counter()
            subprocess.run(cmd, env=env, check=True, capture_output=True)
            process_s = time.perf_counter() - t
            m = json.loads((Path(outs) / f"{nb}_{nd}" / "metrics.json").read_text())
            one_by_one.append({"process_s": process_s, "compile_s": m["compile_s"],
                               "final_coverage": m["final_coverage"]})
    total = sum(r["process_s"] for r in one_by_one)
    same = [r["final_coverage"] for r in one_by_one] == batched["final_coverage"]
    results["grid"] = {"steps": steps, "settings": GRID, "batched": batched, "one_by_one": one_by_one,
                       "speedup": total / batched["process_s"], "same_final_coverage": same}
    print("| run | wall s (processes, compile included) | compile s |")
    print("|---|---|---|")
    print(f"| one by one, {len(grid)} processes | {total:.0f} | {sum(r['compile_s'] for r in one_by_one):.0f} "
          f"(one per episode) |")
    print(f"| one batch of {len(grid)}, one process | {batched['process_s']:.0f} | {batched['compile_s']:.0f} (once) |")
    print(f"\nspeed-up {total / batched['process_s']:.2f}x; final coverages equal: {same}; "
          f"load {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
