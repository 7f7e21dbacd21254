"""Compare the four policies on dev scenes x start poses (AUC and final coverage), resumably.

    python experiments/evaluate.py --out runs/eval [--scenes castle_60m,...] [--starts 0,1,2] [--steps 100]
                                   [--policies magician,greedy,random,frontier] [--preset cpu] [--rules authors]
                                   [--nb 10 --nd 10] [--fog 0 ...] [--workers 2]

Every ExploreConfig field is a flag (`magijax.config.add_arguments`, the same flags as `magijax explore`).

Each episode writes OUT/<scene>/<policy>_start<k>.json (its metrics.json) as soon as it ends; a rerun skips
episodes already written, so an interrupted evaluation loses at most the episode in flight. Episodes run in
the order start, scene, policy, so the first start of every scene is done first. ``--workers N`` runs N
processes taking episodes from one queue, each pinned to one CPU core with single-threaded XLA (on this
2-core machine two pinned workers finish about 1.8x more episodes per hour than one process using both
cores); each worker's wall times are then single-core times. At the end (and with --table-only) it prints
Markdown tables of means per policy and per scene, and the wall time per 100-step episode.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from magijax.config import add_arguments, config_from, enable_compilation_cache
from magijax.policies import POLICIES
from magijax.scene import SPLITS


def run(args) -> None:
    from magijax import explore, load_scene

    out = Path(args.out)
    todo = [(s, p, k) for k in args.starts for s in args.scenes for p in args.policies
            if not (out / s / f"{p}_start{k}.json").is_file()]
    tag = "" if args.shard is None else f"worker {args.shard}: "
    print(f"{tag}{len(todo)} episodes to run ({args.preset} preset, {args.steps} steps), results in {out}/",
          flush=True)
    scenes = {}
    for i, (s, p, k) in enumerate(todo):
        if args.shard is not None and ((out / s / f"{p}_start{k}.json").is_file()
                                       or not claim(out / s / f"{p}_start{k}.claim")):
            continue  # another worker has done it or has it
        scene = scenes.setdefault(s, load_scene(s))
        t = time.perf_counter()
        ep = explore(scene, p, steps=args.steps, seed=k, start=k, config=args.config)
        ep.preset, ep.rules = args.preset, args.rules
        path = out / s / f"{p}_start{k}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        m = ep.metrics()
        m["load_avg"] = os.getloadavg()[0]
        m["workers"] = args.workers
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(m))
        tmp.replace(path)  # atomic: a killed run never leaves a half-written result
        path.with_suffix(".claim").unlink(missing_ok=True)
        print(f"{tag}[{i + 1}/{len(todo)}] {s:22s} {p:9s} start {k}: AUC {ep.auc:.3f} final {ep.final_coverage:.3f} "
              f"refused {ep.refusals:3d}  {time.perf_counter() - t:6.1f} s", flush=True)


def check_resume(args) -> None:
    """Refuse to resume into ``--out`` when its finished episodes were run with other settings (steps or the
    resolved config), which would mix two experiments in one table."""
    want = args.config.to_dict()
    for f in sorted(Path(args.out).glob("*/*_start*.json")):
        m = json.loads(f.read_text())
        if m.get("config") != want or m.get("steps") != args.steps:
            diff = sorted(k for k in want if (m.get("config") or {}).get(k) != want[k])
            raise SystemExit(f"{f} was run with other settings ({'steps, ' if m.get('steps') != args.steps else ''}"
                             f"{', '.join(diff) or 'config'}); use another --out or the same settings")


def claim(path: Path) -> bool:
    """Atomically claim one episode for this worker (workers take episodes from one shared queue)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return False
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    return True


def run_workers(args) -> None:
    """Run ``args.workers`` pinned single-threaded copies of this script on one episode queue and wait."""
    for stale in Path(args.out).glob("*/*.claim"):  # claims of an interrupted run
        stale.unlink()
    cores = sorted(os.sched_getaffinity(0))
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
                                      " intra_op_parallelism_threads=1").strip())
    procs = []
    for i in range(args.workers):
        core = cores[i % len(cores)]
        cmd = [sys.executable, __file__, *sys.argv[1:], "--shard", str(i)]
        procs.append(subprocess.Popen(cmd, env=env, preexec_fn=lambda c=core: os.sched_setaffinity(0, {c})))
    try:
        codes = [p.wait() for p in procs]
    except KeyboardInterrupt:
        for p in procs:
            p.terminate()
        raise
    if any(codes):
        raise SystemExit(f"a worker failed (exit codes {codes}); rerun to resume")


def table(args) -> str:
    out = Path(args.out)
    rows = {}
    for s in args.scenes:
        for p in args.policies:
            for k in args.starts:
                f = out / s / f"{p}_start{k}.json"
                if f.is_file():
                    m = json.loads(f.read_text())
                    rows.setdefault(p, []).append((s, m["auc"], m["final_coverage"], m["wall_s"], m["steps"],
                                                   m["refusals"], k))
    lines = ["| policy | episodes | AUC | final coverage | refused moves / episode | wall s / 100 steps |",
             "|---|---|---|---|---|---|"]
    for p in args.policies:
        r = rows.get(p, [])
        if not r:
            continue
        auc = np.mean([x[1] for x in r])
        fin = np.mean([x[2] for x in r])
        ref = np.mean([x[5] for x in r])
        wall = np.mean([x[3] * 100.0 / x[4] for x in r])
        lines.append(f"| {p} | {len(r)} | {auc:.3f} | {fin:.3f} | {ref:.1f} | {wall:.0f} |")
    if "magician" in rows:
        # paired differences over the episodes both policies finished (same scene and start)
        done = {(x[0], x[6]): x for x in rows["magician"]}
        for p in args.policies:
            if p == "magician" or p not in rows:
                continue
            pairs = [(done[(x[0], x[6])], x) for x in rows[p] if (x[0], x[6]) in done]
            if pairs:
                d_auc = 100 * np.mean([a[1] - b[1] for a, b in pairs])
                d_fin = 100 * np.mean([a[2] - b[2] for a, b in pairs])
                wins = sum(a[1] > b[1] for a, b in pairs)
                lines.append(f"\nmagician - {p} over {len(pairs)} paired episodes: AUC {d_auc:+.1f} pp, final "
                             f"coverage {d_fin:+.1f} pp; magician has the higher AUC in {wins} of {len(pairs)}")
    lines += ["", "Wall seconds per 100-step episode (mean over starts):", "",
              "| scene | " + " | ".join(args.policies) + " |", "|---|" + "---|" * len(args.policies)]
    for s in args.scenes:
        cells = []
        for p in args.policies:
            r = [x for x in rows.get(p, []) if x[0] == s]
            cells.append(f"{np.mean([x[3] * 100.0 / x[4] for x in r]):.0f}" if r else "-")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += ["", "| scene | " + " | ".join(f"{p} AUC / final" for p in args.policies) + " |",
              "|---|" + "---|" * len(args.policies)]
    for s in args.scenes:
        cells = []
        for p in args.policies:
            r = [x for x in rows.get(p, []) if x[0] == s]
            cells.append(f"{np.mean([x[1] for x in r]):.3f} / {np.mean([x[2] for x in r]):.3f} (n={len(r)})"
                         if r else "-")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/eval")
    ap.add_argument("--scenes", default=",".join(SPLITS["dev"]), help="comma-separated (default: the dev split)")
    ap.add_argument("--policies", default=",".join(POLICIES))
    ap.add_argument("--starts", default="0,1,2")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--table-only", action="store_true")
    ap.add_argument("--workers", type=int, default=1, help="parallel pinned single-threaded processes")
    ap.add_argument("--shard", type=int, default=None, help=argparse.SUPPRESS)
    add_arguments(ap)
    args = ap.parse_args()
    try:
        args.config = config_from(args)
    except ValueError as e:
        ap.error(str(e))
    args.scenes = [s for s in args.scenes.split(",") if s]
    args.policies = [p for p in args.policies.split(",") if p]
    args.starts = [int(k) for k in args.starts.split(",") if k]
    if args.workers < 1:
        ap.error("--workers must be >= 1")
    if args.shard is None:
        check_resume(args)
    if not args.table_only:
        enable_compilation_cache()
        if args.workers > 1 and args.shard is None:
            run_workers(args)
        else:
            run(args)
    if args.shard is not None:
        return
    print(table(args))


if __name__ == "__main__":
    main()
