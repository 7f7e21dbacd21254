"""The paper's experiments (experiments/benchmark.py, experiments/ablate.py, magijax/summary.py): a batched
ablation equals separate runs cell by cell; the tables are recomputed from the result files; the
perfect-imagination backend answers for never-seen proxies; the wheeled robot's episode moves as its action
space says."""

import importlib.util
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from magijax import explore
from magijax.gaussians import OCCUPIED
from magijax.grid import resolve_jobs, run_grid
from magijax.imagine import ImagineConfig, refresh
from magijax.metrics import completeness
from magijax.occupancy.backends import OccupancyBackend
from magijax.summary import compact, load_results, mean_std, paired, save_results

ROOT = Path(__file__).resolve().parents[1]


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ablate = _script("ablate")
benchmark = _script("benchmark")


def test_nbnd_order_gives_every_batch_the_largest_sizes():
    """Every lockstep batch of the N_b x N_d grid holds the largest N_b and N_d (one compiled program), and
    the order is a permutation of the cells."""
    for scenes, bs in ((("a",), 8), (("a", "b"), 8), (("a", "b", "c"), 6)):
        g = ablate.grid(["nbnd"], list(scenes), [0], "cpu", bs)
        specs = [s for _, _, s in g]
        assert len(specs) == 20 * len(scenes)
        assert sorted((s["scene"], s["n_beams"], s["horizon"]) for s in specs) == sorted(
            (sc, b, d) for sc in scenes for b in ablate.NB for d in ablate.ND)
        for i in range(0, len(specs), bs):
            batch = specs[i:i + bs]
            assert max(s["n_beams"] for s in batch) == 10 and max(s["horizon"] for s in batch) == 15


def test_batched_ablation_equals_separate_runs_and_tables_come_from_the_files(tmp_path):
    """Three (N_b, N_d, N_f) cells and greedy of the ablation grid run as one lockstep batch (one compiled program, the
    cells masked at run time) give each cell's episode exactly as `explore` alone compiled for that cell; the
    tables and the paired margin are recomputed from the result file, equal to the per-episode numbers."""
    cells = [dict(n_beams=2, horizon=3, replan_every=1),
             dict(n_beams=3, horizon=2, replan_every=2), dict(n_beams=3, horizon=3, replan_every=1)]
    specs = [dict(scene="castle_60m", policy="magician", seed=1, start=1, occupancy="oracle", **c) for c in cells]
    specs.append(dict(scene="castle_60m", policy="greedy", seed=1, start=1, occupancy="oracle"))
    records = run_grid(specs, tmp_path / "grid", steps=3, preset="tiny", batch_size=8, progress=False)
    assert {r["batch"] for r in records} == {4}  # one lockstep batch
    for spec, rec in zip(specs, records):
        solo = explore(spec["scene"], spec["policy"], steps=3, seed=1, start=1, preset="tiny",
                       **{k: v for k, v in spec.items() if k not in ("scene", "policy", "seed", "start")}).metrics()
        for key in ("coverage", "c2w", "actions", "gains", "refused", "auc", "final_coverage"):
            assert rec[key] == solo[key], (spec, key)

    labels = [f"N_b={c['n_beams']} N_d={c['horizon']} N_f={c['replan_every']}" for c in cells] + ["greedy"]
    rows = [compact(r, cell=lab) for r, lab in zip(records, labels)]
    save_results(tmp_path / "r.json", rows, {"command": "test", "preset": "tiny", "steps": 3})
    back, meta = load_results(tmp_path / "r.json")
    assert meta["command"] == "test" and meta["date"] and meta["machine"]
    for row, rec in zip(back, records):
        assert row["auc"] == rec["auc"] and row["coverage"] == rec["coverage"]
    # the benchmark report (Markdown) from the file: every mean is the mean of the file's rows
    text = benchmark.report(back, meta, ["magician", "greedy"], ["castle_60m"], None)
    m = [r for r in back if r["policy"] == "magician"]
    mean, std = mean_std(r["auc"] for r in m)
    assert f"| magician | 3 | {mean:.3f} ± {std:.3f} |" in text
    d = paired(m, [r for r in back if r["policy"] == "greedy"], "auc")
    g_auc = records[-1]["auc"]  # the greedy episode pairs with each magician cell (same scene, start, seed)
    assert d["n"] == 3 and np.isclose(d["mean"], np.mean([r["auc"] - g_auc for r in m]))
    assert f"| greedy | all | 3 | {100 * d['mean']:+.1f} ± {100 * d['std']:.1f} |" in text


def test_ablation_tables_recompute_from_rows():
    """ablate.tables: each N_b x N_d cell is the mean of its rows; the bound's margin is magician - greedy
    over paired episodes. Synthetic rows with known values."""
    rows = []
    for b in (1, 10):
        for d in (1, 15):
            for k in (0, 1):
                rows.append(dict(scene="s", seed=k, start=k, policy="magician", auc=0.1 * b + 0.01 * d + 0.001 * k,
                                 final_coverage=0.5, cells={"nbnd": f"N_b={b} N_d={d}"}))
    for p, auc in (("magician", 0.7), ("greedy", 0.6)):
        rows.append(dict(scene="s", seed=0, start=0, policy=p, auc=auc, final_coverage=0.8,
                         cells={"bound": "occupancy=oracle_everywhere"}))
    text = ablate.tables(rows, {"preset": "cpu", "steps": 100, "scenes": ["s"], "starts": [0, 1]})
    line = next(ln for ln in text.splitlines() if ln.startswith("| 10 |"))
    want = np.mean([0.1 * 10 + 0.01 * 15 + 0.001 * k for k in (0, 1)])
    assert f"{want:.3f} (n=2)" in line and line.count("(n=2)") == 2 and line.count(" - ") == 3
    bound = next(ln for ln in text.splitlines() if ln.startswith("| occupancy=oracle_everywhere"))
    assert bound.endswith("| +10.0 | +0.0 |")


def test_oracle_everywhere_answers_for_never_seen_proxies():
    """`refresh` with oracle_everywhere sets every proxy's opacity from the true occupancy (seen or not),
    while the oracle leaves never-seen proxies at occupancy 0.5 (no Gaussian)."""
    from magijax.gaussians import Gaussians, radii_from_knn, sample_proxies
    from magijax.imagine import init_belief
    from magijax.occupancy.mapping import init_map

    box = np.array([[-5.0, -5.0, 0.0], [5.0, 5.0, 5.0]])
    proxies = sample_proxies(box[0], box[1], 200, seed=0)
    g = Gaussians.from_proxies(proxies, np.full(200, 0.5, np.float32), radii=radii_from_knn(proxies))
    m = init_map(64, 4, 200, box, points_per_view=16)
    m = m.replace(seen_at=m.seen_at.at[:50].set(1), camera_count=jnp.int32(1))  # 50 seen, 150 never seen
    prob = np.where(np.arange(200) % 3 == 0, 0.9, 0.1).astype(np.float32)
    out = {}
    for name in ("oracle", "oracle_everywhere"):
        cfg = ImagineConfig(backend=OccupancyBackend(name), trust_carving=False, fog=0.0)
        belief = init_belief(cfg, m, {"prob": jnp.asarray(prob)})
        g1, _ = refresh(cfg, g, belief, jax.random.PRNGKey(0))
        out[name] = np.asarray(g1.opacity)
    want_all = np.where(prob > OCCUPIED, prob, 0.0)
    np.testing.assert_array_equal(out["oracle_everywhere"], want_all)
    np.testing.assert_array_equal(out["oracle"][:50], want_all[:50])
    np.testing.assert_array_equal(out["oracle"][50:], 0.0)
    assert (want_all[50:] > 0).sum() > 20


def test_wheeled_episode_moves_as_its_action_space():
    """``agent="wheeled"``: a level camera at floor + 1.25 m; every executed move is a forward step of
    ``wheel_forward`` along the heading or a 10-degree turn in place (or a refusal: no motion); indoors the
    episode records Comp.(%) / Comp.(cm) of its reconstruction (recomputed here from its points)."""
    ep = explore("vizdoom_my_way_home", "greedy", steps=4, seed=0, preset="tiny", occupancy="oracle",
                 agent="wheeled", wheel_forward=0.5)
    c2w = np.asarray(ep.c2w, np.float64)
    np.testing.assert_allclose(c2w[:, 2, 2], 0.0, atol=1e-6)  # level: the view axis is horizontal
    z = c2w[0, 2, 3]
    np.testing.assert_allclose(c2w[:, 2, 3], z, atol=1e-6)
    heading = np.degrees(np.arctan2(c2w[:, 1, 2], c2w[:, 0, 2]))
    for t, a in enumerate(ep.actions):
        step = c2w[t + 1, :3, 3] - c2w[t, :3, 3]
        turn = (heading[t + 1] - heading[t] + 180.0) % 360.0 - 180.0
        if ep.refused[t] or a < 0:
            np.testing.assert_allclose(step, 0.0, atol=1e-6)
        elif a == 0:
            np.testing.assert_allclose(np.linalg.norm(step), 0.5, rtol=1e-5)
            np.testing.assert_allclose(step[:2] / 0.5, c2w[t, :2, 2], atol=1e-5)
        else:
            np.testing.assert_allclose(abs(turn), 10.0, atol=1e-3)
            np.testing.assert_allclose(step, 0.0, atol=1e-6)
    assert ep.comp_pct is not None and ep.metrics()["comp_cm"] == ep.comp_cm
    samples = explore_samples(ep)
    assert (ep.comp_pct, ep.comp_cm) == completeness(samples, ep.points)
    assert json.loads(json.dumps(ep.metrics()))["comp_pct"] == ep.comp_pct


def explore_samples(ep):
    """The coverage metric's true-surface samples of the episode (the tracker's, by scene and seed)."""
    from magijax.metrics import CoverageTracker
    from magijax.scene import load_scene

    return CoverageTracker.for_scene(load_scene(ep.scene), n=ep.config["n_samples"], seed=ep.seed).samples


def test_benchmark_specs_resolve_test_scenes_by_path():
    """The benchmark names test-split meshes by path (any worker can load them) and fingerprints them by
    name and mesh digest: the same mesh under another folder is the same episode."""
    shared = ROOT.parent / "shared" / "scenes"
    bundled = ROOT / "magijax" / "data" / "scenes"
    a = resolve_jobs([dict(scene=str(bundled / "castle_60m.ply"), seed=0)], 5, "tiny")[0]
    paths = benchmark.scene_paths(["castle_60m"], str(shared) if shared.is_dir() else None)
    b = resolve_jobs([dict(scene=paths[0], seed=0)], 5, "tiny")[0]
    assert a["fingerprint"] == b["fingerprint"] and a["name"].startswith("castle_60m/")
