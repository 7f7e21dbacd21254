"""How well the imagined map predicts what a view really adds, step by step of real episodes.

    python experiments/imagination.py                          # magician, the dev split, starts 0-2, 100 steps
    python experiments/imagination.py --scenes castle_60m --starts 0 --steps 60 --out runs/imagination_quick
    python experiments/imagination.py --keep-hidden false --surface-share 0   # any ExploreConfig flag
    python experiments/imagination.py --summary-only --out runs/imagination   # table + figure of a finished run

For every step of every episode, after the planning step's device call (`explore_batch`'s ``probe``), with
the imagined map the search used (refreshed opacities, the novelty before the move):

- **candidates**: each of the space's moves from the current pose: its imagined gain (`coverage_gain` of
  `render` from the successor pose, the search's first-move gain) and the coverage it would really add (the
  benchmark sensor's capture from that pose against the episode's own coverage samples), over the moves the
  box allows and the true mesh does not block; the Spearman rank correlation of the two per step;
- **the executed move**: its imagined gain as planned against the coverage it added (over the episode's
  moves: one Spearman correlation per episode);
- **the plan**: the value of the best plan (the sum of its planned gains);
- **the imagined value left**: ``sum_i opacity_i novelty_i`` and the number of Gaussians with opacity > 0
  and novelty > 0.5, beside the reachable coverage left (`experiments/ceiling.py`'s ceiling minus coverage);
- every ``--diagnose-every`` steps, **the uncovered surface**: each coverage sample not yet covered is given
  the state of its nearest proxy (never seen / inside a frustum without ray evidence / carved free / seen as
  surface; its opacity > 0; its novelty > 0.5).

**The stall**: a step at which the best plan is worth < 1 % of the episode's first plan while coverage is
below 0.9. The probe only reads the episodes: they are the benchmark's episodes (the same seeds, starts and
settings; bit-identical trajectories).

Writes one JSON per episode under ``--out`` (an interrupted run resumes: finished episodes are kept), then
``summary.json``, ``summary.md`` and the figure ``--figure`` (default docs/imagination.png); with ``--results``
also that file and the table in docs/imagine.md between ``<!-- BEGIN/END <results name> -->``. ``--compare
RESULTS.json:POLICY`` adds the paired differences against the same episodes of a benchmark result file.
"""

from __future__ import annotations

import argparse
import json
import shlex
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import spearmanr

from magijax.camera import nearest_pixel
from magijax.config import add_arguments, overrides_from
from magijax.explore import explore_batch
from magijax.gain import coverage_gain, hidden_from
from magijax.grid import write_atomic
from magijax.imagine import with_surface
from magijax.occupancy.mapping import carving_probability, evidence_class
from magijax.scene import SPLITS, load_scene
from magijax.sensor import backproject_each, capture_depth, segment_hits_mesh
from magijax.splat import DEFAULT_MODE, render
from magijax.summary import compare_table, compare_with, machine, probe_rows, update_page
from magijax.truth import mesh_occupancy
from magijax.version import code_version

ROOT = Path(__file__).resolve().parents[1]
STALL_SHARE = 0.01     # a plan worth less than this share of the first plan ...
STALL_COVERAGE = 0.9   # ... while coverage is below this is a stall step
STATES = ("never_seen", "no_evidence", "carved_free", "surface")  # `mapping.EVIDENCE_CLASSES` (keys of the results)


def _row(tree, i):
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[i], tree)


def _candidates_fn(cam, mode):
    """jitted (space, pose, g, d_th) -> (imagined gain [A], ok [A], successor c2w [A, 4, 4], start [3],
    successor positions [A, 3])."""

    mode = DEFAULT_MODE if mode is None else mode

    def one(space, pose, g, d_th, a):
        nxt, ok = space.step(pose, a)
        c2w = space.c2w(nxt)
        return coverage_gain(render(g, cam, c2w, mode), d_th), ok, c2w, space.position(nxt)

    def run(space, pose, g, d_th):
        acts = jnp.arange(space.n_actions, dtype=jnp.int32)
        gains, ok, c2w, ends = jax.vmap(lambda a: one(space, pose, g, d_th, a))(acts)
        return gains, ok, c2w, space.position(pose), ends

    return jax.jit(run)


def _spearman(x, y) -> float:
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(spearmanr(x, y).statistic)


class Probe:
    """The per-step measurements of one batch (`explore_batch`'s ``probe``)."""

    def __init__(self, n: int, diagnose_every: int):
        self.rows = [[] for _ in range(n)]
        self.diagnoses = [[] for _ in range(n)]
        self.diagnose_every = diagnose_every
        self.fns: dict = {}
        self.trees: dict = {}
        self.truth: dict = {}  # per episode: the true occupancy of its proxies
        self.prev = [None] * n

    def __call__(self, t, setups, agents, tasks):
        agents = jax.device_get(agents)
        for i, s in enumerate(setups):
            a, task = _row(agents, i), _row(tasks, i)
            if s.statics.kind != "plan":
                raise ValueError("the imagination probe measures the beam-search policies only")
            key = (s.statics.cam, s.statics.mode)
            if key not in self.fns:
                self.fns[key] = _candidates_fn(*key)
            g = a.gaussians
            drawn = with_surface(s.statics.rules, g, a.belief.map)  # what the search renders
            gains, ok, c2w, p0, ends = (np.asarray(x) for x in self.fns[key](task.space, a.pose, drawn, task.d_th))
            tracker = s.tracker  # coverage after view t (the probe runs after the capture)
            todo = np.flatnonzero(~tracker.covered)
            added = np.zeros(len(gains))
            blocked = np.ones(len(gains), bool)
            live = np.flatnonzero(ok)
            if len(live):
                blocked[live] = segment_hits_mesh(s.scene, np.repeat(p0[None], len(live), 0), ends[live], s.margin)
                pts = backproject_each(s.cam_sensor, c2w[live], capture_depth(s.scene, s.cam_sensor, c2w[live]))
                for k, pp in zip(live, pts):
                    pp = pp[np.all(np.isfinite(pp), axis=1)]
                    if len(pp) and len(todo):
                        d, _ = cKDTree(pp).query(tracker.samples[todo], k=1, distance_upper_bound=tracker.epsilon)
                        added[k] = np.count_nonzero(d <= tracker.epsilon) / len(tracker.samples)
            feasible = ok & ~blocked
            op, nov = np.asarray(g.opacity), np.asarray(g.novelty)
            lost = self._consumed(s, a, task, nov, self.prev[i])
            self.prev[i] = nov
            plan = float(np.sum(a.queue_gain)) if int(a.queue_pos) == 1 else float("nan")  # the whole plan
            self.rows[i].append(dict(
                t=int(t), coverage=tracker.coverage, plan_value=plan,
                imag_gain=gains.tolist(), real_added=added.tolist(), feasible=feasible.tolist(),
                rho_candidates=_spearman(gains[feasible], added[feasible]),
                imag_mass=float(np.sum(op * nov)), novel_opaque=int(np.count_nonzero((op > 0) & (nov > 0.5))),
                **lost))
            if t % self.diagnose_every == 0 and len(todo):
                self.diagnoses[i].append(dict(t=int(t), **self._uncovered(s, a, todo), accuracy=self._accuracy(s, a)))

    def _consumed(self, s, a, task, nov, prev) -> dict:
        """The novelty view t took (``prev - nov``: `imagine.observe`'s marks and fade), split by what the
        sensor could have seen: "hidden" = behind the true surface at the Gaussian's nearest pixel (deeper
        than the sensor's depth + tolerance, or than the sensor range where the pixel has no hit), "outside"
        = outside the view."""
        if prev is None:
            return dict(lost=0.0, lost_hidden=0.0, lost_outside=0.0)
        cam = s.statics.cam
        c2w = np.asarray(task.space.c2w(a.pose))
        depth = capture_depth(s.scene, cam, c2w)
        hidden = np.asarray(hidden_from(a.gaussians, cam, c2w, depth, task.tolerance, task.max_range))
        inside = np.asarray(nearest_pixel(cam, c2w, a.gaussians.means)[3])
        drop = np.maximum(prev - nov, 0.0)
        return dict(lost=float(drop.sum()), lost_hidden=float(drop[hidden].sum()),
                    lost_outside=float(drop[~inside].sum()))

    def _accuracy(self, s, a) -> dict:
        """Occupancy of every proxy against the truth (`truth.mesh_occupancy`, the oracle's answers), per
        proxy class (`STATES`): sums from which `pooled_accuracy` forms BCE, precision and recall. "learned":
        the agent's own model (its online-trained weights) queried for every proxy, never-seen ones too;
        "carving": `carving_probability` (0 / 1 / 0.5)."""
        means = np.asarray(a.gaussians.means)
        if id(s) not in self.truth:
            self.truth[id(s)] = np.asarray(mesh_occupancy(s.scene)(means.astype(np.float64)), bool)
        truth = self.truth[id(s)]
        m = a.belief.map
        state = np.asarray(evidence_class(m.seen_at, m.n_free, m.n_surface))
        answers = {"carving": np.asarray(carving_probability(m.n_free, m.n_surface))}
        backend = s.statics.rules.backend
        if backend is not None and backend.name == "learned":
            if backend not in self.fns:
                self.fns[backend] = jax.jit(backend.query)
            answers["learned"] = np.asarray(self.fns[backend](a.belief.params, m, means))
        out = {}
        for k, name in enumerate(STATES):
            sel = state == k
            y = truth[sel]
            row = {"n": int(sel.sum()), "occupied": int(y.sum())}
            for src, p in answers.items():
                q = np.clip(p[sel].astype(np.float64), 1e-4, 1 - 1e-4)
                row[src] = {"bce_sum": float(-(y * np.log(q) + (~y) * np.log1p(-q)).sum()),
                            "tp": int((y & (q > 0.5)).sum()), "fp": int((~y & (q > 0.5)).sum()),
                            "fn": int((y & (q <= 0.5)).sum())}
            out[name] = row
        return out

    def _uncovered(self, s, a, todo) -> dict:
        """Shares of the uncovered coverage samples by the state of their nearest proxy."""
        means = np.asarray(a.gaussians.means)
        if id(s) not in self.trees:
            self.trees[id(s)] = cKDTree(means)
        _, j = self.trees[id(s)].query(s.tracker.samples[todo], k=1)
        m = a.belief.map
        state = np.asarray(evidence_class(m.seen_at, m.n_free, m.n_surface))[j]
        op, nov = np.asarray(a.gaussians.opacity)[j], np.asarray(a.gaussians.novelty)[j]
        out = {"uncovered": int(len(todo))}
        for k, name in enumerate(STATES):
            sel = state == k
            out[name] = float(sel.mean())
            out[name + "_opaque"] = float((sel & (op > 0)).mean())
            out[name + "_novel"] = float((sel & (nov > 0.5)).mean())
            out[name + "_opaque_novel"] = float((sel & (op > 0) & (nov > 0.5)).mean())
        return out


def episode_summary(rec: dict, ceiling: float | None) -> dict:
    rows = rec["rows"][:-1]  # the last call (t = steps) decides nothing
    cov = np.array(rec["coverage"])
    plans = np.array([r["plan_value"] for r in rows])
    first = plans[np.isfinite(plans)][0]
    stall = np.isfinite(plans) & (plans < STALL_SHARE * first) & (cov[:-1] < STALL_COVERAGE)
    dc = np.diff(cov)
    rho_c = np.array([r["rho_candidates"] for r in rows])
    last = rec["diagnoses"][-1] if rec["diagnoses"] else {}
    lost = sum(r.get("lost", 0.0) for r in rec["rows"])
    hidden = sum(r.get("lost_hidden", 0.0) for r in rec["rows"]) / max(lost, 1e-9)
    return dict(scene=rec["scene"], start=rec["start"], final=float(cov[-1]), auc=rec["auc"],
                stall_steps=int(stall.sum()), first_stall=int(np.argmax(stall)) if stall.any() else None,
                rho_moves=_spearman(rec["gains"], dc), rho_candidates_median=float(np.nanmedian(rho_c)),
                rho_candidates_valid=int(np.isfinite(rho_c).sum()),
                ceiling=ceiling, refusals=rec["refusals"], consumed_hidden=hidden, uncovered_last=last)


def pooled_accuracy(records: list[dict]) -> dict | None:
    """The occupancy accuracy by proxy class (`Probe._accuracy`), pooled over every diagnosed step of every
    episode: per class its share of the proxies, the share truly occupied, and per answer source BCE (nats,
    probabilities clipped to [1e-4, 1 - 1e-4]), precision and recall of occupied (p > 0.5). "constant" is the
    best constant answer of the class (its own occupied share: optimistic, it reads the truth), the bound of
    any fog. None when no record carries the accuracy."""
    diags = [d["accuracy"] for r in records for d in r["diagnoses"] if "accuracy" in d]
    if not diags:
        return None
    total = sum(d[c]["n"] for d in diags for c in STATES)
    out = {}
    for c in STATES:
        n = sum(d[c]["n"] for d in diags)
        occ = sum(d[c]["occupied"] for d in diags)
        row = {"share": n / max(total, 1), "occupied": occ / max(n, 1), "n": n}
        r = occ / max(n, 1)
        q = min(max(r, 1e-4), 1 - 1e-4)
        row["constant"] = {"bce": float(-(r * np.log(q) + (1 - r) * np.log1p(-q)))}
        for src in ("learned", "carving"):
            parts = [d[c][src] for d in diags if src in d[c]]
            if not parts:
                continue
            tp, fp, fn = (sum(x[k] for x in parts) for k in ("tp", "fp", "fn"))
            nn = sum(d[c]["n"] for d in diags if src in d[c])
            row[src] = {"bce": sum(x["bce_sum"] for x in parts) / max(nn, 1),
                        "precision": tp / (tp + fp) if tp + fp else float("nan"),
                        "recall": tp / (tp + fn) if tp + fn else float("nan")}
        out[c] = row
    return out


def accuracy_table(acc: dict) -> str:
    names = {"never_seen": "never seen (no frustum)", "no_evidence": "occluded (in a frustum, no ray evidence)",
             "carved_free": "carved free", "surface": "seen as surface"}
    lines = ["| proxies | share | truly occupied | BCE learned | BCE carving | BCE best constant | "
             "learned precision / recall | carving precision / recall |", "|---|---|---|---|---|---|---|---|"]
    f = lambda v: "-" if v is None or not np.isfinite(v) else f"{v:.3f}"
    for c in STATES:
        r = acc[c]
        le, ca = r.get("learned", {}), r.get("carving", {})
        lines.append(f"| {names[c]} | {r['share']:.3f} | {r['occupied']:.3f} | {f(le.get('bce'))} | "
                     f"{f(ca.get('bce'))} | {f(r['constant']['bce'])} | {f(le.get('precision'))} / "
                     f"{f(le.get('recall'))} | {f(ca.get('precision'))} / {f(ca.get('recall'))} |")
    return "\n".join(lines)


def _flag_value(v) -> str:
    """A setting's value as its command-line flag takes it."""
    return "none" if v is None else str(v).lower() if isinstance(v, bool) else str(v)


def table(summary: dict) -> str:
    lines = [f"Command: `{summary['command']}`; code {summary['code']}; machine: {summary['machine']}; "
             f"date {summary['date']}.", "",
             "| scene | start | final | ceiling | stall steps | first stall | rho moves | rho candidates (median) |"
             " novelty consumed hidden |"
             " uncovered near: never seen / no evidence / carved free / surface | ... of which opacity > 0 |"
             " ... novelty > 0.5 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in summary["episodes"]:
        u = e["uncovered_last"]
        shares = " / ".join(f"{u.get(k, float('nan')):.2f}" for k in STATES)
        opq = " / ".join(f"{u.get(k + '_opaque', float('nan')):.2f}" for k in STATES)
        nov = " / ".join(f"{u.get(k + '_novel', float('nan')):.2f}" for k in STATES)
        ceil = "-" if e["ceiling"] is None else f"{e['ceiling']:.3f}"
        lines.append(f"| {e['scene']} | {e['start']} | {e['final']:.3f} | {ceil} | {e['stall_steps']} | "
                     f"{'-' if e['first_stall'] is None else e['first_stall']} | {e['rho_moves']:.2f} | "
                     f"{e['rho_candidates_median']:.2f} | {e['consumed_hidden']:.2f} | {shares} | {opq} | {nov} |")
    eps = summary["episodes"]
    eps_auc = np.mean([e["auc"] for e in summary["episodes"]]) if summary["episodes"] else float("nan")
    eps_fin = np.mean([e["final"] for e in summary["episodes"]]) if summary["episodes"] else float("nan")
    if summary.get("compare"):
        lines += ["", f"These episodes: AUC {eps_auc:.3f}, final coverage {eps_fin:.3f}. Paired against the same "
                  "scenes and starts (this run - that one):", "", compare_table(summary["compare"])]
    lines += ["", f"Episodes with a stall: {sum(e['stall_steps'] > 0 for e in eps)} of {len(eps)}; stall steps "
              f"per episode {np.mean([e['stall_steps'] for e in eps]):.1f}; rho over moves "
              f"{np.nanmean([e['rho_moves'] for e in eps]):.2f}, over candidates (median of steps, mean of "
              f"episodes) {np.nanmean([e['rho_candidates_median'] for e in eps]):.2f}. The last columns are "
              f"at the last diagnosed step."]
    if summary.get("accuracy"):
        lines += ["", "Occupancy of every proxy against the truth, by proxy class, pooled over the diagnosed steps "
                  "of these episodes:", "", accuracy_table(summary["accuracy"])]
        for kind, acc in (summary.get("accuracy_by_kind") or {}).items():
            if acc and len(summary["accuracy_by_kind"]) > 1:
                lines += ["", f"The same, {kind} scenes only:", "", accuracy_table(acc)]
    return "\n".join(lines)


def comparisons(summary: dict, specs: list[str]) -> list[dict]:
    """Paired differences (pp, `summary.compare_with`) of the probed episodes against the same (scene, start,
    seed) episodes of benchmark result files (`experiments/benchmark.py`'s ``--results``) or of this script's
    ``--results``: each spec is ``FILE:POLICY``. The probe runs seed = start, as the benchmark does."""
    ours = probe_rows(summary)
    return [compare_with(ours, spec) for spec in specs]


def figure(records: list[dict], ceilings: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    scenes = list(dict.fromkeys(rec["scene"] for rec in records))
    starts = sorted({rec["start"] for rec in records})
    styles = ("-", "--", ":", "-.")
    for rec in records:  # one colour per scene, one line style per start: every curve its own
        rows = rec["rows"][:-1]
        plans = np.array([r["plan_value"] for r in rows])
        first = plans[np.isfinite(plans)][0]
        lab = f"{rec['scene']} {rec['start']}"
        ln, = ax[0].semilogy(np.maximum(plans / first, 1e-6), lw=0.8, label=lab,
                             color=plt.cm.tab10(scenes.index(rec["scene"]) % 10),
                             ls=styles[starts.index(rec["start"]) % len(styles)])
        mass = np.array([r["imag_mass"] for r in rows])
        ceil = ceilings.get(rec["scene"])
        if ceil is not None:
            left = (ceil - np.array(rec["coverage"][:-1])) / max(ceil - rec["coverage"][0], 1e-9)
            ax[1].plot(left, mass / mass[0], lw=0.8, color=ln.get_color(), ls=ln.get_linestyle())
        g = np.array(rec["gains"])
        ax[2].scatter(np.maximum(g, 1e-3), np.diff(rec["coverage"]) * 100, s=3, color=ln.get_color())
    ax[0].axhline(STALL_SHARE, color="k", ls="--", lw=0.8)
    ax[0].set(xlabel="step", ylabel="best plan / first plan", title="value of the best plan (stall below the line)")
    ax[0].legend(fontsize=6, ncol=2)
    ax[1].set(xlabel="reachable coverage left (share of the start's)", ylabel="sum opacity x novelty (share of step 0)",
              title="imagined value left vs reachable coverage left")
    ax[1].plot([0, 1], [0, 1], color="k", lw=0.6, ls=":")
    ax[2].set(xscale="log", xlabel="imagined gain of the executed move (px)", ylabel="coverage added (pp)",
              title="executed moves")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="dev", choices=tuple(SPLITS))
    ap.add_argument("--scenes", default=None, help="comma-separated (default: the split's scenes)")
    ap.add_argument("--starts", default="0,1,2")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--policy", default="magician", choices=("magician", "greedy"))
    ap.add_argument("--batch", type=int, default=6, help="episodes per lockstep batch")
    ap.add_argument("--diagnose-every", type=int, default=10)
    ap.add_argument("--scenes-dir", default=str(ROOT.parent / "shared" / "scenes"))
    ap.add_argument("--ceiling", default=str(ROOT / "docs" / "results" / "ceiling.json"))
    ap.add_argument("--out", default="runs/imagination")
    ap.add_argument("--figure", default=str(ROOT / "docs" / "imagination.png"))
    ap.add_argument("--summary-only", action="store_true")
    ap.add_argument("--compare", action="append", default=[], metavar="RESULTS.json:POLICY",
                    help="paired differences against the same episodes of a benchmark result file (repeatable)")
    ap.add_argument("--results", default=None, help="also write the summary here (e.g. docs/results/...)")
    add_arguments(ap)  # --preset, --rules and one flag per ExploreConfig field, as benchmark.py
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fields = overrides_from(args)
    names = args.scenes.split(",") if args.scenes else list(SPLITS[args.split])
    starts = [int(x) for x in args.starts.split(",")]
    todo = [(n, k) for n in names for k in starts]
    path_of = {(n, k): out / f"{n}_{args.policy}_start{k}.json" for n, k in todo}
    meta = dict(policy=args.policy, preset=args.preset, steps=args.steps, fields=fields, code=code_version())
    if args.rules != "default":
        meta["rules"] = args.rules
    if not args.summary_only:
        left = []
        for nk in todo:
            p = path_of[nk]
            if p.is_file() and json.loads(p.read_text()).get("meta") == meta:
                continue
            left.append(nk)
        scenes = {n: load_scene(n, args.scenes_dir) for n in {n for n, _ in left}}
        for i in range(0, len(left), args.batch):
            chunk = left[i:i + args.batch]
            specs = [dict(scene=scenes[n], policy=args.policy, seed=k, start=k, **fields) for n, k in chunk]
            probe = Probe(len(chunk), args.diagnose_every)
            t0 = time.perf_counter()
            eps = explore_batch(specs, args.steps, args.preset, rules=args.rules, progress=True, probe=probe)
            print(f"{len(chunk)} episodes in {time.perf_counter() - t0:.0f} s", flush=True)
            for (n, k), ep, rows, diag in zip(chunk, eps, probe.rows, probe.diagnoses):
                rec = dict(meta=meta, machine=machine(), date=time.strftime("%Y-%m-%d"), scene=n, start=k,
                           auc=ep.auc, coverage=ep.coverage.tolist(),
                           gains=ep.gains.tolist(), actions=ep.actions.tolist(), refusals=ep.refusals, rows=rows, diagnoses=diag)
                write_atomic(path_of[(n, k)], json.dumps(rec) + "\n")
    records = [json.loads(path_of[nk].read_text()) for nk in todo if path_of[nk].is_file()]
    if args.summary_only and records:
        meta = records[0]["meta"]  # what the episodes ran with
    cpath = Path(args.ceiling)
    ceilings = ({k: v["ceiling"] for k, v in json.loads(cpath.read_text())["scenes"].items()}
                if cpath.is_file() else {})
    # the command that runs these episodes (also in --summary-only mode, which only reads them)
    run = ["--scenes", ",".join(names), "--starts", args.starts] + ([] if meta["steps"] == 100 else ["--steps", str(meta["steps"])])
    run += [] if meta["policy"] == "magician" else ["--policy", meta["policy"]]
    run += [] if meta["preset"] == "cpu" else ["--preset", meta["preset"]]
    run += ["--rules", meta["rules"]] if "rules" in meta else []
    run += [x for k, v in meta["fields"].items() for x in (f"--{k.replace('_', '-')}", _flag_value(v))]
    # where and when the episodes ran (a resumed or --summary-only run reads them from the records; records
    # written before they carried it fall back to this process's machine and date)
    ran = lambda key, now: "; ".join(sorted({r.get(key) or now for r in records})) or now  # noqa: E731
    summary = dict(command="python experiments/imagination.py " + shlex.join(run), machine=ran("machine", machine()),
                   date=ran("date", time.strftime("%Y-%m-%d")), **meta,
                   episodes=[episode_summary(r, ceilings.get(r["scene"])) for r in records])
    summary["compare"] = comparisons(summary, args.compare)
    summary["accuracy"] = pooled_accuracy(records)
    if summary["accuracy"]:
        kinds = {n: load_scene(n, args.scenes_dir).kind for n in {r["scene"] for r in records}}
        summary["accuracy_by_kind"] = {k: pooled_accuracy([r for r in records if kinds[r["scene"]] == k])
                                       for k in sorted(set(kinds.values()))}
    write_atomic(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    if args.results:
        write_atomic(Path(args.results), json.dumps(summary, indent=1) + "\n")
    text = table(summary)
    (out / "summary.md").write_text(text + "\n")
    if args.results:  # docs/imagine.md quotes the table between <!-- BEGIN/END <results name> -->
        update_page(ROOT / "docs" / "imagine.md", Path(args.results).stem, text)
    if records and args.figure:
        figure(records, ceilings, Path(args.figure))
    print(text)


if __name__ == "__main__":
    main()
