"""Gallery stores side by side (SQLite, PostgreSQL) and batch enrollment throughput; prints JSON.

    python3 benchmarks/bench_gallery.py                         # everything below
    python3 benchmarks/bench_gallery.py --skip-batch --enrolled 10000
    python3 benchmarks/bench_gallery.py --skip-stores --batch-scans 8 --processes 1,2

Stores (``stores``): a gallery of `--enrolled` people is filled with synthetic signatures (a
128-float 'code' per person, drawn from a normal distribution: storage timing does not depend on
the values; the fill itself is one bulk transaction and is not timed). Then, per store:
- ``enroll_ms``: one more person with a full template (the 128-float code, a 3,600-float
  ICP signature like rigid-upper's, and a 2,500-vertex crop), each its own durable transaction;
- ``identify_read_ms``: reading every 'code' signature as one (N, 128) float32 matrix
  (`Gallery.signature_matrix`), and ``identify_ms`` that plus an exact nearest-neighbour
  search in numpy (what a code shortlist costs before any re-ranking);
- ``two_stations``: two processes, each enrolling and identifying `--station-ops` times at
  once; their per-operation medians, the wall time, and whether every enrollment is there.
The PostgreSQL server is `$FACESCAN_TEST_POSTGRES` or a throwaway cluster
(`scripts/postgres_cluster.py`, fsync on, unix socket); SQLite is a file in a temporary folder.

Batch (``batch``): `--batch-scans` neutral scans of the standard dataset enrolled by
`facescan.station.batch.enroll_batch` with the ``facescan enroll`` defaults (r3, 2,500 points,
the method's best matcher), in-process and with a pool of 2, and on a Dask LocalCluster of 1
and 2 workers; ``resume``: a 2-process batch killed when half its scans are enrolled, then
restarted (what it skipped, what it redid, its time, and whether its templates equal the
in-process batch's).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
import uuid
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from defaults import ROOT, require_dataset, standard_dataset  # noqa: E402

from facescan.recognition.canonical import Signature  # noqa: E402
from facescan.recognition.gallery import Gallery, StoredCrop  # noqa: E402

CODE_DIM = 128
ICP_FLOATS = 3600  # rigid-upper: 600 points and their normals


def median_ms(samples: list[float]) -> float:
    return 1000.0 * statistics.median(samples)


def p95_ms(samples: list[float]) -> float:
    return 1000.0 * float(np.percentile(samples, 95))


def synthetic_template(rng, k: int):
    """A full template's worth of bytes: code, ICP-like signature, a crop of 2,500 vertices."""
    vertices = rng.normal(0, 30, (2500, 3))
    faces = rng.integers(0, 2500, (4900, 3))
    return ([Signature("code", rng.normal(size=CODE_DIM)), Signature("rigid-upper", rng.normal(size=ICP_FLOATS))],
            StoredCrop(vertices=vertices, faces=faces, landmarks={"nose_tip": 0, "sellion": 1}))


def fill(location, count: int, seed: int = 0) -> None:
    """`count` people with a synthetic code each, in one transaction (setup, not timed)."""
    rng = np.random.default_rng(seed)
    codes = rng.normal(size=(count, CODE_DIM))
    with Gallery.open(location, create=True, station="filler") as g:
        store = g._store
        with store.transaction():
            for i in range(count):
                subject = store.insert_subject(f"person{i:07d}", 0.0, "{}")
                store.insert_signatures(subject, [Signature("code", codes[i])])


def time_store(location, enrolled: int, repeats: int) -> dict:
    fill(location, enrolled)
    rng = np.random.default_rng(1)
    enroll, read, identify = [], [], []
    with Gallery.open(location, station="bench") as g:
        for k in range(repeats):
            signatures, crop = synthetic_template(rng, k)
            start = time.perf_counter()
            g.enroll(f"new{k:05d}", signatures, crop=crop)
            enroll.append(time.perf_counter() - start)
        probe = rng.normal(size=CODE_DIM).astype(np.float32)
        for _ in range(repeats):
            start = time.perf_counter()
            names, matrix = g.signature_matrix("code")
            read.append(time.perf_counter() - start)
            best = int(np.argmin(((matrix - probe) ** 2).sum(1)))
            identify.append(time.perf_counter() - start)
        assert len(names) == enrolled + repeats and names[best]
        objects_start = time.perf_counter()
        g.signatures("code")
        objects = time.perf_counter() - objects_start
    return dict(enrolled=enrolled, enroll_ms=median_ms(enroll), enroll_p95_ms=p95_ms(enroll),
                identify_read_ms=median_ms(read), identify_ms=median_ms(identify),
                signature_objects_ms=1000.0 * objects)


STATION = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    sys.path.insert(0, sys.argv[4])
    from bench_gallery import synthetic_template
    from facescan.recognition.gallery import Gallery
    location, station, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
    rng = np.random.default_rng(abs(hash(station)) % 1000)
    enroll, identify = [], []
    with Gallery.open(location, station=station, busy_timeout=60) as g:
        for k in range(count):
            signatures, crop = synthetic_template(rng, k)
            start = time.perf_counter()
            g.enroll(f"{station}-{k:04d}", signatures, crop=crop)
            enroll.append(time.perf_counter() - start)
            start = time.perf_counter()
            names, matrix = g.signature_matrix("code")
            int(np.argmin(((matrix - matrix[-1]) ** 2).sum(1)))
            identify.append(time.perf_counter() - start)
    print(json.dumps(dict(enroll=enroll, identify=identify)))
""")


def time_two_stations(location, count: int) -> dict:
    with Gallery.open(location) as g:
        before = len(g)
    start = time.perf_counter()
    processes = [subprocess.Popen([sys.executable, "-c", STATION, str(location), f"station{k}", str(count),
                                   str(Path(__file__).resolve().parent)], stdout=subprocess.PIPE, text=True)
                 for k in (1, 2)]
    outputs = [json.loads(p.communicate(timeout=1800)[0]) for p in processes]
    wall = time.perf_counter() - start
    with Gallery.open(location) as g:
        after = len(g)
    enroll = [t for o in outputs for t in o["enroll"]]
    identify = [t for o in outputs for t in o["identify"]]
    return dict(operations_per_station=count, wall_s=wall, enroll_ms=median_ms(enroll), enroll_p95_ms=p95_ms(enroll),
                identify_ms=median_ms(identify), identify_p95_ms=p95_ms(identify),
                all_enrollments_kept=after == before + 2 * count)


def postgres_server():
    """(DSN, cluster or None): $FACESCAN_TEST_POSTGRES, else a throwaway cluster with fsync on."""
    if os.environ.get("FACESCAN_TEST_POSTGRES"):
        return os.environ["FACESCAN_TEST_POSTGRES"], None
    spec = importlib.util.spec_from_file_location("postgres_cluster", ROOT / "scripts" / "postgres_cluster.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    cluster = module.ThrowawayCluster(fsync=True)
    return cluster.start(), cluster


def new_database(server: str) -> str:
    import urllib.parse

    import psycopg
    name = f"bench_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(server, autocommit=True) as connection:
        connection.execute(f'CREATE DATABASE "{name}"')
    return urllib.parse.urlunsplit(urllib.parse.urlsplit(server)._replace(path="/" + name))


def bench_stores(enrolled: int, repeats: int, station_ops: int) -> dict:
    results = {}
    server, cluster = postgres_server()
    try:
        with tempfile.TemporaryDirectory(prefix="bench-gallery-") as tmp:
            locations = {"sqlite": Path(tmp) / "g.sqlite", "postgresql": new_database(server)}
            for store, location in locations.items():
                print(f"{store}: {enrolled} enrolled ...", file=sys.stderr)
                results[store] = time_store(location, enrolled, repeats)
                results[store]["two_stations"] = time_two_stations(location, station_ops)
    finally:
        if cluster is not None:
            cluster.stop()
    return results


# ----------------------------------------------------------------------------- batch
KILLABLE = textwrap.dedent("""
    import sys
    from facescan.station.batch import enroll_batch
    enroll_batch(sys.argv[1], sys.argv[2], processes=2, progress=False)
""")


def batch_manifest(dataset: Path, count: int, folder: Path) -> Path:
    manifest = json.loads((dataset / "manifest.json").read_text())
    neutral = [s for s in manifest["scans"] if s["expression"] == "neutral"][:count]
    path = folder / "batch.json"
    path.write_text(json.dumps({"scans": [{"file": str(dataset / s["file"]), "name": f"subject{s['subject']}"}
                                          for s in neutral]}))
    return path


def templates(location) -> dict:
    with Gallery.open(location) as g:
        return {n: {m: [s.values.tolist() for s in v] for m, v in g.get(n).signatures.items()} for n in g.names()}


def bench_batch(dataset: Path, count: int, process_counts: list[int]) -> dict:
    from facescan.station.batch import enroll_batch
    runs, reference = [], None
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        manifest = batch_manifest(dataset, count, Path(tmp))
        engines = [(p, None) for p in process_counts] + [(p, "local") for p in process_counts]
        for processes, scheduler in engines:
            gallery = Path(tmp) / f"g-{processes}-{scheduler}.sqlite"
            print(f"batch: {count} scans, {processes} workers, {scheduler or 'processes'} ...", file=sys.stderr)
            result = enroll_batch(manifest, gallery, processes=processes, scheduler=scheduler, progress=False)
            same = None
            if reference is None:
                reference = templates(gallery)
            else:
                same = templates(gallery) == reference
            runs.append(dict(engine=result["engine"], workers=result["workers"], scans=result["scans"],
                             enrolled=result["enrolled"], failed=len(result["failed"]), seconds=result["seconds"],
                             scans_per_second=result["scans_per_second"], same_templates_as_first=same))
        resume = bench_resume(manifest, Path(tmp) / "resumed.sqlite", count, reference)
    return dict(runs=runs, resume=resume)


def bench_resume(manifest: Path, gallery: Path, count: int, reference: dict) -> dict:
    from facescan.station.batch import enroll_batch
    start = time.perf_counter()
    batch = subprocess.Popen([sys.executable, "-c", KILLABLE, str(manifest), str(gallery)])
    at_kill = 0
    while batch.poll() is None and time.perf_counter() - start < 1800:
        if gallery.exists():
            with Gallery.open(gallery) as g:
                at_kill = len(g)
            if at_kill >= count // 2:
                os.kill(batch.pid, signal.SIGKILL)
                break
        time.sleep(0.05)
    batch.wait()
    killed_after = time.perf_counter() - start
    result = enroll_batch(manifest, gallery, processes=2, progress=False)
    return dict(scans=count, enrolled_when_killed=at_kill, killed_after_s=killed_after,
                killed=batch.returncode == -signal.SIGKILL, skipped_on_restart=result["skipped"],
                enrolled_on_restart=result["enrolled"], restart_seconds=result["seconds"],
                same_templates_as_uninterrupted=templates(gallery) == reference)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--enrolled", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=30, help="timed enrollments and reads per store")
    parser.add_argument("--station-ops", type=int, default=20, help="enroll + identify pairs per concurrent station")
    parser.add_argument("--dataset", default=None, help="dataset folder (default: the standard db30)")
    parser.add_argument("--batch-scans", type=int, default=8)
    parser.add_argument("--processes", default="1,2", help="worker counts to time, comma-separated")
    parser.add_argument("--skip-stores", action="store_true")
    parser.add_argument("--skip-batch", action="store_true")
    args = parser.parse_args()
    out = dict(load_average_at_start=os.getloadavg()[0], cpus=os.cpu_count(),
               synthetic_signatures="normal(0, 1) codes of 128 floats; storage timing does not depend on values")
    if not args.skip_stores:
        out["stores"] = bench_stores(args.enrolled, args.repeats, args.station_ops)
    if not args.skip_batch:
        dataset = require_dataset(args.dataset or standard_dataset())
        out["batch"] = bench_batch(dataset, args.batch_scans, [int(p) for p in args.processes.split(",")])
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
