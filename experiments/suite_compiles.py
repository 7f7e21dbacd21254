"""Where the test suite's time goes: XLA compiles per test, the op-by-op ones counted apart.

    PYTHONPATH=experiments python -m pytest -q -p suite_compiles      # the suite, each xdist worker appending
    python experiments/suite_compiles.py [OUT]                       # the table of what it wrote

A pytest plugin: a `jax.monitoring` listener sums the backend compile time of every test (the persistent
cache's hits compile nothing and count nothing) and counts compiles under 0.3 s apart: those are mostly
op-by-op (eager) runs, one compile per primitive and shape. Each worker appends one JSON line per test
(id, wall s, compiles, compile s, small compiles, small s) to ``$SUITE_COMPILES_OUT``
(default runs/suite_compiles.jsonl) at the end of its session. Numbers from this tool:
docs/notes/2026-12-18-suite-time.md.
"""

from __future__ import annotations

import collections
import json
import os
import sys
import time
from pathlib import Path

SMALL_S = 0.3
OUT = os.environ.get("SUITE_COMPILES_OUT", "runs/suite_compiles.jsonl")
_stats = {"n": 0, "t": 0.0, "small_n": 0, "small_t": 0.0}
_rows: list = []
_start: dict = {}


def _listen(event, duration, **_):
    if event == "/jax/core/compile/backend_compile_duration":
        _stats["n"] += 1
        _stats["t"] += duration
        if duration < SMALL_S:
            _stats["small_n"] += 1
            _stats["small_t"] += duration


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_listen)


def pytest_runtest_protocol(item, nextitem):  # noqa: ARG001 - pytest's hook signature
    _start[item.nodeid] = (dict(_stats), time.perf_counter())  # returns None: pytest runs the test as usual


def pytest_runtest_teardown(item, nextitem):  # noqa: ARG001
    before, t0 = _start.pop(item.nodeid)
    _rows.append([item.nodeid, time.perf_counter() - t0] + [_stats[k] - before[k] for k in ("n", "t", "small_n", "small_t")])


def pytest_sessionfinish(session):  # noqa: ARG001
    Path(OUT).parent.mkdir(parents=True, exist_ok=True)
    with open(OUT, "a") as f:
        for r in _rows:
            f.write(json.dumps(r) + "\n")


def main(path: str = OUT) -> None:
    rows = [json.loads(line) for line in open(path)]
    per_file = collections.defaultdict(lambda: [0.0, 0.0, 0.0])
    for r in rows:
        f = per_file[r[0].split("::")[0]]
        f[0], f[1], f[2] = f[0] + r[1], f[1] + r[3], f[2] + r[5]
    print(f"{len(rows)} tests: wall {sum(r[1] for r in rows):.0f} s, compiles {sum(r[3] for r in rows):.0f} s, "
          f"of which under {SMALL_S} s each {sum(r[5] for r in rows):.0f} s ({sum(r[4] for r in rows)} compiles)")
    print("| file | wall s | compile s | small compiles s |\n|---|---|---|---|")
    for name, (w, c, s) in sorted(per_file.items(), key=lambda kv: -kv[1][0]):
        print(f"| {name} | {w:.1f} | {c:.1f} | {s:.1f} |")
    print("\n| test (by small compiles) | wall s | small compiles | their s |\n|---|---|---|---|")
    for r in sorted(rows, key=lambda r: -r[5])[:15]:
        print(f"| {r[0]} | {r[1]:.1f} | {r[4]} | {r[5]:.1f} |")


if __name__ == "__main__":
    main(*sys.argv[1:])
