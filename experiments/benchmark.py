"""The paper's Table 2 on our scenes: random / greedy / frontier / magician on a split, resumable.

    python experiments/benchmark.py                      # test split, starts 0-2, 100 steps, cpu preset (~1 h here)
    python experiments/benchmark.py --split dev          # the dev split
    python experiments/benchmark.py --quick              # 2 test scenes, start 0, 10 steps, tiny preset (minutes)
    python experiments/benchmark.py --full --ray auto    # starts 0-4 (the paper's five), on a cluster
    python experiments/benchmark.py --table-only         # tables and figure from the committed result file
    python experiments/benchmark.py --merge A.json --merge B.json --results C.json   # two runs' episodes as one table
    python experiments/benchmark.py --table-only --results docs/results/dev_rerun_online_parts.json \
        --scenes castle_60m,arras_belfry --compare docs/results/imagination_dev.json:magician
                                          # two scenes' tables (printed only), paired with another file's episodes
    python experiments/benchmark.py --split dev --scenes vizdoom_my_way_home,openarena_oa_dm4 --agent wheeled \
        --results docs/results/benchmark_indoor_wheeled.json   # the indoor setting, wheeled robot

Each (scene, policy, start) is one episode (seed = start) of a grid (`magijax.grid`: lockstep batches,
one result file per finished episode under ``--out``, a rerun resumes). At the end the script writes
``--results`` (default docs/results/benchmark_<split>.json: one compact row per episode and the command,
preset, machine and date), its tables as Markdown beside it, and the coverage-versus-step figure
docs/<results name>_coverage.png (mean and ± std band over episodes, per policy). It also pictures one
trajectory (docs/<results name>_trajectory.png: magician on the first scene, first start; its poses are in
the result file). ``--table-only`` recomputes the tables and figures from ``--results`` alone. The test split's meshes are read from
``--scenes-dir`` (default ``$MAGIJAX_SCENES``, else ../shared/scenes beside the checkout); bundled names
need no folder.

Tables (`magijax.summary`): per policy and per scene, AUC and final coverage as mean ± std over starts;
paired magician - other differences (same scene and start); Comp.(%) / Comp.(cm) on the indoor scenes
(the loader detects every test-split mesh as outdoor, so only dev indoor scenes show them).
Every ExploreConfig field is a flag (`magijax.config.add_arguments`), e.g. ``--agent wheeled``.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import shlex
import sys
from pathlib import Path

from magijax.config import add_arguments, config_from, enable_compilation_cache, overrides_from, use_host_devices
from magijax.grid import add_grid_arguments, index_list, positive_int, run_grid_from, script_main
from magijax.policies import POLICIES
from magijax.scene import SPLITS, find_scene, load_scene
from magijax.summary import (compact, compare_table, compare_with, completeness_table, load_results, merge_results,
                             paired_table, plot_curves, policy_table, save_results, select, update_page)

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def scenes_dir_default() -> str | None:
    env = os.environ.get("MAGIJAX_SCENES")
    if env:
        return env
    shared = ROOT.parent / "shared" / "scenes"
    return str(shared) if shared.is_dir() else None


def scene_paths(names, scenes_dir) -> list[str]:
    """Each scene as a mesh path (bundled or in ``scenes_dir``), so that any worker can load it."""
    try:
        return [str(find_scene(n, scenes_dir)) for n in names]
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"benchmark.py: error: {e} (give --scenes-dir)") from None


def report(rows, meta, policies, scenes, fig_path: Path | None, compare=()) -> str:
    """The Markdown of a benchmark result: tables, the paired differences against the same episodes of other
    result files (``compare``: ``FILE:POLICY`` specs, `summary.compare_with`), then the figure's link."""
    names = [Path(s).stem for s in scenes]
    indoor = [s for s in names if any(r.get("comp_pct") is not None for r in select(rows, scene=s))]
    setting = f"Preset `{meta.get('preset')}`, {meta.get('steps')} steps, starts {meta.get('starts')}"
    out = [f"Command: `{meta.get('command', '?')}`  "]
    if meta.get("parts"):  # a merged file (`summary.merge_results`): each part's own command, machine and date
        out += [f"{setting}; the parts:", ""] + [
            f"- `{q.get('command')}`: {', '.join(q.get('policies') or [])}; machine: {q.get('machine')}; date "
            f"{q.get('date')}" for q in meta["parts"]] + [""]
    else:
        out += [f"{setting}; machine: {meta.get('machine')}; date {meta.get('date')}.", ""]
    out += [
        policy_table(rows, policies, names), "", "Paired differences (same scene and start), percentage points, "
        "mean ± std over pairs:", "", paired_table(rows, "magician", [p for p in policies if p != "magician"], names)]
    if indoor:
        out += ["", "Indoor scenes, MP3D-style completeness (5 cm):", "", completeness_table(rows, policies, indoor)]
    if compare:
        comps = [compare_with(select(rows, policy=spec.rpartition(":")[2]), spec) for spec in compare]
        out += ["", "Paired against the same episodes (scene, start, seed) of other result files, the same policy "
                "(this run - that one):", "", compare_table(comps)]
    if fig_path is not None:
        out += ["", f"Figure: `{fig_path.relative_to(ROOT) if fig_path.is_relative_to(ROOT) else fig_path}`"]
    return "\n".join(out)


def example_of(records) -> dict | None:
    """The trajectory the report pictures: magician's episode on the first scene, first start."""
    for r in records:
        if r is not None and r["policy"] == "magician":
            return {k: r[k] for k in ("scene", "policy", "seed", "start", "auc", "final_coverage", "c2w")}
    return None


def plot_example(path: Path, example: dict, scenes_dir) -> None:
    """Top view of the example episode's path over its scene's true surface (`report.plot_trajectory`)."""
    from magijax.metrics import surface_samples
    from magijax.report import plot_trajectory

    scene = load_scene(example["scene"], scenes_dir)
    title = (f"{example['scene']} {example['policy']} start {example['start']}\nAUC {example['auc']:.3f}, "
             f"final {example['final_coverage']:.3f}")
    plot_trajectory(path, surface_samples(scene, 20_000), np.asarray(example["c2w"]), title, box=scene.camera_box)


def write_outputs(rows, meta, results: Path, fig: Path, policies, scenes, scenes_dir=None, compare=()) -> str:
    groups = {p: select(rows, policy=p) for p in policies}
    plot_curves(fig, groups, f"{meta.get('split')} split: coverage (mean ± std over episodes)")
    if meta.get("example"):
        plot_example(fig.with_name(fig.name.replace("_coverage", "_trajectory")), meta["example"], scenes_dir)
    text = report(rows, meta, policies, scenes, fig, compare)
    results.with_suffix(".md").write_text(text + "\n")
    update_page(DOCS / "benchmarks.md", results.stem, text)
    return text


def main(argv=None):
    use_host_devices()  # before JAX starts
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="test", choices=("test", "dev", "all"))
    ap.add_argument("--scenes", default=None, help="comma-separated names or paths (default: the split's)")
    ap.add_argument("--scenes-dir", default=scenes_dir_default(), help="folder of the test split's meshes")
    ap.add_argument("--policies", default=",".join(POLICIES))
    ap.add_argument("--starts", type=index_list, default=None, help="comma-separated start indices (default 0,1,2; --full 0-4)")
    ap.add_argument("--steps", type=positive_int, default=None, help="moves per episode (default 100; --quick 10)")
    ap.add_argument("--quick", action="store_true", help="2 scenes, start 0, 10 steps, tiny preset")
    ap.add_argument("--full", action="store_true", help="starts 0-4")
    ap.add_argument("--out", default=None, help="grid folder (default runs/<results name>)")
    ap.add_argument("--results", default=None, help="result file (default docs/results/benchmark_<split>.json)")
    ap.add_argument("--table-only", action="store_true", help="tables and figure from --results, run nothing")
    ap.add_argument("--merge", action="append", default=[], metavar="RESULTS.json",
                    help="write --results from the episodes of these result files (parts of one experiment: the "
                         "same split, preset, rules, steps, starts and settings, together every policy on every "
                         "scene once), then its tables and figure; run nothing (repeatable)")
    ap.add_argument("--compare", action="append", default=[], metavar="RESULTS.json:POLICY",
                    help="paired differences of this run's POLICY episodes against the same episodes of a result "
                         "file of this script or of experiments/imagination.py (repeatable)")
    add_grid_arguments(ap)
    add_arguments(ap)
    ap.set_defaults(preset=None)
    args = ap.parse_args(argv)
    if args.quick and args.full:
        ap.error("--quick and --full exclude each other")
    args.preset = args.preset or ("tiny" if args.quick else "cpu")
    try:
        config_from(args)
    except ValueError as e:
        ap.error(str(e))
    tag = args.split + ("_quick" if args.quick else "")
    results = Path(args.results or (ROOT / "runs" / f"benchmark_{tag}.json" if args.quick
                                    else DOCS / "results" / f"benchmark_{tag}.json"))
    fig = (results.parent if args.quick else DOCS) / f"{results.stem}_coverage.png"
    policies = [p for p in args.policies.split(",") if p]
    if args.merge:
        if args.table_only or not args.results:
            ap.error("--merge writes --results (give it) and excludes --table-only")
        try:
            rows, meta = merge_results(args.merge)
        except (ValueError, OSError) as e:
            ap.error(str(e))
        meta["command"] = "python experiments/benchmark.py " + shlex.join(sys.argv[1:] if argv is None else argv)
        meta = save_results(results, rows, meta)
        print(write_outputs(rows, meta, results, fig, meta["policies"], meta["scenes"], args.scenes_dir, args.compare))
        return
    if args.table_only:
        rows, meta = load_results(results)
        if args.scenes:  # the tables of these scenes only, printed; nothing is written
            names = args.scenes.split(",")
            print(report(select(rows, scene=tuple(names)), meta, meta["policies"], names, None, args.compare))
            return
        print(write_outputs(rows, meta, results, fig, meta["policies"], meta["scenes"], args.scenes_dir, args.compare))
        return
    names = args.scenes.split(",") if args.scenes else (
        list(SPLITS["test"]) + list(SPLITS["dev"]) if args.split == "all" else list(SPLITS[args.split]))
    if args.quick and not args.scenes:
        names = names[:2]
    scenes = scene_paths(names, args.scenes_dir)
    starts = (args.starts if args.starts else
              [0] if args.quick else list(range(5)) if args.full else [0, 1, 2])
    args.steps = args.steps if args.steps is not None else 10 if args.quick else 100
    args.out = args.out or str(ROOT / "runs" / results.stem)
    fields = overrides_from(args)
    specs = [dict(scene=s, policy=p, seed=k, start=k, rules=args.rules, **fields)
             for k in starts for s in scenes for p in policies]
    enable_compilation_cache()
    records = run_grid_from(args, specs)
    rows = [compact(r) for r in records if r is not None]
    meta = {"command": ("python experiments/benchmark.py " + shlex.join(sys.argv[1:] if argv is None else argv)).strip(),
            "split": args.split, "preset": args.preset, "rules": args.rules or "default", "steps": args.steps,
            "starts": starts, "policies": policies, "scenes": [Path(s).stem for s in scenes],
            "overrides": fields, "devices": sorted({r["devices"] for r in rows}), "example": example_of(records)}
    meta = save_results(results, rows, meta)
    print(write_outputs(rows, meta, results, fig, policies, meta["scenes"], args.scenes_dir, args.compare))
    print(f"\nwrote {results}, {results.with_suffix('.md')} and {fig}")


if __name__ == "__main__":
    script_main(main)
