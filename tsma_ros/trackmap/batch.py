"""`tsma batch`: many bags as tasks on dask.distributed, into the track map.

Each bag is one task: the worker replays it through the same pipeline as `tsma replay` and returns
its profile; the client, the only writer, ingests each result into the store as its task ends (one
transaction per pass), so a batch killed midway has lost no finished pass and a rerun adds none
twice (bags already in the track are not even submitted). A LocalCluster of ``workers`` processes
by default, an existing cluster with ``scheduler`` (tcp://HOST:PORT). A bag that fails is
reported with its error and the others go on.
"""

from __future__ import annotations

import sys
import tempfile
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from ..config import Config, load_config
from . import service
from .store import MapStore, content_hash


@dataclass
class BatchResult:
    """What a batch (or `tsma map ingest`) put into the map."""

    ingested: int = 0
    already: int = 0
    not_fused: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # warnings about passes that went in
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file, reason): a spool's segments left out

    def line(self, total: int, what: str = "batch", items: str = "bags") -> str:
        return (f"{what}: {total} {items}: {self.ingested} ingested ({self.not_fused} not fused), {self.already} "
                f"already in the map, {len(self.failed)} failed"
                + (f", {len(self.skipped)} segment{'s' if len(self.skipped) != 1 else ''} skipped"
                   if self.skipped else ""))


def bags_in(paths: list[str]) -> list[Path]:
    """Bags named or found: a bag folder (with its metadata.yaml) or a .mcap file is one bag; any
    other folder is searched one level down for them."""
    out: list[Path] = []
    for name in paths:
        p = Path(name)
        if p.is_file() and p.suffix == ".mcap":
            out.append(p)
        elif p.is_dir() and (p / "metadata.yaml").exists():
            out.append(p)
        elif p.is_dir():
            out += sorted(q for q in p.iterdir() if (q.is_dir() and (q / "metadata.yaml").exists())
                          or (q.is_file() and q.suffix == ".mcap"))
        else:
            raise FileNotFoundError(f"no bag at '{p}'")
    return out


def infer_bag(bag: str, cfg: Config, solver: str, seed: int, out_dir: str | None) -> dict:
    """The task: replay one bag (in a worker process) and return what the map needs, or its error
    as one line (so that no traceback of a bad bag reaches the worker's log)."""
    try:
        return _infer(bag, cfg, solver, seed, out_dir)
    except Exception as exc:
        return {"error": "".join(traceback.format_exception_only(type(exc), exc)).strip().replace("\n", " ")}


def _infer(bag: str, cfg: Config, solver: str, seed: int, out_dir: str | None) -> dict:
    import numba
    import numpy as np

    from ..replay import replay

    numba.set_num_threads(1)  # one worker per core: the kernel's own threads would oversubscribe
    with tempfile.TemporaryDirectory(prefix="tsma-batch-") as tmp:
        out = Path(out_dir) / Path(bag).name if out_dir else Path(tmp) / "out"
        if out.exists():
            import shutil

            shutil.rmtree(out)
        # the phases' level and support, as the train publishes them: the map solves both jointly
        # over every pass itself (a solve of each pass alone, trackmap/run_level.py and
        # run_support.py, would add 3-16 s per 75 m to every bag), and `map ingest` of the node's
        # spool stores the same
        summary = replay(bag, out, cfg.replace(geometry={"smoother": "phase"}, sleepers={"smoother": "phase"}),
                         seed=seed, solver=solver, progress=False)
        data = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
        return {"chainage": np.atleast_1d(data["chainage_m"]), "k": np.atleast_1d(data["stiffness_n_per_m"]),
                "sd": np.atleast_1d(data["stddev_n_per_m"]), "start_ns": summary.start_ns,
                "speed": summary.mean_speed, "line": summary.line(), "data": summary.pass_data}


def run(bags: list[str], map_db: str, track_id: str, vehicle_id: str = "", solver: str = "sleepers",
        workers: int = 2, scheduler: str | None = None, out_dir: str | None = None, config: str | None = None,
        seed: int = 0, progress: bool = True) -> tuple[BatchResult, int]:
    from distributed import Client, LocalCluster, as_completed

    cfg = load_config(config)
    paths = bags_in(bags)
    store = MapStore(map_db)
    res = BatchResult()
    todo = []
    for p in paths:
        h = content_hash(p)
        if store.has_pass(track_id, h):
            res.already += 1
        else:
            todo.append((p, h))
    if not todo:  # every bag is in the map already: no cluster to start
        store.close()
        return res, len(paths)
    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="30s")
    else:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        futures = {client.submit(infer_bag, str(p), cfg, solver, seed, out_dir, pure=False): (p, h) for p, h in todo}
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(futures), unit="bag", desc="batch")
        for fut in as_completed(futures):
            p, h = futures[fut]
            try:
                r = fut.result()
                if "error" in r:
                    raise RuntimeError(r["error"])
                pid, al = service.ingest(store, track_id, h, str(p), vehicle_id, r["start_ns"], r["speed"], solver,
                                         cfg, r["chainage"], r["k"], r["sd"], refresh=False, data=r["data"])
                if pid is None:
                    res.already += 1
                else:
                    res.ingested += 1
                    res.not_fused += 0 if al.ok else 1
            except Exception as exc:  # one bag's failure is recorded; the others go on
                msg = str(exc) if isinstance(exc, RuntimeError) else "".join(
                    traceback.format_exception_only(type(exc), exc)).strip().replace("\n", " ")
                res.failed.append((str(p), msg))
                print(f"tsma batch: {p}: failed: {msg}", file=sys.stderr)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        if res.ingested:
            service.refresh_alerts(store, track_id, cfg.track.sleeper_spacing)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        store.close()
    if out_dir and res.failed:
        service.write_csv(Path(out_dir) / "batch_failures.csv", ["bag", "error"], [list(f) for f in res.failed])
    return res, len(paths)
