"""The paper's experiments (experiments/benchmark.py, experiments/ablate.py, magijax/summary.py): a batched
ablation equals separate runs cell by cell; the tables are recomputed from the result files; the
perfect-imagination backend answers for never-seen proxies; the wheeled robot's episode moves as its action
space says."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import pytest

from conftest import experiment_script, moves_clear_of
from magijax import explore, explore_batch
from magijax.explore import compiled_programs
from magijax.gaussians import OCCUPIED
from magijax.grid import resolve_jobs, run_grid
from magijax.imagine import ImagineConfig, refresh
from magijax.metrics import completeness
from magijax.occupancy.backends import OccupancyBackend
from magijax.summary import compact, load_results, mean_std, paired, save_results, select

ROOT = Path(__file__).resolve().parents[1]


ablate = experiment_script("ablate")
benchmark = experiment_script("benchmark")


def test_batched_ablation_equals_separate_runs_and_tables_come_from_the_files(tmp_path):
    """Three (N_b, N_d, N_f) cells of an ablation and greedy run as lockstep batches of two of a grid compiled
    for static sizes (3, 3) (`max_sizes`; the cells masked at run time) give each episode exactly as `explore`
    alone compiled for that cell; after a first batch of another pair of cells, a second pair with the same
    static sizes compiles nothing new. The tables and paired margins are recomputed from the result file,
    equal to the per-episode numbers."""
    cells = [dict(n_beams=2, horizon=3, replan_every=1),
             dict(n_beams=3, horizon=2, replan_every=2), dict(n_beams=3, horizon=3, replan_every=1)]
    specs = [dict(scene="castle_60m", policy="magician", seed=1, start=1, occupancy="oracle", **c) for c in cells]
    specs.append(dict(scene="castle_60m", policy="greedy", seed=1, start=1, occupancy="oracle"))
    records = run_grid(specs, tmp_path / "grid", steps=3, preset="tiny", batch_size=2, progress=False,
                       max_sizes=(3, 3))
    assert {r["batch"] for r in records} == {2}  # two lockstep batches of two
    keys = ("coverage", "c2w", "actions", "gains", "refused", "auc", "final_coverage")
    for spec, rec in zip(specs, records):
        solo = explore(spec["scene"], spec["policy"], steps=3, seed=1, start=1, preset="tiny",
                       **{k: v for k, v in spec.items() if k not in ("scene", "policy", "seed", "start")}).metrics()
        for key in keys:
            assert rec[key] == solo[key], (spec, key)
    step = compiled_programs()["step"]
    a = explore_batch([specs[0], specs[3]], steps=3, preset="tiny", max_sizes=(3, 3))  # cells up to (2, 3)
    n = step._cache_size()
    b = explore_batch(specs[1:3], steps=3, preset="tiny", max_sizes=(3, 3))  # cells up to (3, 3)
    assert step._cache_size() == n
    for ep, rec in zip(a + b, [records[0], records[3], records[1], records[2]]):
        assert all(ep.metrics()[key] == rec[key] for key in keys)

    labels = [f"N_b={c['n_beams']} N_d={c['horizon']} N_f={c['replan_every']}" for c in cells] + ["greedy"]
    rows = [compact(r, cell=lab) for r, lab in zip(records, labels)]
    save_results(tmp_path / "r.json", rows, {"command": "test", "preset": "tiny", "steps": 3})
    back, meta = load_results(tmp_path / "r.json")
    assert meta["command"] == "test" and meta["date"] and meta["machine"]
    for row, rec in zip(back, records):
        assert row["auc"] == rec["auc"] and row["coverage"] == rec["coverage"]
    # the benchmark report (Markdown) from the file: the means are the file's, one magician cell paired with greedy
    text = benchmark.report(back[2:], meta, ["magician", "greedy"], ["castle_60m"], None)
    assert f"| magician | 1 | {back[2]['auc']:.3f} | {back[2]['final_coverage']:.3f} | " in text
    d_auc, d_fin = back[2]["auc"] - back[3]["auc"], back[2]["final_coverage"] - back[3]["final_coverage"]
    assert f"| greedy | all | 1 | {100 * d_auc:+.1f} | {100 * d_fin:+.1f} | {int(d_auc > 0)} of 1 |" in text
    with pytest.raises(ValueError, match="one episode per"):  # three magician cells share one key
        paired(back[:3], back[3:], "auc")


def test_statistics_against_known_values():
    """Sample standard deviation (ddof 1); the overall row's spread is over starts of scene means, not over
    all episodes; paired differences by (scene, start, seed)."""
    assert np.allclose(mean_std([0.1, 0.2, 0.3]), (0.2, 0.1))
    rows = [dict(scene=s, start=k, seed=k, policy="magician", auc=v, final_coverage=v, refusals=0)
            for s, vals in (("a", (0.2, 0.4)), ("b", (0.6, 0.8))) for k, v in enumerate(vals)]
    # per start over scenes: start 0 -> 0.4, start 1 -> 0.6: std 0.1414 (over all four episodes: 0.258)
    from magijax.summary import policy_table
    assert "| magician | 4 | 0.500 ± 0.141 | 0.500 ± 0.141 | 0.0 ± 0.0 |" in policy_table(rows, ["magician"], ["a", "b"])
    g = [dict(r, policy="greedy", auc=r["auc"] - 0.1 * (r["start"] + 1)) for r in rows]
    d = paired(rows, g, "auc")
    assert d["n"] == 4 and np.isclose(d["mean"], 0.15) and np.isclose(d["std"], np.std([0.1, 0.2] * 2, ddof=1))


def test_comparison_against_result_files_of_both_kinds(tmp_path):
    """`summary.compare_with` pairs episodes with a grid result file and with an imagination.py summary (its
    ``final`` read as final coverage, seed = start); only the same (scene, start, seed) count."""
    from magijax.summary import compare_table, compare_with
    ours = [dict(scene="a", start=k, seed=k, policy="magician", auc=0.5 + 0.1 * k, final_coverage=0.8,
                 coverage=[0.3, 0.8]) for k in (0, 1)]
    grid = [dict(r, auc=r["auc"] - 0.02, final_coverage=0.7, coverage=[0.3, 0.8 - 0.1 * k])
            for k, r in enumerate(ours)] + [dict(ours[0], scene="b", auc=0.0)]
    save_results(tmp_path / "grid.json", grid, {"command": "x"})
    probe = {"policy": "magician", "episodes": [dict(scene="a", start=1, final=0.9, auc=0.7, stall_steps=0)]}
    (tmp_path / "probe.json").write_text(json.dumps(probe))
    c = compare_with(ours, f"{tmp_path / 'grid.json'}:magician")
    assert c["pairs"] == 2 and np.isclose(c["auc_pp"], 2.0) and np.isclose(c["final_pp"], 10.0) and c["higher_auc"] == 2
    assert np.isclose(c["theirs_auc"], 0.53) and np.isclose(c["theirs_final"], 0.7)
    c2 = compare_with(ours, f"{tmp_path / 'probe.json'}:magician")
    assert c2["pairs"] == 1 and np.isclose(c2["auc_pp"], -10.0) and np.isclose(c2["final_pp"], -10.0)
    assert c["same_curve"] == 1 and c2["same_curve"] is None  # start 0's curve is the same; a summary has none
    assert "| 2 | 0.530 / 0.700 | +2.0 ± 0.0 | +10.0 ± 0.0 | 2 of 2 | 1 of 2 |" in compare_table([c])
    assert compare_table([c2]).endswith("| 0 of 1 | - |")
    with pytest.raises(ValueError, match="no greedy episode"):
        compare_with(ours, f"{tmp_path / 'grid.json'}:greedy")


def test_ablation_tables_recompute_from_rows():
    """ablate.tables: each N_b x N_d cell is the mean of its rows over the (scene, start) blocks that finished
    every cell (a block with one cell is left out); the bound's margin is magician - greedy over pairs.
    Synthetic rows with known values."""
    rows = []
    for b in ablate.NB:
        for d in ablate.ND:
            for k in (0, 1):
                rows.append(dict(scene="s", seed=k, start=k, policy="magician", auc=0.1 * b + 0.01 * d + 0.001 * k,
                                 final_coverage=0.5, cells={"nbnd": f"N_b={b} N_d={d}"}))
    rows.append(dict(scene="t", seed=0, start=0, policy="magician", auc=9.0, final_coverage=9.0,
                     cells={"nbnd": "N_b=10 N_d=15"}))  # an unfinished block
    for o in ablate.BACKENDS:
        for p, auc in (("magician", 0.7), ("greedy", 0.6 if o == "oracle_everywhere" else 0.7)):
            rows.append(dict(scene="s", seed=0, start=0, policy=p, auc=auc, final_coverage=0.8,
                             cells={"bound": f"occupancy={o}"}))
    text = ablate.tables(rows, {"preset": "cpu", "steps": 100, "scenes": ["s"], "starts": [0, 1]})
    line = next(ln for ln in text.splitlines() if ln.startswith("| 10 |"))
    want = np.mean([0.1 * 10 + 0.01 * 15 + 0.001 * k for k in (0, 1)])
    assert line.endswith(f"| {want:.3f} (n=2) |") and line.count("(n=2)") == 5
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
    """``agent="wheeled"``: a level camera 1.25 m above the floor below the start (vizdoom's floor: z = 0);
    every executed move is a forward step of ``wheel_forward`` along the heading, a turn of +10 deg (left,
    action 1) or -10 deg (right, action 2) in place, or a refusal (no motion); the episode has both kinds.
    Indoors it records Comp.(%) / Comp.(cm) of its reconstruction (recomputed here from its points). With
    ``surface_obstacles`` (the default) the random policy's every forward step passes farther than the
    safety radius from every point of the map's surface buffer when it decided (float64 segment distances)."""
    log = []

    def probe(t, setups, agents, tasks):
        a = jax.device_get(jax.tree_util.tree_map(lambda x: x[0], agents))
        m = a.belief.map
        surface = np.asarray(m.points, np.float64)[np.asarray(m.valid)]  # the buffer's filled slots
        log.append((bool(a.moving), np.asarray(a.move, np.float64), surface, float(jax.device_get(tasks.safety)[0])))

    ep = explore_batch([dict(scene="vizdoom_my_way_home", policy="random", seed=0, occupancy="oracle",
                             agent="wheeled", wheel_forward=0.5)], 12, "tiny", probe=probe)[0]
    assert ep.config["surface_obstacles"]
    assert moves_clear_of(log[:-1])
    c2w = np.asarray(ep.c2w, np.float64)
    np.testing.assert_allclose(c2w[:, 2, 2], 0.0, atol=1e-6)  # level: the view axis is horizontal
    np.testing.assert_allclose(c2w[:, 2, 3], 1.25, atol=1e-6)
    heading = np.degrees(np.arctan2(c2w[:, 1, 2], c2w[:, 0, 2]))
    kinds = set()
    for t, a in enumerate(ep.actions):
        step = c2w[t + 1, :3, 3] - c2w[t, :3, 3]
        turn = (heading[t + 1] - heading[t] + 180.0) % 360.0 - 180.0
        if ep.refused[t] or a < 0:
            np.testing.assert_allclose(step, 0.0, atol=1e-6)
            continue
        kinds.add(int(a))
        if a == 0:
            np.testing.assert_allclose(np.linalg.norm(step), 0.5, rtol=1e-5)
            np.testing.assert_allclose(step[:2] / 0.5, c2w[t, :2, 2], atol=1e-5)
            np.testing.assert_allclose(turn, 0.0, atol=1e-3)
        else:
            np.testing.assert_allclose(turn, 10.0 if a == 1 else -10.0, atol=1e-3)
            np.testing.assert_allclose(step, 0.0, atol=1e-6)
    assert 0 in kinds and kinds & {1, 2}, ep.actions
    assert ep.comp_pct is not None and ep.metrics()["comp_cm"] == ep.comp_cm
    assert (ep.comp_pct, ep.comp_cm) == completeness(explore_samples(ep), ep.points)
    assert 0 < ep.comp_pct < 100
    assert explore("castle_60m", "random", steps=1, preset="tiny", occupancy="carving").comp_pct is None


def explore_samples(ep):
    """The coverage metric's true-surface samples of the episode (the tracker's, by scene and seed)."""
    from magijax.metrics import CoverageTracker
    from magijax.scene import load_scene

    return CoverageTracker.for_scene(load_scene(ep.scene), n=ep.config["n_samples"], seed=ep.seed).samples


def test_benchmark_specs_resolve_test_scenes_by_path(tmp_path):
    """The benchmark names meshes by path (any worker can load them) and fingerprints them by name and mesh
    digest: the same mesh in another folder is the same episode; another mesh under the name is not."""
    bundled = ROOT / "magijax" / "data" / "scenes"
    (tmp_path / "copy").mkdir()
    (tmp_path / "copy" / "castle_60m.ply").write_bytes((bundled / "castle_60m.ply").read_bytes())
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "castle_60m.ply").write_bytes((bundled / "gothic_cathedral.ply").read_bytes())
    fp = [resolve_jobs([dict(scene=p, seed=0)], 5, "tiny")[0]["fingerprint"]
          for p in [str(bundled / "castle_60m.ply")] + benchmark.scene_paths(["castle_60m"], str(tmp_path / "copy"))
          + benchmark.scene_paths(["castle_60m"], str(tmp_path / "other"))]
    assert benchmark.scene_paths(["castle_60m"], str(tmp_path / "copy"))[0].startswith(str(tmp_path))
    assert fp[0] == fp[1] != fp[2]


def test_merged_parts_give_the_tables_of_the_whole_run(tmp_path):
    """`summary.merge_results`: a result file split by policy into two parts merges back into the same episodes
    and the same tables (`benchmark.report`); parts of other experiments or repeating an episode are refused."""
    from magijax.summary import merge_results

    whole = ROOT / "docs" / "results" / "benchmark_test_surface_obstacles.json"
    rows, meta = load_results(whole)
    parts = []
    for pol in meta["policies"]:
        part = tmp_path / f"{pol}.json"
        save_results(part, select(rows, policy=pol), dict(meta, policies=[pol], command=f"part {pol}"))
        parts.append(part)
    merged, mmeta = merge_results(parts)
    assert sorted(map(json.dumps, merged)) == sorted(map(json.dumps, rows))
    assert mmeta["policies"] == meta["policies"] and [p["command"] for p in mmeta["parts"]] == ["part magician",
                                                                                                 "part greedy"]
    table = lambda r, m: benchmark.report(r, m, m["policies"], m["scenes"], None).split("| policy |")[1]  # noqa: E731
    assert table(merged, mmeta) == table(rows, meta)
    head = benchmark.report(merged, mmeta, mmeta["policies"], mmeta["scenes"], None).split("| policy |")[0]
    assert "- `part magician`: magician; machine: " in head and "- `part greedy`: greedy;" in head
    # split by scene instead (the outdoor and indoor runs of a split): the scenes are the parts' in order
    by_scene = []
    for i, names in enumerate([meta["scenes"][:2], meta["scenes"][2:]]):
        by_scene.append(tmp_path / f"scenes{i}.json")
        save_results(by_scene[-1], select(rows, scene=tuple(names)), dict(meta, scenes=names))
    merged, smeta = merge_results(by_scene)
    assert smeta["scenes"] == meta["scenes"] and [p["scenes"] for p in smeta["parts"]] == [meta["scenes"][:2],
                                                                                           meta["scenes"][2:]]
    assert table(merged, smeta) == table(rows, meta)
    with pytest.raises(ValueError, match="repeats the episode"):
        merge_results([parts[0], parts[0]])
    other = tmp_path / "other.json"
    save_results(other, select(rows, policy="greedy"), dict(meta, policies=["greedy"], steps=50))
    with pytest.raises(ValueError, match="steps"):
        merge_results([parts[0], other])
    changed = tmp_path / "changed.json"  # a part run with another setting
    save_results(changed, [dict(r, config=dict(r["config"], fog=0.3)) for r in select(rows, policy="greedy")],
                 dict(meta, policies=["greedy"]))
    with pytest.raises(ValueError, match="other settings \\(fog\\)"):
        merge_results([parts[0], changed])
    rest = tmp_path / "greedy_rest.json"  # greedy on the other scenes, magician on two scenes only
    save_results(rest, select(rows, policy="greedy", scene=tuple(meta["scenes"][2:])),
                 dict(meta, policies=["greedy"], scenes=meta["scenes"][2:]))
    with pytest.raises(ValueError, match="not one table"):
        merge_results([by_scene[0], rest])


def test_benchmarks_page_shows_the_tables_of_the_committed_result_files():
    """docs/benchmarks.md: every table row is recomputed from a committed result file by the script that
    made it (benchmark.report, ablate.tables), so no number there is typed by hand: each block
    ``<!-- BEGIN name -->`` holds the tables of docs/results/<name>.json; a benchmark result file without a
    block is a superseded run, and the page links its tables (docs/results/<name>.md, which must be the
    file's own tables too)."""
    import re

    page = (ROOT / "docs" / "benchmarks.md").read_text()
    results = ROOT / "docs" / "results"
    blocks = dict(re.findall(r"<!-- BEGIN (\S+) -->\n(.*?)<!-- END \1 -->", page, re.S))
    files = sorted(results.glob("benchmark_*.json")) + [results / "ablate.json"]
    assert len([f for f in files if f.stem in blocks]) >= 3
    for f in files:
        rows, meta = load_results(f)
        text = (ablate.tables(rows, meta) if f.stem == "ablate" else
                benchmark.report(rows, meta, meta["policies"], meta["scenes"], None))
        lines = [ln for ln in text.splitlines() if ln.startswith("| ") and not ln.startswith("| ---")]
        assert len(lines) > 5, f
        if f.stem in blocks:
            shown = blocks[f.stem]
        else:
            assert f"results/{f.stem}.md" in page, f"{f.name}: neither a block nor a linked superseded run"
            shown = f.with_suffix(".md").read_text()
        missing = [ln for ln in lines if ln not in shown]
        assert not missing, f"{f.name}: regenerate its tables ({missing[:2]})"
    ceiling = experiment_script("ceiling").table(json.loads((results / "ceiling.json").read_text()))
    assert all(ln in page for ln in ceiling.splitlines() if ln.startswith("| "))

