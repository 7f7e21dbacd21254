"""Grids of episodes: batches of `explore_batch` run in local processes (default) or as Ray tasks, one result
file per finished episode, resumable.

    from magijax.grid import run_grid
    specs = [dict(scene=s, policy="magician", seed=k, start=k, n_beams=nb, horizon=nd)
             for s in ("castle_60m", "bullring_arena") for k in range(3) for nb in (1, 5, 10) for nd in (1, 5, 10)]
    records = run_grid(specs, "runs/ablation", steps=100, preset="cpu")            # local processes
    records = run_grid(specs, "runs/ablation", steps=100, ray="auto")              # a Ray cluster

Each spec is an `explore_batch` spec with a scene *name or path* (JSON-able, so it can travel to another
machine). The grid resolves every spec (`explore.episode_config`) and gives it a fingerprint: the SHA-256
of everything that decides the episode (``decided``: scene name and mesh file digest, policy, seed, start,
steps, the full resolved config, the learned checkpoint's weights digest, and the code version, `code_version`:
the package version and a digest of its source). Its result is
``OUT/episodes/<scene>/<policy>_seed<S>_start<K>_<fingerprint[:12]>.json``: the episode's metrics.json plus
``fingerprint``, ``decided`` and ``spec``, written to a temporary name and renamed, so a killed grid never
leaves half a file. A rerun of the same grid skips exactly the episodes whose fingerprint has a file and
runs the others, and says why they run (`rerun_reasons`: new, or the same episode made by another code
version, checkpoint or mesh file); a grid with other settings or code has other fingerprints, so it never
mistakes old results for its own. (Every edit of the package reruns every episode: a table is made by one
code version.)

Pending episodes are sorted so that episodes that share a compiled step are together (`explore.batch_key`), then cut
into batches of at most ``batch_size``; each batch is one `explore_batch` call (one lockstep batch, one
device call per step) in a worker:

- local (default): ``workers`` processes of a `concurrent.futures.ProcessPoolExecutor` (spawned; with
  ``pin=True`` each is pinned to its own CPU core with single-threaded XLA). The workers live for the whole
  grid, so a program compiled for one batch serves the next batches of the same shape.
- Ray (``ray="auto"`` for a running cluster, an address, or "local" to start one here; the ``[cluster]``
  extra): every batch is a Ray task (`ray.remote`, ``num_cpus=cpus_per_task``) and the results come back
  to this process, which writes them. Workers on other machines need magijax, its checkpoint and the scenes
  (bundled names, or the same paths / ``$MAGIJAX_SCENES``).

A failed batch is reported and the others go on (the grid then ends with an error naming how many
failed; a rerun retries them). Ctrl-C stops the grid: batches not started are cancelled, batches in flight
are stopped and their work is lost, finished episodes stay on disk. One driver per output folder: a
second driver on a folder in use is refused (a lock on ``OUT/.lock``). Each record carries ``devices``, the JAX device
count it ran with; the fingerprint leaves it out, so a resume on a machine with another core count keeps
the episodes done before.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import multiprocessing
import os
import sys
from pathlib import Path

from .version import code_version

RESULTS = "episodes"


class GridError(RuntimeError):
    """Some batches of a grid failed (the finished episodes are kept)."""


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# what may change under an episode that is otherwise the same (its reason to rerun), by key of ``decided``
_PROVENANCE = {"code": "code version", "checkpoint_sha256": "checkpoint", "scene_file": "scene file"}


def _scene_identity(scene: str, cache: dict) -> dict:
    """Name and mesh digest of a scene given by name or path (digest of its file and settings JSON)."""
    if scene not in cache:
        from .scene import load_scene

        s = load_scene(scene)
        digest = None
        if s.path is not None:
            from .scene import settings_file

            path = Path(s.path)
            digest = _file_digest(path)
            side = settings_file(path)  # the settings file load_scene read, whichever layout
            if side is not None:
                digest = hashlib.sha256((digest + _file_digest(side)).encode()).hexdigest()
        cache[scene] = {"name": s.name, "mesh_sha256": digest, "starts": len(s.start_indices)}
    return cache[scene]


def resolve_jobs(specs: list[dict], steps: int, preset: str = "cpu", rules: str | None = None) -> list[dict]:
    """The grid's episodes, each a JSON-able job: ``spec`` (what `explore_batch` runs), ``config`` (the
    resolved `ExploreConfig` as a dict), ``fingerprint`` and ``name`` (its result file, relative)."""
    from .explore import episode_config
    from .occupancy.backends import default_checkpoint
    from .occupancy.model import read_checkpoint_info
    from .policies import check_policy

    scenes: dict = {}
    weights = None
    jobs = []
    for spec in specs:
        if not isinstance(spec.get("scene", "castle_60m"), (str, os.PathLike)):
            raise ValueError("grid specs name their scene (a bundled name or a mesh path), so that a worker can load it")
        spec = {"scene": str(spec.get("scene", "castle_60m")), "policy": check_policy(spec.get("policy", "magician")),
                "seed": int(spec.get("seed", 0)), **{k: v for k, v in spec.items() if k not in ("scene", "policy", "seed")}}
        if "config" in spec:
            raise ValueError("grid specs give settings as fields (n_beams=, ...) and preset= / rules=, not config=")
        spec.setdefault("preset", preset)
        if rules is not None:
            spec.setdefault("rules", rules)
        cfg, _ = episode_config(spec)
        ident = dict(_scene_identity(spec["scene"], scenes))
        if spec.get("start") is None:  # explore's default, explicit: the same episode has one name
            spec["start"] = spec["seed"] % ident.pop("starts")
        else:
            ident.pop("starts")
        checkpoint = None
        if cfg.occupancy == "learned":
            weights = weights or read_checkpoint_info(default_checkpoint())["weights_sha256"]
            checkpoint = weights
        decided = {"scene": ident["name"], "scene_file": ident["mesh_sha256"], "policy": spec["policy"],
                   "seed": spec["seed"], "start": spec["start"], "steps": int(steps), "config": cfg.to_dict(),
                   "checkpoint_sha256": checkpoint, "code": code_version()}
        fp = hashlib.sha256(json.dumps(decided, sort_keys=True).encode()).hexdigest()
        name = f"{ident['name']}/{spec['policy']}_seed{spec['seed']}_start{spec['start']}_{fp[:12]}.json"
        jobs.append({"spec": spec, "config": cfg.to_dict(), "fingerprint": fp, "name": name, "steps": int(steps),
                     "decided": decided})
    return jobs


def make_batches(jobs: list[dict], batch_size: int) -> list[list[dict]]:
    """Pending jobs in batches of at most ``batch_size``, each of one `explore.batch_key` (order kept within
    a key)."""
    from .explore import batch_key

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    by_key: dict = {}
    for j in jobs:
        by_key.setdefault(batch_key(j["spec"]["policy"], j["config"]), []).append(j)
    return [group[i:i + batch_size] for group in by_key.values() for i in range(0, len(group), batch_size)]


def run_batch(jobs: list[dict], host_devices: int | None = None, max_sizes: tuple[int, int] | None = None) -> list[dict]:
    """The unit of work of a grid (a local process's task or a Ray task): one `explore_batch` of the jobs;
    returns each episode's record (metrics.json content, ``fingerprint``, ``spec``). ``host_devices``: split
    the CPU into that many devices first (`config.use_host_devices`; no effect once JAX has started).
    ``max_sizes``: `explore_batch`'s static (N_b, N_d) floors."""
    if host_devices:  # a Ray task: its worker process may not have started JAX yet
        from .config import enable_compilation_cache, use_host_devices

        env = os.environ.get("MAGIJAX_HOST_DEVICES")
        use_host_devices(int(env) if env else host_devices, replace=True)
        enable_compilation_cache()
    from .explore import explore_batch

    steps = {j["steps"] for j in jobs}
    if len(steps) != 1:
        raise ValueError(f"a batch runs one number of steps, got {sorted(steps)}")
    eps = explore_batch([j["spec"] for j in jobs], steps=steps.pop(), max_sizes=max_sizes)
    out = []
    for j, ep in zip(jobs, eps):
        if ep.config != j["config"]:
            raise RuntimeError(f"episode {j['name']} ran with another config than the grid resolved")
        rec = ep.metrics()
        rec.update(fingerprint=j["fingerprint"], decided=j["decided"], spec=j["spec"], load_avg=os.getloadavg()[0])
        out.append(rec)
    return out


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_records(out: str | os.PathLike, jobs: list[dict]) -> list[dict | None]:
    """The finished records of ``jobs`` in ``out`` (None where not finished)."""
    root = Path(out) / RESULTS
    recs = []
    for j in jobs:
        f = root / j["name"]
        rec = None
        if f.is_file():
            try:
                rec = json.loads(f.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError):
                print(f"{f}: damaged result file, the episode runs again", file=sys.stderr)
                f.unlink()
        if rec is not None and rec.get("fingerprint") != j["fingerprint"]:
            raise ValueError(f"{f} holds another episode (fingerprint {rec.get('fingerprint')}); remove it")
        recs.append(rec)
    return recs


def _init_worker(counter, pin: bool, workers: int) -> None:
    """Pool initializer (before JAX starts): pinned, this worker gets its own core and single-threaded XLA;
    else its share of the cores as host devices (`config.use_host_devices`). Ctrl-C is the driver's."""
    import signal

    from .config import enable_compilation_cache, use_host_devices

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with counter.get_lock():
        i = counter.value
        counter.value += 1
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count()))
    if pin and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cores[i % len(cores)]})
        use_host_devices(1, replace=True)
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
                                   " intra_op_parallelism_threads=1").strip()
    else:  # the parent's count (the CLI sets one per core) is not this worker's share
        use_host_devices(None if os.environ.get("MAGIJAX_HOST_DEVICES") else max(1, len(cores) // workers),
                         replace=True)
    enable_compilation_cache()


def _local_results(batches, workers: int, pin: bool, max_sizes=None):
    """Yield each batch's records as it finishes, from ``workers`` spawned processes."""
    ctx = multiprocessing.get_context("spawn")
    counter = ctx.Value("i", 0)
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                  initargs=(counter, pin, workers))
    complete = False
    try:
        futures = {pool.submit(run_batch, b, None, max_sizes): b for b in batches}
        for f in cf.as_completed(futures):
            err = f.exception()
            yield futures[f], (err if err is not None else f.result())
        complete = True
    finally:
        # interrupted: do not wait for the batches in flight (the executor offers no public way to stop them)
        procs = [] if complete else list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=complete, cancel_futures=True)
        for p in procs:
            p.terminate()


def _ray_results(batches, address: str, cpus_per_task: float, max_sizes=None):
    """Yield each batch's records as its Ray task finishes."""
    try:
        import ray
    except ImportError:
        raise ValueError("ray is not installed; pip install -e '.[cluster]' (or run without --ray)") from None
    if not ray.is_initialized():
        ray.init(address=None if address == "local" else address, log_to_driver=False)
    task = ray.remote(num_cpus=cpus_per_task)(run_batch)
    batch_of = {task.remote(b, max(1, int(cpus_per_task)), max_sizes): i for i, b in enumerate(batches)}
    refs = list(batch_of)
    try:
        while refs:
            done, refs = ray.wait(refs, num_returns=1)
            try:
                out = ray.get(done[0])
            except Exception as e:  # a failed task (RayTaskError, a lost worker): the others go on
                out = e
            yield batches[batch_of[done[0]]], out
    finally:
        for r in refs:
            ray.cancel(r, force=True)


def _flat(decided: dict) -> dict:
    """``decided`` with its config fields as ``config.<field>`` keys."""
    out = {k: v for k, v in decided.items() if k != "config"}
    out.update({f"config.{k}": v for k, v in (decided.get("config") or {}).items()})
    return out


def rerun_reasons(out: str | os.PathLike, todo: list[dict]) -> dict[str, int]:
    """Why the pending jobs run, counted by reason. For each, the results in ``out`` of the same scene,
    policy, seed and start (its file-name prefix) are compared with it: none, "new"; the nearest (fewest
    differing keys of ``decided``) differs only in provenance, "changed code version" / "checkpoint" /
    "scene file"; else "other steps / settings than <keys>" (a new cell beside others, or a resume with
    other settings); results written before ``decided`` was recorded, "older result without its
    settings"."""
    root = Path(out) / RESULTS
    reasons: dict[str, int] = {}
    seen: dict = {}  # file -> its decided (each file read once)

    def decided_of(f):
        if f not in seen:
            try:
                seen[f] = json.loads(f.read_text()).get("decided")
            except (OSError, json.JSONDecodeError, UnicodeDecodeError, AttributeError):
                seen[f] = False
        return seen[f]

    for j in todo:
        name = Path(j["name"])
        prefix = name.name.rsplit("_", 1)[0] + "_"
        near = None
        legacy = False
        for f in sorted((root / name.parent).glob(prefix + "*.json")) if (root / name.parent).is_dir() else ():
            decided = decided_of(f)
            if decided is False:
                continue
            if not isinstance(decided, dict):
                legacy = True
                continue
            a, b = _flat(decided), _flat(j["decided"])
            diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            if near is None or len(diff) < len(near):
                near = diff
        if near is None:
            why = "older result without its settings" if legacy else "new"
        elif set(near) <= set(_PROVENANCE):
            why = "changed " + " and ".join(_PROVENANCE[k] for k in _PROVENANCE if k in near)
        else:
            keys = [k for k in near if k not in _PROVENANCE]
            why = "other " + ", ".join(keys[:3]) + (" ..." if len(keys) > 3 else "") + " than a result there"
        reasons[why] = reasons.get(why, 0) + 1
    return reasons


def run_grid(specs: list[dict], out: str | os.PathLike, *, steps: int = 100, preset: str = "cpu",
             rules: str | None = None, batch_size: int = 8, workers: int = 1, pin: bool = False,
             ray: str | None = None, cpus_per_task: float = 1.0, progress: bool = True,
             max_sizes: tuple[int, int] | None = None) -> list[dict]:
    """Run every episode of ``specs`` not yet in ``out`` and return all their records, in spec order.

    ``batch_size``: episodes per lockstep batch.  ``workers``: local processes (``pin``: one core each,
    single-threaded XLA).  ``ray``: run the batches as Ray tasks instead ("auto", an address, or "local").
    ``max_sizes``: (N_b, N_d) floors of every beam-search batch's static search sizes (`explore_batch`), so
    that the batches of a grid over N_b / N_d compile one program whatever their mix.
    """
    jobs = resolve_jobs(specs, steps, preset, rules)
    names = [j["name"] for j in jobs]
    if len(set(names)) != len(names):
        raise ValueError("the grid lists the same episode twice")
    root = Path(out) / RESULTS
    root.mkdir(parents=True, exist_ok=True)
    with _driver_lock(Path(out)):
        return _run_locked(jobs, out, root, batch_size, workers, pin, ray, cpus_per_task, progress, max_sizes)


def _driver_lock(out: Path):
    """An exclusive lock on ``out/.lock`` for this driver (refused with a ValueError while another holds it)."""
    import contextlib
    import fcntl

    @contextlib.contextmanager
    def held():
        with open(out / ".lock", "a+") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                raise ValueError(f"another grid driver (pid {f.read().strip() or '?'}) is running on {out}; "
                                 "wait for it or use another --out") from None
            f.seek(0)
            f.truncate()
            f.write(str(os.getpid()))
            f.flush()
            yield

    return held()


def _run_locked(jobs, out, root, batch_size, workers, pin, ray, cpus_per_task, progress, max_sizes):
    done = load_records(out, jobs)
    todo = [j for j, r in zip(jobs, done) if r is None]
    batches = make_batches(todo, batch_size)
    where = f"Ray ({ray})" if ray else f"{workers} local process{'es' if workers > 1 else ''}"
    why = rerun_reasons(out, todo)
    said = "" if set(why) <= {"new"} else " (" + ", ".join(f"{n} {r}" for r, n in sorted(why.items())) + ")"
    print(f"{len(jobs) - len(todo)} of {len(jobs)} episodes done; {len(todo)} to run{said} in {len(batches)} "
          f"batches on {where}; results in {root}/", flush=True)
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="episodes", unit="ep")
    finished = 0
    results = (_ray_results(batches, ray, cpus_per_task, max_sizes) if ray
               else _local_results(batches, workers, pin, max_sizes))
    by_fp = {j["fingerprint"]: j for j in todo}
    failed = []
    try:
        for batch, recs in results:
            if isinstance(recs, BaseException):
                failed.append(batch)
                print(f"\na batch of {len(batch)} episodes failed ({type(recs).__name__}: {recs}); the other "
                      f"batches go on", file=sys.stderr, flush=True)
                continue
            for rec in recs:
                write_atomic(root / by_fp[rec["fingerprint"]]["name"], json.dumps(rec))
                finished += 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(last=f"{rec['scene']} {rec['policy']} AUC {rec['auc']:.3f}")
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        print(f"\ninterrupted: {len(jobs) - len(todo) + finished} of {len(jobs)} episodes finished and kept in "
              f"{root}/; rerun the same command to resume", file=sys.stderr, flush=True)
        raise
    finally:
        results.close()
    if bar is not None:
        bar.close()
    if failed:
        raise GridError(f"{len(failed)} of {len(batches)} batches failed ({sum(map(len, failed))} episodes; "
                           f"messages above); finished episodes are kept in {root}/, rerun to retry the others")
    return load_records(out, jobs)


def positive_int(text: str) -> int:
    """argparse type: an int >= 1."""
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {v}")
    return v


def index_list(text: str) -> list[int]:
    """argparse type: comma-separated distinct ints >= 0 (start indices)."""
    import argparse

    try:
        out = [int(k) for k in text.split(",") if k.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers >= 0, got {text!r}") from None
    if not out or min(out) < 0 or len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"expected distinct comma-separated integers >= 0, got {text!r}")
    return out


def script_main(main) -> None:
    """Run an experiment script's ``main``: bad input (ValueError, FileNotFoundError) ends with one line and
    exit code 2, Ctrl-C with one line and 130."""
    try:
        main()
    except (ValueError, FileNotFoundError) as e:
        print(f"{Path(sys.argv[0]).name}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        print(f"{Path(sys.argv[0]).name}: interrupted", file=sys.stderr)
        raise SystemExit(130) from None


def add_grid_arguments(parser) -> None:
    """The grid flags of the experiment scripts and ``magijax grid``: --batch-size, --workers, --pin, --ray,
    --cpus-per-task."""
    g = parser.add_argument_group("grid (magijax.grid)")
    g.add_argument("--batch-size", type=positive_int, default=8, help="episodes per lockstep batch (default 8)")
    g.add_argument("--workers", type=positive_int, default=1, help="local worker processes (default 1)")
    g.add_argument("--pin", action="store_true", help="pin each local worker to one core, single-threaded XLA")
    g.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run batches as Ray tasks: auto (a running cluster), an address, or local")
    g.add_argument("--cpus-per-task", type=float, default=1.0, help="Ray CPUs reserved per batch (default 1)")


def run_grid_from(args, specs: list[dict], max_sizes: tuple[int, int] | None = None) -> list[dict]:
    """`run_grid` with the flags of `add_grid_arguments` (and --out, --steps, --preset); Ctrl-C exits 130, failed
    batches 1. Bad input raises ValueError before any scene loads (the CLI's `main` and `script_main` print it
    as one line; --workers and --batch-size are checked by their argparse types)."""
    from .report import check_out

    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    check_out(args.out, staged=False)
    try:
        return run_grid(specs, args.out, steps=args.steps, preset=args.preset, batch_size=args.batch_size,
                        workers=args.workers, pin=args.pin, ray=args.ray, cpus_per_task=args.cpus_per_task,
                        max_sizes=max_sizes)
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    except GridError as e:
        print(f"magijax: error: {e}", file=sys.stderr)
        raise SystemExit(1) from None
