"""The paper's ablations on dev scenes: N_b x N_d, N_f, proxy density, the imagined-map rules, and the
perfect-imagination bound (occupancy backends), as one resumable grid of batched episodes.

    python experiments/ablate.py                         # bound, rules, nbnd, nf: castle_60m + gothic_cathedral, start 0
    python experiments/ablate.py --sections density      # the density section (its 4x cell costs ~4 episodes)
    python experiments/ablate.py --sections bound,rules  # some sections (the report covers all finished ones)
    python experiments/ablate.py --quick                 # tiny preset, castle_60m, 4 steps (a smoke run)
    python experiments/ablate.py --full --ray auto       # 4 dev scenes x starts 0-2, on a cluster
    python experiments/ablate.py --table-only            # tables and figures from the committed result file

Sections (every episode: 100 steps, cpu preset, default rules unless the cell says otherwise; seed = start):

- ``nbnd``: magician, N_b in {1, 2, 5, 10} x N_d in {1, 2, 5, 10, 15}, N_f = 1. N_b and N_d are run-time
  values of one compiled step: every beam-search batch of the grid is compiled for N_b = 10, N_d = 15
  (`run_grid(max_sizes=)`), whatever cells it mixes, and masks its own (bit-identical to separate runs;
  tests/test_ablate.py).
- ``nf``: magician N_b = N_d = 10, N_f in {1, 2, 4, 6, 10}.
- ``density``: magician N_b = N_d = 10 with 0.5x / 1x / 2x / 4x the proxies; the occupancy budget (proxies
  re-queried per step) scales with them, so the share of the map refreshed per step stays the same, and
  the lengths measured in median proxy radii (planner safety radius, carving / marking tolerance) scale by
  x^(1/3), the growth of the radius unit's inverse for uniform proxies, so they stay about the same in metres.
- ``rules``: magician and greedy under the default rules and the paper's (``--rules authors``).
- ``bound``: magician and greedy with the occupancy backends learned (default), carving, oracle (true
  occupancy of the proxies seen so far), each with the default fog and budget; oracle without fog and budget
  (``oracle_nofog``); and oracle_everywhere (true occupancy of every proxy, never-seen and occluded ones
  too; no fog, no budget): the perfect-imagination bound. oracle_nofog -> oracle_everywhere changes only
  what the map knows of unseen space.

Cells equal across sections (the default magician cell is in four) are one episode: the grid fingerprints
each. Runs of some sections on some scenes add up: the report covers every finished episode of any section
on the run's scenes and starts and on the ``--full`` grid's. The result file (``--results``, default docs/results/ablate.json) holds one row per finished episode
with its section and cell; the tables (Markdown beside it) and figures (docs/ablate_nbnd.png,
docs/ablate_bound.png) are recomputed from it by ``--table-only``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

from magijax.config import PRESETS, add_arguments, enable_compilation_cache, resolve, use_host_devices
from magijax.grid import (add_grid_arguments, index_list, load_records, positive_int, resolve_jobs, run_grid_from,
                          script_main)
from magijax.summary import compact, load_results, mean_std, paired, pm_pp, save_results, select, update_page

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SECTIONS = ("bound", "rules", "nbnd", "nf", "density")
# the default run (fits ~90 min on a 2-core CPU: 83 min of batch time measured, docs/benchmarks.md); --quick and
# --full run every section, and density runs on its own with --sections density (26 min measured)
DEFAULT_SECTIONS = ("bound", "rules", "nbnd", "nf")
NB, ND = (1, 2, 5, 10), (1, 2, 5, 10, 15)
NF = (1, 2, 4, 6, 10)
DENSITY = (0.5, 1.0, 2.0, 4.0)
BACKENDS = ("learned", "carving", "oracle", "oracle_nofog", "oracle_everywhere")
NO_FOG = dict(fog=0.0, occupancy_budget=None)
BACKEND_SETTINGS = {"learned": {}, "carving": dict(occupancy="carving"), "oracle": dict(occupancy="oracle"),
                    "oracle_nofog": dict(occupancy="oracle", **NO_FOG),
                    "oracle_everywhere": dict(occupancy="oracle_everywhere", **NO_FOG)}
MAX_SIZES = (max(NB), max(ND))
FULL_SCENES = ("castle_60m", "gothic_cathedral", "bullring_arena", "arras_belfry")  # dev, outdoor
FULL_STARTS = (0, 1, 2)


def cells(section: str, preset: str) -> list[dict]:
    """The cells of a section: ``{"cell": label, "policy": ..., **settings}``."""
    base = PRESETS[preset]
    if section == "nbnd":
        return [dict(cell=f"N_b={b} N_d={d}", policy="magician", n_beams=b, horizon=d, replan_every=1)
                for b in NB for d in ND]
    if section == "nf":
        return [dict(cell=f"N_f={f}", policy="magician", n_beams=10, horizon=10, replan_every=f) for f in NF]
    if section == "density":
        return [dict(cell=f"density={x:g}x", policy="magician", n_beams=10, horizon=10, replan_every=1,
                     n_proxies=int(round(x * base.n_proxies)),
                     occupancy_budget=None if base.occupancy_budget is None else int(round(x * base.occupancy_budget)),
                     **({} if x == 1.0 else dict(safety_radii=round(base.safety_radii * x ** (1 / 3), 4),
                                                 tolerance_radii=round(base.tolerance_radii * x ** (1 / 3), 4))))
                for x in DENSITY]
    if section == "rules":
        return [dict(cell=f"rules={r}", policy=p, rules=r) for r in ("default", "authors")
                for p in ("magician", "greedy")]
    if section == "bound":
        return [dict(cell=f"occupancy={o}", policy=p, **BACKEND_SETTINGS[o]) for o in BACKENDS
                for p in ("magician", "greedy")]
    raise ValueError(f"unknown section {section!r}; choose from {', '.join(SECTIONS)}")


def grid(sections, scenes, starts, preset: str) -> list[tuple[str, str, dict]]:
    """(section, cell label, spec) of every episode of ``sections``, in run order."""
    out = []
    for sec in sections:
        cs = cells(sec, preset)
        for s in scenes:
            for k in starts:
                for c in cs:
                    c = dict(c)
                    out.append((sec, c.pop("cell"), dict(scene=s, seed=k, start=k, **c)))
    return out


def expand(rows: list[dict], section: str) -> list[dict]:
    """The rows of one section, each with its ``cell`` label there (an episode may serve several sections),
    kept only for the (scene, start) blocks that finished every cell of the section, so that each cell
    averages the same episodes (the default cell also serves sections run on more scenes)."""
    r = [dict(x, cell=x["cells"][section]) for x in rows if section in x["cells"]]
    want = {(c["cell"], c["policy"]) for c in cells(section, "cpu")}
    done: dict = {}
    for x in r:
        done.setdefault((x["scene"], x["start"]), set()).add((x["cell"], x["policy"]))
    full = {k for k, v in done.items() if want <= v}
    return [x for x in r if (x["scene"], x["start"]) in full]


def _cell_means(rows, metric):
    return mean_std(r[metric] for r in rows)[0] if rows else float("nan")


def tables(rows: list[dict], meta: dict) -> str:
    """Markdown tables of every section present in ``rows`` (means over scenes and starts)."""
    out = [f"Command: `{meta.get('command', '?')}`  ", f"Preset `{meta.get('preset')}`, {meta.get('steps')} steps, "
           f"scenes {', '.join(meta.get('scenes', []))}, starts {meta.get('starts')}; machine: {meta.get('machine')}; "
           f"date {meta.get('date')}. Each cell: mean over its episodes (n); a section counts the (scene, start) "
           "blocks that finished all its cells.", ""]
    sec_rows = lambda s: expand(rows, s)  # noqa: E731
    r = sec_rows("nbnd")
    if r:
        for metric, name in (("auc", "AUC"), ("final_coverage", "final coverage")):
            out += [f"N_b x N_d, magician, {name}:", "", "| N_b \\ N_d | " + " | ".join(map(str, ND)) + " |",
                    "|---|" + "---|" * len(ND)]
            for b in NB:
                cells_ = [select(r, cell=f"N_b={b} N_d={d}") for d in ND]
                out.append(f"| {b} | " + " | ".join(f"{_cell_means(c, metric):.3f} (n={len(c)})" if c else "-"
                                                    for c in cells_) + " |")
            out.append("")
    for sec, labels in (("nf", [f"N_f={f}" for f in NF]), ("density", [f"density={x:g}x" for x in DENSITY])):
        r = sec_rows(sec)
        if r:
            out += [f"{sec}, magician N_b = N_d = 10:", "", "| cell | n | AUC | final coverage |", "|---|---|---|---|"]
            for lab in labels:
                c = select(r, cell=lab)
                if c:
                    out.append(f"| {lab} | {len(c)} | {_cell_means(c, 'auc'):.3f} | {_cell_means(c, 'final_coverage'):.3f} |")
            out.append("")
    for sec, labels in (("rules", ["rules=default", "rules=authors"]), ("bound", [f"occupancy={o}" for o in BACKENDS])):
        r = sec_rows(sec)
        if r:
            out += [f"{sec}: magician and greedy, and the paired magician - greedy margin (pp):", "",
                    "| cell | pairs | magician AUC / final | greedy AUC / final | margin AUC | margin final |",
                    "|---|---|---|---|---|---|"]
            for lab in labels:
                m, g = select(r, cell=lab, policy="magician"), select(r, cell=lab, policy="greedy")
                if not (m or g):
                    continue
                pa, pf = paired(m, g, "auc"), paired(m, g, "final_coverage")
                mg = (pm_pp(pa), pm_pp(pf)) if pa["n"] else ("-", "-")
                out.append(f"| {lab} | {pa['n']} | {_cell_means(m, 'auc'):.3f} / "
                           f"{_cell_means(m, 'final_coverage'):.3f} | {_cell_means(g, 'auc'):.3f} / "
                           f"{_cell_means(g, 'final_coverage'):.3f} | {mg[0]} | {mg[1]} |")
            out.append("")
    return "\n".join(out)


def figures(rows: list[dict], prefix: Path) -> list[Path]:
    """The N_b x N_d heatmaps (AUC, final coverage) and the bound's coverage curves, as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from magijax.summary import plot_panels

    made = []
    r = expand(rows, "nbnd")
    if r:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        for ax, (metric, name) in zip(axes, (("auc", "AUC"), ("final_coverage", "final coverage"))):
            z = np.array([[_cell_means(select(r, cell=f"N_b={b} N_d={d}"), metric) for d in ND] for b in NB])
            im = ax.imshow(z, cmap="viridis", origin="lower")
            ax.set_xticks(range(len(ND)), ND)
            ax.set_yticks(range(len(NB)), NB)
            ax.set_xlabel("N_d (horizon)")
            ax.set_ylabel("N_b (beams)")
            ax.set_title(f"magician {name}")
            for i in range(len(NB)):
                for j in range(len(ND)):
                    if np.isfinite(z[i, j]):
                        ax.text(j, i, f"{z[i, j]:.3f}", ha="center", va="center", fontsize=7, color="w")
            fig.colorbar(im, ax=ax, shrink=0.8)
        fig.tight_layout()
        path = prefix.parent / f"{prefix.name}_nbnd.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        made.append(path)
    r = expand(rows, "bound")
    if r:
        path = prefix.parent / f"{prefix.name}_bound.png"
        plot_panels(path, {f"{p}: occupancy backends (mean ± std)": {o: select(r, policy=p, cell=f"occupancy={o}")
                                                                       for o in BACKENDS}
                           for p in ("magician", "greedy")})
        made.append(path)
    return made


def publish(rows: list[dict], meta: dict, results: Path, prefix: Path) -> None:
    """Tables (printed, beside the result file, and in docs/benchmarks.md) and figures of a result."""
    text = tables(rows, meta)
    results.with_suffix(".md").write_text(text + "\n")
    update_page(DOCS / "benchmarks.md", results.stem, text)
    print(text)
    print("figures:", ", ".join(map(str, figures(rows, prefix))))


def main(argv=None):
    use_host_devices()  # before JAX starts
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sections", default=None, help=f"comma-separated, of {', '.join(SECTIONS)} (default "
                    f"{','.join(DEFAULT_SECTIONS)}; --quick and --full: all)")
    ap.add_argument("--scenes", default=None, help="comma-separated dev scenes (default castle_60m,gothic_cathedral)")
    ap.add_argument("--starts", type=index_list, default=None, help="comma-separated start indices (default 0; --full 0,1,2)")
    ap.add_argument("--steps", type=positive_int, default=None, help="moves per episode (default 100; --quick 4)")
    ap.add_argument("--quick", action="store_true", help="tiny preset, castle_60m, 4 steps")
    ap.add_argument("--full", action="store_true", help="castle_60m, gothic_cathedral, bullring_arena, arras_belfry x "
                                                        "starts 0-2")
    ap.add_argument("--out", default=None, help="grid folder (default runs/ablate[_quick])")
    ap.add_argument("--results", default=None, help="result file (default docs/results/ablate.json)")
    ap.add_argument("--table-only", action="store_true", help="tables and figures from --results, run nothing")
    add_grid_arguments(ap)
    add_arguments(ap)
    ap.set_defaults(preset=None, rules=None)
    args = ap.parse_args(argv)
    if args.quick and args.full:
        ap.error("--quick and --full exclude each other")
    args.preset = args.preset or ("tiny" if args.quick else "cpu")
    tag = "ablate_quick" if args.quick else "ablate"
    results = Path(args.results or (ROOT / "runs" / f"{tag}.json" if args.quick else DOCS / "results" / f"{tag}.json"))
    prefix = (results.parent if args.quick else DOCS) / tag
    if args.table_only:
        publish(*load_results(results), results, prefix)
        return
    if args.sections is None:
        args.sections = ",".join(SECTIONS if args.quick or args.full else DEFAULT_SECTIONS)
    sections = [s for s in args.sections.split(",") if s]
    for s in sections:
        if s not in SECTIONS:
            ap.error(f"unknown section {s!r}; choose from {', '.join(SECTIONS)}")
    scenes = (args.scenes.split(",") if args.scenes else ["castle_60m"] if args.quick else
              list(FULL_SCENES) if args.full else list(FULL_SCENES[:2]))
    starts = args.starts if args.starts else list(FULL_STARTS) if args.full else [0]
    args.steps = args.steps if args.steps is not None else 4 if args.quick else 100
    args.out = args.out or str(ROOT / "runs" / tag)
    extra = {k: v for k, v in vars(args).items() if k in resolve().to_dict() and v is not None}
    if args.rules is not None:
        extra["rules"] = args.rules
    if extra:
        ap.error(f"ablate.py sets the settings itself; drop {', '.join('--' + k.replace('_', '-') for k in extra)}")
    enable_compilation_cache()
    # the report: every finished episode of any section, over this run's scenes and starts and the --full
    # grid's (runs of some sections on some scenes add up in one result file)
    everything = grid(SECTIONS, list(dict.fromkeys(scenes + list(FULL_SCENES))), sorted(set(starts) | set(FULL_STARTS)),
                      args.preset)
    todo = [spec for sec, _, spec in grid(sections, scenes, starts, args.preset)]
    unique = {j["fingerprint"]: spec for spec, j in zip(todo, resolve_jobs(todo, args.steps, args.preset))}
    run_grid_from(args, list(unique.values()), max_sizes=MAX_SIZES)
    # the report covers every section's finished episodes; an episode shared by sections is one row
    jobs = resolve_jobs([spec for _, _, spec in everything], args.steps, args.preset)
    by_fp: dict = {}
    for (sec, cell, _), job, rec in zip(everything, jobs, load_records(args.out, jobs)):
        if rec is None:
            continue
        by_fp.setdefault(job["fingerprint"], compact(rec, cells={}))["cells"][sec] = cell
    rows = list(by_fp.values())
    meta = {"command": ("python experiments/ablate.py " + shlex.join(sys.argv[1:] if argv is None else argv)).strip(),
            "preset": args.preset, "steps": args.steps, "scenes": sorted({r["scene"] for r in rows}),
            "starts": sorted({r["start"] for r in rows}),
            "sections": [s for s in SECTIONS if any(s in r["cells"] for r in rows)],
            "episodes": len(by_fp), "devices": sorted({r["devices"] for r in rows})}
    publish(rows, save_results(results, rows, meta), results, prefix)


if __name__ == "__main__":
    script_main(main)
