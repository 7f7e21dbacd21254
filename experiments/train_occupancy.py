"""Train the shipped occupancy checkpoint (`small` preset) and report it against the `carving` baseline.

    python experiments/train_occupancy.py                  # the shipped run (<= 60 min on 2 CPU cores)
    python experiments/train_occupancy.py --smoke          # a 2-minute check of the whole pipeline
    python experiments/train_occupancy.py --evaluate checkpoints/occupancy_small   # a checkpoint on the validation
                                                           # set, by query class, against carving
    python experiments/train_occupancy.py --views walk --procedural 200 --budget-min 30 --local-k 16 --out OUT
                                                           # the model trained on the agent's own walks
                                                           # (OUT = checkpoints/walk/occupancy_small)
    python experiments/train_occupancy.py --local-k 16     # the preset with 16 neighbours per scale, the
                                                           # model shipped before 2026-12-18 (checkpoints/k16;
                                                           # results under runs/k16)

Data: `magijax.occupancy.data` examples from the 9 training bundled scenes + procedural shapes, cached as
npz shards under ``--cache`` (resumable); validation on the 3 held-out scenes of `data.VAL_SCENES`.
Training: `magijax.occupancy.train.train`, whole state checkpointed to ``--run-dir`` every 3 minutes (rerun
the same command to resume). Outputs: ``checkpoints/occupancy_small.{msgpack,json}`` (weights, config, sha256,
training time, validation metrics), ``docs/occupancy_loss.png`` and ``docs/occupancy_results.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def load_average() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def plot_history(history: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(history["step"], history["loss"], label="train BCE (EMA)")
    if history["val"]:
        ax.plot([v["step"] for v in history["val"]], [v["bce"] for v in history["val"]], "o-",
                label="validation BCE (held-out scenes)")
    ax.set_xlabel("step")
    ax.set_ylabel("BCE (nats)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--local-k", type=int, default=None,
                    help="neighbours per scale (default: the preset's); another k trains a variant of the preset "
                         "(named <preset>-k<K>, checkpoints/k<K>, with --views walk checkpoints/walk_k<K>; results "
                         "under runs/ of the same name)")
    ap.add_argument("--train-examples", type=int, default=2400)
    ap.add_argument("--val-examples", type=int, default=300)
    ap.add_argument("--procedural", type=int, default=120, help="procedural training scenes")
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--batch", type=int, default=4, help="examples per step")
    ap.add_argument("--queries", type=int, default=512, help="queries per example per step")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--occupied-weight", type=float, default=1.0,
                    help="loss weight of the occupied queries no ray has evidence for (never seen or occluded)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget-min", type=float, default=48.0, help="stop training after this many minutes")
    ap.add_argument("--cache", default=str(ROOT / "runs" / "occupancy_data"))
    ap.add_argument("--run-dir", default=None, help="resumable training state (default: runs/occupancy_train, "
                                                     "or runs/occupancy_train_<variant>)")
    ap.add_argument("--out", default=None, help="checkpoint path (default: checkpoints/occupancy_small for the "
                                                  "shipped recipe, checkpoints/<variant>/occupancy_small otherwise)")
    ap.add_argument("--docs", default=None, help="where the results and loss curve go (default: docs/ for the "
                                                   "shipped recipe, runs/<variant> for any other)")
    ap.add_argument("--smoke", action="store_true", help="tiny data and 60 steps, outputs under runs/smoke")
    ap.add_argument("--views", choices=("targets", "walk"), default="targets",
                    help="how the examples' views are drawn (magijax.occupancy.data): targets = 1-32 random views "
                         "looking at surface points (the shipped model); walk = the agent's own walks on the pose "
                         "grid, up to 100 views, the closed loop's map sizes (data.WALK_DATA; checkpoints/walk)")
    ap.add_argument("--evaluate", default=None, metavar="CHECKPOINT",
                    help="only evaluate this checkpoint on the validation set (by query class) and write --eval-out")
    ap.add_argument("--eval-out", default=None, help="--evaluate: the result file (default: print only)")
    args = ap.parse_args(argv)
    from magijax.occupancy import model as M

    walk = args.views == "walk"
    cfg = M.preset(args.preset)
    if args.local_k is not None and args.local_k != cfg.local_k:
        if args.local_k < 1:
            raise SystemExit(f"--local-k must be >= 1, got {args.local_k}")
        base = cfg.name.removesuffix(f"-k{cfg.local_k}")  # small-k8 with --local-k 16: small-k16
        cfg = dataclasses.replace(cfg, name=f"{base}-k{args.local_k}", local_k=args.local_k)
    variant = variant_name(ap, args, cfg != M.preset(args.preset))
    # the default outputs of any recipe but the shipped one never overwrite the shipped checkpoint and its docs
    args.out = args.out or str(ROOT / "checkpoints" / (f"{variant}/occupancy_small" if variant else "occupancy_small"))
    args.docs = args.docs or str(ROOT / (f"runs/{variant}" if variant else "docs"))
    args.run_dir = args.run_dir or str(ROOT / "runs" / (f"occupancy_train_{variant}" if variant else "occupancy_train"))
    if args.smoke:
        args.train_examples, args.val_examples, args.procedural, args.steps = 40, 12, 4, 60
        args.cache, args.run_dir = str(ROOT / "runs" / "smoke" / "data"), str(ROOT / "runs" / "smoke" / "train")
        args.out, args.docs = str(ROOT / "runs" / "smoke" / "occupancy_small"), str(ROOT / "runs" / "smoke")

    from magijax.occupancy import data as D
    from magijax.occupancy import train as T

    dcfg = D.DataConfig(global_points=cfg.global_points, local_k=cfg.local_k, local_scales=cfg.local_scales,
                        downsample=cfg.downsample, **(D.WALK_DATA if walk else {}))
    tcfg = T.TrainConfig(steps=args.steps, batch_examples=args.batch, queries_per_example=args.queries, lr=args.lr,
                         occupied_weight=args.occupied_weight, seed=args.seed,
                         eval_every=400 if not args.smoke else 30, eval_examples=48)
    print(f"config: {cfg}\ndata: {dcfg}\ntrain: {tcfg}\nload average at start: {load_average()}", flush=True)

    if args.evaluate:
        return evaluate_only(args, D, M, T, dcfg)
    t0 = time.time()
    train_data = D.generate_split("train", args.train_examples, dcfg, args.cache, args.seed, args.procedural)
    val_data = D.generate_split("val", args.val_examples, dcfg, args.cache, args.seed)
    t_data = time.time() - t0
    print(f"data ready in {t_data:.0f} s: {len(train_data['queries'])} train / {len(val_data['queries'])} val "
          f"examples; load {load_average()}", flush=True)

    graphdef, params = M.init_model(cfg, args.seed)
    n_params = M.count_params(params)
    print(f"model {cfg.name}: {n_params} parameters", flush=True)
    budget = None if args.budget_min <= 0 else 60.0 * args.budget_min
    params, history = T.train(graphdef, params, cfg, tcfg, train_data, val_data, args.run_dir, time_budget_s=budget)
    t_train = history["wall_s"]
    load_end = load_average()

    t1 = time.time()
    ev = T.evaluate(graphdef, params, cfg, val_data, geometry_only=True)
    t_eval = time.time() - t1
    summary = {name: {part: {k: round(v, 4) if isinstance(v, float) else v for k, v in m.items()}
                      for part, m in res.items()} for name, res in ev.items()}
    results = {"command": "python experiments/train_occupancy.py " + " ".join(sys.argv[1:]),
               "checkpoint": os.path.relpath(args.out, ROOT), "preset": cfg.name, "n_params": n_params,
               "paper_preset_params": M.count_params(M.init_model(M.PAPER)[1]),
               "train_scenes": list(D.TRAIN_SCENES), "procedural_scenes": args.procedural,
               "val_scenes": list(D.VAL_SCENES), "train_examples": int(len(train_data["queries"])),
               "val_examples": int(len(val_data["queries"])), "queries_per_example": int(dcfg.n_queries),
               "steps_done": history["last_step"], "steps_planned": tcfg.steps,
               "data_wall_s": round(t_data, 1), "train_wall_s": round(t_train, 1), "eval_wall_s": round(t_eval, 1),
               "load_average_end": load_end, "machine": f"{platform.machine()} {os.cpu_count()} CPUs",
               "shell_fraction": D.SHELL_FRACTION, "bce_eps": T.BCE_EPS, "metrics": summary,
               "history_val": history["val"], "data_config": dcfg.to_dict(), "train_config": tcfg.to_dict()}
    M.save_checkpoint(args.out, cfg, params, meta={k: results[k] for k in (
        "train_scenes", "procedural_scenes", "val_scenes", "train_examples", "steps_done", "data_wall_s",
        "train_wall_s", "load_average_end", "machine", "shell_fraction", "data_config", "train_config")} | {
        "val": {name: summary[name]["all"] for name in summary}})
    docs = Path(args.docs)
    docs.mkdir(parents=True, exist_ok=True)
    (docs / "occupancy_results.json").write_text(json.dumps(results, indent=1))
    plot_history(history, docs / "occupancy_loss.png",
                 f"occupancy {cfg.name} ({n_params} params): {history['last_step']} steps, "
                 f"{t_train / 60:.1f} min train, data step {t_data / 60:.1f} min (cache load if cached), 2-core CPU")
    print("\n| backend | BCE | IoU@0.5 | near precision | near recall |\n|---|---|---|---|---|")
    for name in ("learned", "learned_geometry_only", "carving", "carving_free_wins", "carving_calibrated"):
        if name not in summary:
            continue
        m = summary[name]["all"]
        print(f"| {name} | {m['bce']:.4f} | {m['iou']:.3f} | {m['near_precision']:.3f} | {m['near_recall']:.3f} |")
    print(f"\ndata {t_data / 60:.1f} min, training {t_train / 60:.1f} min ({history['last_step']} steps), "
          f"final eval {t_eval:.0f} s; load average {load_end}", flush=True)
    return results


def class_table(ev: dict) -> str:
    """Markdown: BCE and precision / recall of occupied per query class (`train.QUERY_CLASSES`) for the model
    and the carving baselines, with each class's share and its best constant (the class's own occupied share,
    read from the answers: the bound of any fog)."""
    from magijax.occupancy.train import QUERY_CLASSES

    names = [n for n in ("learned", "learned_geometry_only", "carving", "carving_calibrated") if n in ev]
    total = sum(ev["learned"][c]["n"] for c in QUERY_CLASSES)
    lines = ["| queries | share | truly occupied | best constant BCE | " + " | ".join(f"{n} BCE" for n in names) +
             " | learned precision / recall |", "|---|---|---|---|" + "---|" * len(names) + "---|"]
    for c in QUERY_CLASSES:
        m = ev["learned"][c]
        r = min(max(m["occupied_share"], 1e-4), 1 - 1e-4)
        const = -(r * np.log(r) + (1 - r) * np.log1p(-r))
        lines.append(f"| {c} | {m['n'] / total:.3f} | {m['occupied_share']:.3f} | {const:.3f} | " +
                     " | ".join(f"{ev[n][c]['bce']:.3f}" for n in names) +
                     f" | {m['precision']:.3f} / {m['recall']:.3f} |")
    return "\n".join(lines)


RECIPE_FLAGS = ("train_examples", "val_examples", "procedural", "steps", "batch", "queries", "lr", "occupied_weight",
                "seed")


def variant_name(ap, args, other_k: bool) -> str:
    """"" for the shipped recipe (every flag that shapes the model or its results at its default), else a
    folder name for the run's outputs: the preset if not small, ``walk``, ``k<K>``, then ``<flag><value>`` of
    each other changed flag, joined by "_" (e.g. ``walk_k16``, ``seed1``)."""
    parts = ([args.preset] if args.preset != "small" else []) + (["walk"] if args.views == "walk" else [])
    parts += [f"k{args.local_k}"] if other_k else []
    parts += [f"{f.replace('_', '')}{getattr(args, f):g}" for f in RECIPE_FLAGS
              if getattr(args, f) != ap.get_default(f)]
    return "_".join(parts)


def argv_for_record(args) -> list[str]:
    """The flags of an --evaluate run as a command line (caches and outputs left out: they name no input)."""
    out = ["--evaluate", str(args.evaluate), "--views", args.views]
    if args.val_examples != 300:
        out += ["--val-examples", str(args.val_examples)]
    if args.seed != 0:
        out += ["--seed", str(args.seed)]
    return out + (["--eval-out", "OUT"] if args.eval_out else [])


def evaluate_only(args, D, M, T, dcfg) -> dict:
    cfg, graphdef, params, info = M.load_checkpoint(args.evaluate)
    if (cfg.global_points, cfg.local_k, cfg.local_scales, cfg.downsample) != (
            dcfg.global_points, dcfg.local_k, dcfg.local_scales, dcfg.downsample):
        dcfg = dataclasses.replace(dcfg, global_points=cfg.global_points, local_k=cfg.local_k,
                                   local_scales=cfg.local_scales, downsample=cfg.downsample)
    t0 = time.time()
    val_data = D.generate_split("val", args.val_examples, dcfg, args.cache, args.seed)
    ev = T.evaluate(graphdef, params, cfg, val_data, geometry_only=True)
    summary = {name: {part: {k: round(v, 4) if isinstance(v, float) else v for k, v in m.items()}
                      for part, m in res.items()} for name, res in ev.items()}
    text = class_table(summary)
    print(text, flush=True)
    out = {"command": "python experiments/train_occupancy.py " + " ".join(argv_for_record(args)),
           "checkpoint": str(args.evaluate), "weights_sha256": info.get("weights_sha256"),
           "data_config": dcfg.to_dict(),
           "val_scenes": list(D.VAL_SCENES), "val_examples": int(len(val_data["queries"])),
           "wall_s": round(time.time() - t0, 1), "machine": f"{platform.machine()} {os.cpu_count()} CPUs",
           "metrics": summary, "table": text}
    if args.eval_out:
        Path(args.eval_out).write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
