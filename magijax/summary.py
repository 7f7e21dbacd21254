"""Tables and figures of grids of episodes, recomputed from their result files (`experiments/benchmark.py`,
`experiments/ablate.py`).

    rows = [compact(r, cell="N_b=5") for r in records]    # one small JSON-able row per finished episode
    save_results("docs/results/x.json", rows, meta)        # the committed result file
    rows, meta = load_results("docs/results/x.json")
    print(policy_table(rows, policies, scenes))             # Markdown

Statistics: means with the sample standard deviation (``ddof = 1``; none shown for one value): per scene
over its starts, and for a policy's overall row over starts of the scene-averaged metric (the spread a
rerun with other starts would show, not the spread between scenes); paired differences over the episodes
two groups share (same scene, start and seed), mean ± std over the pairs.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

ROW_KEYS = ("scene", "policy", "seed", "start", "steps", "auc", "final_coverage", "coverage", "refusals",
            "comp_pct", "comp_cm", "wall_s", "batch", "devices", "preset", "rules", "fingerprint")


def compact(record: dict, **labels) -> dict:
    """The row of one grid record (a result file's content): `ROW_KEYS`, the settings that differ from a
    plain run are in ``labels`` (e.g. ``cell="N_b=5 N_d=10"``), the config fields an ablation varies and the
    learned model's weights (``checkpoint``: their sha256; None for the other backends)."""
    row = {k: record.get(k) for k in ROW_KEYS}
    cfg = record.get("config", {})
    row["config"] = {k: cfg.get(k) for k in ("n_beams", "horizon", "replan_every", "n_proxies", "occupancy_budget",
                                             "occupancy", "fog", "trust_carving", "fade_seen_through",
                                             "mark_sensor_depth", "keep_hidden", "surface_share", "agent",
                                             "wheel_forward", "look_first", "look_first_seen", "unknown_from_model",
                                             "surface_obstacles", "along_moves", "avoid_shadow",
                                             "vertical_seen")}
    row["checkpoint"] = (record.get("checkpoint") or {}).get("weights_sha256")  # the learned model's weights
    row.update(labels)
    return row


def machine() -> str:
    """A one-line description of this machine (processor, cores, load)."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}"


def save_results(path, rows: list[dict], meta: dict) -> dict:
    """Write the rows with ``meta`` (command, preset, machine, date, ...) as one JSON file, atomically;
    returns the meta as written (date and machine added where missing)."""
    from .grid import write_atomic

    meta = dict(meta, date=meta.get("date", time.strftime("%Y-%m-%d")), machine=meta.get("machine", machine()))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps({"meta": meta, "episodes": rows}, indent=1) + "\n")
    return meta


MERGE_KEYS = ("split", "preset", "rules", "steps", "starts")  # what merged result files must share


def merge_results(paths) -> tuple[list[dict], dict]:
    """The episodes of several result files of one experiment run in parts (e.g. the planners in one run and the
    baselines in another, or the outdoor and the indoor scenes) as one: (rows, meta). The files must agree on
    `MERGE_KEYS` and hold distinct (scene, policy, start) episodes; the meta keeps each part's command, machine,
    date, policies and scenes (``parts``), the policies and the scenes in the files' order (each once), the
    first example trajectory and the latest date."""
    rows, metas, seen = [], [], {}
    for path in paths:
        r, m = load_results(path)
        if metas:
            diff = [k for k in MERGE_KEYS if m.get(k) != metas[0].get(k)]
            if diff:
                raise ValueError(f"{path} differs from {paths[0]} in {', '.join(diff)}: not parts of one experiment")
        for row in r:
            key = (row["scene"], row["policy"], row["start"])
            if key in seen:
                raise ValueError(f"{path} repeats the episode {key} of {seen[key]}")
            seen[key] = path
        rows += r
        metas.append(m)
    if not metas:
        raise ValueError("merge_results needs at least one result file")
    base = rows[0].get("config") or {}
    for row in rows:  # one experiment: the same settings (the fields both rows record)
        diff = [k for k, v in (row.get("config") or {}).items() if k in base and v != base[k]]
        if diff:
            raise ValueError(f"{seen[(row['scene'], row['policy'], row['start'])]} ran {row['policy']} on "
                             f"{row['scene']} with other settings ({', '.join(diff)}) than {paths[0]}")
    policies = [p for m in metas for p in m.get("policies", [])]
    scenes = [s for m in metas for s in m.get("scenes", [])]
    meta = {k: metas[0].get(k) for k in MERGE_KEYS}
    meta.update(policies=list(dict.fromkeys(policies)), scenes=list(dict.fromkeys(scenes)),
                date=max(m.get("date", "") for m in metas),
                machine=" / ".join(dict.fromkeys(m.get("machine", "?") for m in metas)),
                example=next((m["example"] for m in metas if m.get("example")), None),
                parts=[{k: m.get(k) for k in ("command", "machine", "date", "policies", "scenes")} for m in metas])
    cells = {(s, k) for s in meta["scenes"] for k in meta["starts"] or []}
    for pol in meta["policies"]:  # one table: every policy on every scene and start of the merge
        have = {(r["scene"], r["start"]) for r in rows if r["policy"] == pol}
        if have != cells:
            raise ValueError(f"the parts give {pol} {len(have)} of the {len(cells)} (scene, start) episodes of the "
                             f"merged table ({len(meta['scenes'])} scenes x starts {meta['starts']}): not one table")
    return rows, meta


def load_results(path) -> tuple[list[dict], dict]:
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or "episodes" not in data:
        raise ValueError(f"{path} is not a result file of experiments/benchmark.py or ablate.py (no 'episodes')")
    return data["episodes"], data.get("meta", {})


def mean_std(xs) -> tuple[float, float]:
    x = np.asarray(list(xs), np.float64)
    if len(x) == 0:
        return float("nan"), float("nan")
    return float(x.mean()), float(x.std(ddof=1)) if len(x) > 1 else 0.0


def select(rows, **where) -> list[dict]:
    """The rows whose fields equal ``where`` (a value may be a tuple of allowed values)."""
    def ok(r):
        return all(r.get(k) in v if isinstance(v, tuple) else r.get(k) == v for k, v in where.items())
    return [r for r in rows if ok(r)]


def _pm(xs, scale: float = 1.0, digits: int = 3) -> str:
    """``mean ± std`` (the mean alone for one value, "-" for none)."""
    xs = list(xs)
    m, s = mean_std(xs)
    if np.isnan(m):
        return "-"
    return f"{scale * m:.{digits}f}" + (f" ± {scale * s:.{digits}f}" if len(xs) > 1 else "")


def _key(r) -> tuple:
    return r["scene"], r["start"], r["seed"]


def paired(a_rows, b_rows, metric: str) -> dict:
    """Mean and standard deviation of ``a - b`` over the episodes both have (same scene, start, seed), the
    count, and how many ``a`` wins. Each side must hold an episode at most once."""
    for side in (a_rows, b_rows):
        keys = [_key(r) for r in side]
        if len(set(keys)) != len(keys):
            raise ValueError("paired differences need one episode per (scene, start, seed) on each side")
    b_of = {_key(r): r for r in b_rows}
    d = [r[metric] - b_of[_key(r)][metric] for r in a_rows if _key(r) in b_of]
    m, s = mean_std(d)
    return {"mean": m, "std": s, "n": len(d), "wins": int(sum(x > 0 for x in d))}


def probe_rows(summary: dict) -> list[dict]:
    """The episodes of an `experiments/imagination.py` summary as rows: its policy, seed = start (as the
    probe runs them), ``final`` as ``final_coverage``."""
    return [dict(scene=e["scene"], start=e["start"], seed=e.get("seed", e["start"]), auc=e["auc"],
                 final_coverage=e["final"], policy=summary["policy"]) for e in summary["episodes"]]


def episode_rows(path) -> list[dict]:
    """The episode rows of a result file: a grid's (`save_results`: `experiments/benchmark.py`, `ablate.py`)
    or the summary of `experiments/imagination.py` (`probe_rows`)."""
    data = json.loads(Path(path).read_text())
    episodes = data.get("episodes") if isinstance(data, dict) else None
    if episodes and "stall_steps" in episodes[0]:
        return probe_rows(data)
    return load_results(path)[0]


def compare_with(ours, spec: str) -> dict:
    """Paired differences (pp) of the episodes ``ours`` against the same (scene, start, seed) episodes of
    ``spec = "FILE:POLICY"`` (the policy's rows of that result file, `episode_rows`): pairs, AUC and final
    coverage ± std, how many of ours have the higher AUC, the means of their matched episodes, and how many
    pairs have the same coverage after every step (``same_curve``; None when a side has no curves, as an
    imagination.py summary): the number that says whether a change left the episodes as they were."""
    path, _, policy = spec.rpartition(":")
    theirs = select(episode_rows(path), policy=policy)
    auc, fin = paired(ours, theirs, "auc"), paired(ours, theirs, "final_coverage")
    if not auc["n"]:
        raise ValueError(f"{spec}: no {policy} episode of these scenes and starts")
    keys = {_key(r) for r in ours}
    matched = [r for r in theirs if _key(r) in keys]
    curves = {_key(r): r.get("coverage") for r in matched}
    pairs = [(r.get("coverage"), curves[_key(r)]) for r in ours if _key(r) in curves]
    same = (None if any(a is None or b is None for a, b in pairs) else
            int(sum(list(a) == list(b) for a, b in pairs)))
    return dict(against=spec, pairs=auc["n"], auc_pp=100 * auc["mean"], auc_sd=100 * auc["std"],
                final_pp=100 * fin["mean"], final_sd=100 * fin["std"], higher_auc=auc["wins"],
                theirs_auc=float(np.mean([r["auc"] for r in matched])),
                theirs_final=float(np.mean([r["final_coverage"] for r in matched])), same_curve=same)


def compare_table(comparisons, who: str = "this run") -> str:
    """Markdown of `compare_with` results, one row each."""
    lines = [f"| against | pairs | their AUC / final | AUC (pp) | final coverage (pp) | {who} higher AUC | "
             "same coverage at every step |", "|---|---|---|---|---|---|---|"]
    for c in comparisons:
        same = "-" if c.get("same_curve") is None else f"{c['same_curve']} of {c['pairs']}"
        lines.append(f"| {c['against']} | {c['pairs']} | {c['theirs_auc']:.3f} / {c['theirs_final']:.3f} | "
                     f"{c['auc_pp']:+.1f} ± {c['auc_sd']:.1f} | {c['final_pp']:+.1f} ± {c['final_sd']:.1f} | "
                     f"{c['higher_auc']} of {c['pairs']} | {same} |")
    return "\n".join(lines)


def pm_pp(p: dict) -> str:
    """A `paired` result in percentage points: ``+mean ± std`` (the mean alone for one pair)."""
    return f"{100 * p['mean']:+.1f}" + (f" ± {100 * p['std']:.1f}" if p["n"] > 1 else "")


def over_starts(rows, metric: str) -> list[float]:
    """Per start: the mean of ``metric`` over the scenes (the spread over starts, not over scenes)."""
    starts = sorted({r["start"] for r in rows})
    return [float(np.mean([r[metric] for r in rows if r["start"] == k])) for k in starts]


def policy_table(rows, policies, scenes) -> str:
    """Per policy: the mean over every episode and the standard deviation over starts of the scene-averaged
    metric (AUC, final coverage; refusals: over episodes), then per scene mean ± std over starts."""
    lines = ["| policy | episodes | AUC | final coverage | refused moves / episode |", "|---|---|---|---|---|"]
    for p in policies:
        r = select(rows, policy=p)
        if r:
            cells = []
            for metric in ("auc", "final_coverage"):
                per_start = over_starts(r, metric)
                sd = mean_std(per_start)[1]
                cells.append(f"{np.mean([x[metric] for x in r]):.3f}" + (f" ± {sd:.3f}" if len(per_start) > 1 else ""))
            lines.append(f"| {p} | {len(r)} | {cells[0]} | {cells[1]} | {_pm((x['refusals'] for x in r), digits=1)} |")
    lines += ["", "| scene | " + " | ".join(f"{p} AUC / final" for p in policies) + " |",
              "|---|" + "---|" * len(policies)]
    for s in scenes:
        cells = []
        for p in policies:
            r = select(rows, policy=p, scene=s)
            cells.append(f"{_pm(x['auc'] for x in r)} / {_pm(x['final_coverage'] for x in r)} (n={len(r)})" if r else "-")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paired_table(rows, base: str, others, scenes=None) -> str:
    """``base - other`` paired differences in percentage points, over all scenes and per scene."""
    lines = [f"| {base} - | scenes | pairs | AUC (pp) | final coverage (pp) | {base} higher AUC |", "|---|---|---|---|---|---|"]
    for o in others:
        for s in [None] + list(scenes or []):
            where = {} if s is None else {"scene": s}
            a, b = select(rows, policy=base, **where), select(rows, policy=o, **where)
            pa, pf = paired(a, b, "auc"), paired(a, b, "final_coverage")
            if pa["n"]:
                lines.append(f"| {o} | {s or 'all'} | {pa['n']} | {pm_pp(pa)} | {pm_pp(pf)} | {pa['wins']} of {pa['n']} |")
    return "\n".join(lines)


def completeness_table(rows, policies, scenes) -> str:
    """Comp.(%) and Comp.(cm) (indoor scenes: the rows that have them), mean ± std per scene and policy."""
    lines = ["| scene | " + " | ".join(f"{p} Comp.(%) / Comp.(cm)" for p in policies) + " |",
             "|---|" + "---|" * len(policies)]
    for s in scenes:
        cells = []
        for p in policies:
            r = [x for x in select(rows, policy=p, scene=s) if x.get("comp_pct") is not None]
            cells.append(f"{_pm((x['comp_pct'] for x in r), digits=1)} / {_pm((x['comp_cm'] for x in r), digits=0)}"
                         if r else "-")
        if any(c != "-" for c in cells):
            lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def curve_band(rows) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of the coverage curves of ``rows`` (equal lengths), per step."""
    c = np.asarray([r["coverage"] for r in rows], np.float64)
    return c.mean(0), (c.std(0, ddof=1) if len(c) > 1 else np.zeros(c.shape[1]))


def plot_curves(path, groups: dict, title: str) -> None:
    """Coverage versus step, one line (mean) and band (± std) per group ``{label: rows}``, as a PNG."""
    plot_panels(path, {title: groups})


def plot_panels(path, panels: dict) -> None:
    """`plot_curves` with one panel per ``{title: {label: rows}}``, side by side, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    for ax, (title, groups) in zip(axes[0], panels.items()):
        for label, r in groups.items():
            if not r:
                continue
            m, s = curve_band(r)
            t = np.arange(len(m))
            ax.plot(t, m, label=f"{label} (n={len(r)})")
            ax.fill_between(t, m - s, m + s, alpha=0.15)
        ax.set_xlabel("step")
        ax.set_ylabel("surface coverage")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def update_page(page, name: str, text: str) -> bool:
    """Replace the block between ``<!-- BEGIN name -->`` and ``<!-- END name -->`` of the Markdown file
    ``page`` with ``text`` (the page quotes a result's tables as generated); False when the page has no such
    block."""
    page = Path(page)
    if not page.is_file():
        return False
    s = page.read_text()
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    if begin not in s or end not in s:
        return False
    head, rest = s.split(begin, 1)
    _, tail = rest.split(end, 1)
    page.write_text(f"{head}{begin}\n{text.strip()}\n{end}{tail}")
    return True
