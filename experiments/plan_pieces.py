"""Where a planning step's time goes: the compiled search against its pieces, each compiled alone.

    python experiments/plan_pieces.py [--scene castle_60m] [--repeats 5]

The setting is experiments/speed_planner.py's (cpu preset: 20k Gaussians, 64 x 112, N_b = N_d = 10, drone
space, its benchmark Gaussians). Rows, in this one run:
- the compiled plan step (view cache), best and median of ``--repeats``, and the distinct views it renders;
- `planner.view_contribution` (render + the second pass that sums d gain / d novelty per Gaussian), per view,
  over the 100 poses of the plan's beams (`lax.map`, one view at a time as the search renders them), and
  that times the plan's views;
- the same `view_contribution` with every novelty 0: the planner asks only for the Gaussians with novelty
  (``only_novel``), so every chunk of the second pass is skipped and what is left is its first pass (the
  render without the novelty image, the per-bin factors and the weights); the row above less this one is
  the second pass;
- render + `coverage_gain` alone over the same poses (what the Python-loop search calls per candidate);
  these three per-view rows are timed in ``--repeats`` interleaved rounds, so that the machine's drifts in
  speed fall on each of them alike;
- `actions.legal_moves` for 10 beams, and `gain.mark_observed` for 10 beams: one search step's worth, and
  that times the 10 steps.
It also prints what the plan's views hold on average (`splat.render_stats`): Gaussians in view, the cells of
their windows, and the blocks of 16 cells the renderer walks for them (a window's last block is padded).
The pieces' sum need not be the step's time (the search's loop, cache bookkeeping and XLA's threads), but it
shows which piece a faster search must cut. The 1-minute load is printed.
"""

from __future__ import annotations

import argparse
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from magijax.actions import legal_moves
from magijax.gain import coverage_gain, mark_observed
from magijax.planner import PlannerConfig, PlanState, make_plan_step, problem, view_contribution
from magijax.splat import BLOCK, DEFAULT_MODE, render, render_stats
from speed_planner import benchmark_setting, timed, timed_rounds


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="castle_60m")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    scene, cam, space, g, start, d_th, tol, safety = benchmark_setting(args.scene, 20000, 64, 112)
    print(f"plan pieces: {scene.name}, {g.n} Gaussians, {cam.height} x {cam.width}, N_b = N_d = 10, "
          f"A = {space.n_actions}, mode {DEFAULT_MODE}, {jax.local_device_count()} device(s), "
          f"load {os.getloadavg()[0]:.2f}")
    cfg = PlannerConfig(cam=cam, space=space, d_th=d_th, tolerance=tol, safety_radius=safety, max_beams=10,
                        max_horizon=10, mode=DEFAULT_MODE)
    state = PlanState.create(cfg, g, start)
    step = jax.jit(make_plan_step(cfg)).lower(state).compile()
    plan = jax.block_until_ready(step(state))
    n_views = int(plan.n_views)
    best, med, _ = timed(lambda: jax.block_until_ready(step(state)), args.repeats)
    rows = [("compiled plan step (view cache)", best * 1e3, med * 1e3, f"{n_views} views")]

    c2ws = jnp.asarray(np.asarray(plan.beam_c2w).reshape(-1, 4, 4))
    k = c2ws.shape[0]
    p = problem(g, cam, space, 10, 10, d_th, tol, safety, max_beams=10, max_horizon=10, mode=DEFAULT_MODE)
    contrib = jax.jit(lambda cs: jax.lax.map(lambda c: view_contribution(p, c), cs))
    p0 = problem(g.replace(novelty=jnp.zeros_like(g.novelty)), cam, space, 10, 10, d_th, tol, safety,
                 max_beams=10, max_horizon=10, mode=DEFAULT_MODE)
    first = jax.jit(lambda cs: jax.lax.map(lambda c: view_contribution(p0, c), cs))
    plain = jax.jit(lambda cs: jax.lax.map(
        lambda c: (lambda r: (coverage_gain(r, d_th), r.depth))(render(g, cam, c)), cs))
    per_view = (("view_contribution", contrib), ("view_contribution, every novelty 0 (its first pass)", first),
                ("render + coverage_gain", plain))
    for _, fn in per_view:
        jax.block_until_ready(fn(c2ws))
    times = timed_rounds([(name, functools.partial(lambda f: jax.block_until_ready(f(c2ws)), fn), args.repeats)
                          for name, fn in per_view])
    for name, _ in per_view:
        b, m, _ = times[name]
        rows.append((f"{name}, per view ({k} poses)", b / k * 1e3, m / k * 1e3,
                     f"x {n_views} views: {b / k * n_views * 1e3:.0f} ms"))

    beams = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (10,) + jnp.shape(x)), start)
    moves = jax.jit(lambda ss: jax.vmap(lambda s: legal_moves(space, s, g, safety))(ss))
    depth = jnp.asarray(np.asarray(render(g, cam, c2ws[0]).depth))
    mark = jax.jit(lambda cs: jax.vmap(lambda c: mark_observed(g, cam, c, depth, tol))(cs))
    for name, fn, x in (("legal_moves, 10 beams", moves, beams), ("mark_observed, 10 beams", mark, c2ws[:10])):
        jax.block_until_ready(fn(x))
        b, m, _ = timed(lambda: jax.block_until_ready(fn(x)), args.repeats)
        rows.append((name, b * 1e3, m * 1e3, f"x 10 steps: {b * 1e4:.0f} ms"))

    st = jax.jit(jax.vmap(lambda c: render_stats(g, cam, c)))(c2ws)
    vis, cells, blocks = (float(np.mean(np.asarray(x))) for x in (st.visible, st.fragments, st.blocks))
    print(f"per view ({k} poses): {vis:.0f} Gaussians in view, {cells:.0f} window cells, {blocks:.0f} blocks "
          f"= {blocks * BLOCK:.0f} cells walked ({cells / (blocks * BLOCK):.0%} of them in a window)")
    print("\n| piece | best (ms) | median (ms) | |\n|---|---|---|---|")
    for name, b, m, note in rows:
        print(f"| {name} | {b:.2f} | {m:.2f} | {note} |")
    print(f"\nload after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
