"""Behaviour check across a code change: the same episodes from two checkouts, coverage lists compared.

    git worktree add /tmp/before <old commit>
    python experiments/behaviour_check.py run --src /tmp/before --out runs/check/before
    python experiments/behaviour_check.py run --src .           --out runs/check/after
    python experiments/behaviour_check.py compare runs/check/before runs/check/after [--json out.json]
    python experiments/behaviour_check.py compare-results before.json after.json   # two benchmark result files

`run` calls ``python -m magijax.cli explore`` of the checkout ``--src`` (PYTHONPATH) for every policy on
each scene (default: castle_60m and vizdoom_my_way_home, start 0, 20 steps, cpu preset), pinned to one core
with single-threaded XLA so that both sides run the same arithmetic, and keeps each metrics.json.
`compare` reports, per episode, whether the coverage, poses, actions and imagined gains are identical and
the largest coverage difference. Finished episodes are skipped on a rerun. `compare-results` does the same
for two result files of experiments/benchmark.py (the same episodes run by two code versions): per episode
whether the coverage list is identical and its AUC / final coverage on both sides, then per policy the
means and the paired magician - greedy difference on both sides.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from magijax.policies import POLICIES

SCENES = ("castle_60m", "vizdoom_my_way_home")  # an outdoor and an indoor dev scene


def run(args) -> None:
    src = Path(args.src).resolve()
    out = Path(args.out)
    env = dict(os.environ, PYTHONPATH=str(src),
               XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    core = sorted(os.sched_getaffinity(0))[-1]
    for scene in args.scenes.split(","):
        for policy in args.policies.split(","):
            folder = out / f"{scene}_{policy}"
            if (folder / "metrics.json").is_file():
                continue
            cmd = [sys.executable, "-m", "magijax.cli", "explore", "--scene", scene, "--policy", policy,
                   "--steps", str(args.steps), "--start", "0", "--seed", "0", "--preset", args.preset,
                   "--quiet", "--out", str(folder)]
            r = subprocess.run(cmd, env=env, cwd="/", capture_output=True, text=True,
                               preexec_fn=lambda: os.sched_setaffinity(0, {core}))
            line = (r.stdout.strip().splitlines() or [""])[-1]
            print(line if r.returncode == 0 else f"{scene} {policy}: FAILED\n{r.stderr[-2000:]}", flush=True)


def compare(args) -> int:
    a, b = Path(args.a), Path(args.b)
    rows, same_all = [], True
    print("| episode | coverage | c2w | actions | gains | max coverage diff | compile_s a / b |")
    print("|---|---|---|---|---|---|---|")
    for f in sorted(a.glob("*/metrics.json")):
        g = b / f.parent.name / "metrics.json"
        if not g.is_file():
            print(f"| {f.parent.name} | missing in {b} | | | | | |")
            same_all = False
            continue
        ma, mb = json.loads(f.read_text()), json.loads(g.read_text())
        same = {k: ma[k] == mb[k] for k in ("coverage", "c2w", "actions", "gains")}
        diff = max(abs(x - y) for x, y in zip(ma["coverage"], mb["coverage"]))
        same_all &= all(same.values())
        rows.append(dict(episode=f.parent.name, **same, max_coverage_diff=diff, coverage_a=ma["coverage"],
                         coverage_b=mb["coverage"], compile_s=[ma.get("compile_s"), mb.get("compile_s")]))
        print(f"| {f.parent.name} | " + " | ".join("identical" if same[k] else "DIFFERS" for k in same)
              + f" | {diff:.2g} | {ma.get('compile_s', 0):.1f} / {mb.get('compile_s', 0):.1f} |")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"a": str(a), "b": str(b), "identical": same_all,
                                               "episodes": rows}, indent=1))
    print("all identical" if same_all else "some episodes differ")
    return 0 if same_all else 1


def compare_results(args) -> int:
    import numpy as np

    def rows(path):
        return {(e["scene"], e["policy"], e["start"]): e for e in json.loads(Path(path).read_text())["episodes"]}

    a, b = rows(args.a), rows(args.b)
    keys = sorted(set(a) & set(b))
    print(f"{len(keys)} episodes in both ({len(a)} in {args.a}, {len(b)} in {args.b})\n")
    print("| scene | policy | start | coverage | AUC a / b | final a / b |")
    print("|---|---|---|---|---|---|")
    same_n = 0
    for k in keys:
        same = a[k]["coverage"] == b[k]["coverage"]
        same_n += same
        print(f"| {k[0]} | {k[1]} | {k[2]} | {'identical' if same else 'differs'} | {a[k]['auc']:.3f} / "
              f"{b[k]['auc']:.3f} | {a[k]['final_coverage']:.3f} / {b[k]['final_coverage']:.3f} |")
    print(f"\nidentical coverage: {same_n} of {len(keys)}\n")
    print("| policy | episodes | AUC a | AUC b | final a | final b |")
    print("|---|---|---|---|---|---|")
    for pol in dict.fromkeys(k[1] for k in keys):
        ks = [k for k in keys if k[1] == pol]
        m = lambda side, f: np.mean([side[k][f] for k in ks])  # noqa: E731
        print(f"| {pol} | {len(ks)} | {m(a, 'auc'):.3f} | {m(b, 'auc'):.3f} | {m(a, 'final_coverage'):.3f} | "
              f"{m(b, 'final_coverage'):.3f} |")
    pairs = [k for k in keys if k[1] == "magician" and (k[0], "greedy", k[2]) in a and (k[0], "greedy", k[2]) in b]
    if pairs:
        for name, side in (("a", a), ("b", b)):
            d_auc = [side[k]["auc"] - side[(k[0], "greedy", k[2])]["auc"] for k in pairs]
            d_fin = [side[k]["final_coverage"] - side[(k[0], "greedy", k[2])]["final_coverage"] for k in pairs]
            print(f"\nmagician - greedy ({name}): AUC {100 * np.mean(d_auc):+.1f} pp, final {100 * np.mean(d_fin):+.1f} pp, "
                  f"magician higher AUC in {sum(x > 0 for x in d_auc)} of {len(pairs)}")
    return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--src", required=True, help="checkout whose magijax/ runs")
    r.add_argument("--out", required=True)
    r.add_argument("--scenes", default=",".join(SCENES))
    r.add_argument("--policies", default=",".join(POLICIES))
    r.add_argument("--steps", type=int, default=20)
    r.add_argument("--preset", default="cpu")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    c.add_argument("--json", default=None, help="also write the comparison (with both coverage lists) here")
    c = sub.add_parser("compare-results")
    c.add_argument("a")
    c.add_argument("b")
    args = ap.parse_args()
    if args.cmd == "run":
        run(args)
    elif args.cmd == "compare-results":
        sys.exit(compare_results(args))
    else:
        sys.exit(compare(args))


if __name__ == "__main__":
    main()
