"""Cluster benchmark: the Japanese classroom at the default settings, baked alternately by the local worker pool
and by a Dask LocalCluster with as many workers, on this machine. Prints each bake's time, photons and gathered
texels per second, the cluster's tasks, bytes and per-task overhead, how its time splits between the tasks'
work, the transfers and the client's reduction, and what that predicts for 16 and 64 workers; the last line is
JSON. Run with ``make bench-cluster``; the figures go to ``RESULTS.md`` by hand, as ``make bench``'s do.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time
from dataclasses import replace

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "benchmarks")]

from bench import classroom_scene  # noqa: E402
from photon_bake.engine.bake import bake  # noqa: E402
from photon_bake.engine.settings import BakeSettings  # noqa: E402
from photon_bake.engine.workers import default_worker_count  # noqa: E402

NETWORK_BYTES_PER_S = 117e6
"""What the prediction assumes a farm's network carries to and from the client: 1 Gbit/s Ethernet."""


def run(scene, settings: BakeSettings, label: str) -> dict:
    start = time.perf_counter()
    result = bake(scene, settings)
    seconds = time.perf_counter() - start
    stats = result.stats
    texels = stats.texels
    figures = {"label": label, "seconds": seconds, "passes": stats.seconds,
               "photons_per_s": stats.photons_per_second,
               "direct_texels_per_s": texels / stats.seconds["direct"],
               "final_texels_per_s": texels / stats.seconds["final"], "cluster": stats.cluster}
    passes = ", ".join(f"{name} {value:.1f}" for name, value in stats.seconds.items())
    print(f"{label:>8}: {seconds:6.1f} s ({passes}); photons {stats.photons_per_second / 1e6:.2f} M/s, "
          f"gathered texels {figures['direct_texels_per_s'] / 1e3:.0f} k/s direct, "
          f"{figures['final_texels_per_s'] / 1e3:.0f} k/s final", flush=True)
    return figures


def split(cluster_runs: list[dict], workers: int) -> dict:
    """The cluster's tasks and bytes per bake, its per-task overhead and where its time went (the mean of the
    runs): per kind of request the tasks, the bytes sent and received, the tasks' work, and the overhead: the
    wall clock × workers not spent in work, per task."""
    kinds = cluster_runs[0]["cluster"].keys()
    out = {}
    for kind in kinds:
        rows = [run_["cluster"][kind] for run_ in cluster_runs]
        mean = {name: sum(r[name] for r in rows) / len(rows) for name in rows[0]}
        mean["overhead_per_task_s"] = max(0.0, mean["seconds_total"] * workers - mean["work_s"]) / mean["tasks"]
        out[kind] = mean
    return out


def predict(local_s: float, passes: dict, kinds: dict, workers: int, count: int) -> float:
    """The bake's seconds on ``count`` workers of this machine's speed: the tasks' work spread over them, the
    client's reduction and the transfers at ``NETWORK_BYTES_PER_S`` (serial, at the client: every input once,
    which Dask then passes between workers, and every result), the per-task
    overhead spread like the work, and the parts of the bake that run in the client's machine alone (the
    rest of ``local_s``: unwrap planning, normalize, plan building)."""
    work = sum(k["work_s"] for k in kinds.values())
    serial = sum(k["reduce_s"] + (k["bytes_inputs"] + k["bytes_received"]) / NETWORK_BYTES_PER_S
                 for k in kinds.values())
    overhead = sum(k["overhead_per_task_s"] * k["tasks"] for k in kinds.values())
    in_tasks = sum(k["seconds_total"] for k in kinds.values())
    alone = max(0.0, local_s - in_tasks)
    return alone + serial + (work + overhead) / count


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=str(REPO.parent / "shared" / "scenes"))
    parser.add_argument("--repeats", type=int, default=2, help="bakes of each kind, alternated (default 2)")
    args = parser.parse_args(argv)
    scene = classroom_scene(args.scenes)
    if scene is None:
        return 1
    workers = default_worker_count()
    settings = BakeSettings(workers=workers)
    print(f"== Japanese classroom at the defaults: local pool against a LocalCluster, {workers} workers each",
          flush=True)
    runs = {"local": [], "cluster": []}
    for _ in range(args.repeats):
        runs["local"].append(run(scene, settings, "local"))
        runs["cluster"].append(run(scene, replace(settings, scheduler=f"local:{workers}"), "cluster"))
    local_s = sum(r["seconds"] for r in runs["local"]) / args.repeats
    cluster_s = sum(r["seconds"] for r in runs["cluster"]) / args.repeats
    kinds = split(runs["cluster"], workers)
    print(f"\ncluster ÷ local pool, whole bake: {cluster_s:.1f} ÷ {local_s:.1f} s = {cluster_s / local_s:.3f} "
          f"(target ≤ 1.10)")
    print(f"{'request':>8} {'tasks':>6} {'inputs MB':>10} {'received MB':>12} {'work s':>7} {'wall s':>7} "
          f"{'reduce s':>9} {'overhead/task ms':>17}")
    for kind, k in kinds.items():
        print(f"{kind:>8} {k['tasks']:6.0f} {k['bytes_inputs'] / 1e6:10.1f} {k['bytes_received'] / 1e6:12.1f} "
              f"{k['work_s']:7.1f} {k['seconds_total']:7.1f} {k['reduce_s']:9.2f} "
              f"{k['overhead_per_task_s'] * 1e3:17.1f}")
    received = sum(k["bytes_received"] for k in kinds.values())
    tasks = sum(k["tasks"] for k in kinds.values())
    print(f"per bake: {tasks:.0f} tasks, {received / 1e6:.0f} MB of results ({received / tasks / 1e6:.2f} MB per "
          f"task); inputs {sum(k['bytes_inputs'] for k in kinds.values()) / 1e6:.0f} MB, read from the shared job "
          f"folder here, sent once to a remote cluster")
    predictions = {n: predict(local_s, runs["local"][0]["passes"], kinds, workers, n) for n in (workers, 16, 64)}
    print("predicted bake on N workers of this speed, 1 Gbit/s to the client: "
          + ", ".join(f"{n}: {s:.0f} s" for n, s in predictions.items()))
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(json.dumps({"local_s": local_s, "cluster_s": cluster_s, "ratio": cluster_s / local_s, "kinds": kinds,
                      "predicted_s": predictions, "runs": runs}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
