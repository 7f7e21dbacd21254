"""Compare the four policies on dev scenes x start poses (AUC and final coverage), resumably.

    python experiments/evaluate.py --out runs/eval [--scenes castle_60m,...] [--starts 0,1,2] [--steps 100]
                                   [--policies magician,greedy,random,frontier] [--preset cpu] [--rules authors]
                                   [--nb 10 --nd 10] [--fog 0 ...] [--batch-size 8] [--workers 1] [--ray auto]

Every ExploreConfig field is a flag (`magijax.config.add_arguments`, the same flags as `magijax explore`).
The episodes (seed = start) run as a grid (`magijax.grid`): lockstep batches of ``--batch-size`` episodes
(magician and greedy share batches; random and frontier have their own), in ``--workers`` local processes or
as Ray tasks (``--ray``). Each finished episode is one result file under OUT/episodes/, named by the
fingerprint of its settings; a rerun skips what is finished, and a rerun with other settings runs its own
episodes instead of reporting the old ones. At the end (and with --table-only) it prints Markdown tables of
means per policy and per scene, and the wall time per 100-step episode (in a batch, an episode's wall time is
its batch's).
"""

from __future__ import annotations

import argparse

import numpy as np

from magijax.config import add_arguments, config_from, enable_compilation_cache, overrides_from, use_host_devices
from magijax.grid import add_grid_arguments, load_records, resolve_jobs, run_grid_from
from magijax.policies import POLICIES
from magijax.scene import SPLITS


def jobs_of(args) -> list[dict]:
    """The grid: every scene x policy x start (seed = start), with the flags' settings."""
    fields = overrides_from(args)
    return [dict(scene=s, policy=p, seed=k, start=k, rules=args.rules, **fields)
            for k in args.starts for s in args.scenes for p in args.policies]


def table(args, records) -> str:
    rows = {}
    for m in records:
        if m is not None:
            rows.setdefault(m["policy"], []).append((m["scene"], m["auc"], m["final_coverage"], m["wall_s"], m["steps"],
                                                     m["refusals"], m["start"]))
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
    use_host_devices()  # before JAX starts
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/eval")
    ap.add_argument("--scenes", default=",".join(SPLITS["dev"]), help="comma-separated (default: the dev split)")
    ap.add_argument("--policies", default=",".join(POLICIES))
    ap.add_argument("--starts", default="0,1,2")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--table-only", action="store_true", help="print the table of what is finished, run nothing")
    add_grid_arguments(ap)
    add_arguments(ap)
    args = ap.parse_args()
    try:
        config_from(args)
    except ValueError as e:
        ap.error(str(e))
    args.scenes = [s for s in args.scenes.split(",") if s]
    args.policies = [p for p in args.policies.split(",") if p]
    args.starts = [int(k) for k in args.starts.split(",") if k]
    jobs = jobs_of(args)
    if args.table_only:
        records = load_records(args.out, resolve_jobs(jobs, args.steps, args.preset))
    else:
        enable_compilation_cache()
        records = run_grid_from(args, jobs)
    print(table(args, records))


if __name__ == "__main__":
    main()
