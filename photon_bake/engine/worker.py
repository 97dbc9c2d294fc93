"""Entry point of a tracing worker process (no bpy): trace some batches of a saved ``TracePlan``.

Started by ``workers.start_worker`` as ``python -I -c <boot> <paths> plan.npz tally.npz photons batch,batch,...``.
Progress goes to stdout as one JSON object per line (``{"batch": i, "photons": n, "segments": s}``), the final
tally to ``tally.npz``; any failure ends the process with a non-zero exit code and a traceback on stderr.
"""

from __future__ import annotations

import json
import sys

from .tracer import FluxTally, PhotonTracer, TracePlan, batch_sizes


def main(argv: list[str]) -> int:
    plan_path, tally_path, photons, batches = argv
    plan = TracePlan.load(plan_path)
    tracer = PhotonTracer(plan)
    sizes = batch_sizes(int(photons), plan.rules.batch_photons)
    tally = FluxTally.empty(plan.texel_count)
    for batch in (int(b) for b in batches.split(",") if b):
        before = tally.segments
        tracer.trace_batch(batch, sizes[batch], tally)
        print(json.dumps({"batch": batch, "photons": sizes[batch], "segments": tally.segments - before}),
              flush=True)
    tally.save(tally_path)
    print(json.dumps({"done": True, "bpy_loaded": "bpy" in sys.modules}), flush=True)
    return 0
