"""What the search's collision test costs, with and without the seen surface as obstacle points.

    python experiments/collision_cost.py [--gaussians 24096] [--obstacles 16384] [--rounds 15]

The search's expansion (`planner.expand`) runs `actions.legal_moves` for every beam at every depth step. This
times exactly that, N_b = N_d = 10 on a drone grid: ten depth steps (a `lax.scan`) of `legal_moves` vmapped over
ten beams, against the cpu preset's sizes (20000 proxies + 4096 surface Gaussians drawn; a surface buffer of
16384 points as `obstacles`, `imagine.surface_obstacles`), on random points (the test's cost does not depend on
where they are). The two programs are timed in turns; the median of ``--rounds`` calls each is printed, with
their difference: what `ExploreConfig.surface_obstacles` adds to one planning step. One JAX device.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from magijax.actions import DronePose, drone_grid, empty_moves, legal_moves
from magijax.gaussians import Gaussians

SHAPE = (8, 8, 4, 5, 10)  # grid cells x, y, z, elevations, azimuths


def expansion(space, with_obstacles: bool, beams: int = 10, depth: int = 10):
    """A jitted ``f(g, obstacles, start [beams, 5]) -> valid moves counted`` over ``depth`` steps."""
    memory = jnp.asarray(empty_moves(256))
    mod = jnp.asarray(SHAPE, jnp.int32)

    def f(g, obstacles, start):
        def body(count, t):
            poses = DronePose(index=(start + t) % mod)
            _, ok = jax.vmap(lambda s: legal_moves(space, s, g, 0.65, memory, memory, None,
                                                   obstacles if with_obstacles else None))(poses)
            return count + jnp.sum(ok), None

        return jax.lax.scan(body, jnp.int32(0), jnp.arange(depth))[0]

    return jax.jit(f)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gaussians", type=int, default=24096, help="drawn Gaussians (proxies + surface Gaussians)")
    ap.add_argument("--obstacles", type=int, default=16384, help="obstacle points (the surface buffer)")
    ap.add_argument("--rounds", type=int, default=15)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    space = drone_grid([0.0, 0.0, 0.0], [60.0, 60.0, 30.0], SHAPE[:3])
    n = args.gaussians
    g = Gaussians(means=jnp.asarray(rng.uniform(0, 60, (n, 3)), jnp.float32), radii=jnp.full((n,), 0.3),
                  opacity=jnp.asarray(rng.random(n), jnp.float32), novelty=jnp.ones((n,)))
    obstacles = jnp.asarray(rng.uniform(0, 60, (args.obstacles, 3)), jnp.float32)
    start = jnp.asarray(np.stack([rng.integers(0, s, 10) for s in SHAPE], 1), jnp.int32)
    runs = {"without": expansion(space, False), "with": expansion(space, True)}
    for f in runs.values():
        jax.block_until_ready(f(g, obstacles, start))  # compile
    times = {k: [] for k in runs}
    load0 = os.getloadavg()[0]
    for _ in range(args.rounds):
        for k, f in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(g, obstacles, start))
            times[k].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    print(f"collision test of one search (N_b = N_d = 10, {n} Gaussians): without obstacles {med['without']:.1f} ms, "
          f"with {args.obstacles} obstacle points {med['with']:.1f} ms, +{med['with'] - med['without']:.1f} ms "
          f"(median of {args.rounds}; load {load0:.1f} -> {os.getloadavg()[0]:.1f})")
    return med


if __name__ == "__main__":
    main()
