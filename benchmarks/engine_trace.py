"""Where a steady whole fit's time goes on a device, from JAX's profiler trace (issue 13): per compiled
program its wall time, its kernels (count, and the device's busy time within it), and per XLA while loop
inside the engine program its iterations and kernels; the host's Python functions with the most time.

    PYTHONPATH=. python benchmarks/engine_trace.py --sizes 512,2048           # trace and summarize
    PYTHONPATH=. python benchmarks/engine_trace.py --summarize TRACE.json.gz  # summarize a trace kept earlier

The scene and the whole fit are `benchmarks/engine.py`'s (one directional light + ambient, Phong, n free,
1% read noise; rasterize + `build_problem` + `fit_batch` of one). Per size: warm-up fits, then ``--repeats``
steady fits under ``jax.profiler.trace(create_perfetto_trace=True)``; the trace (Chrome-trace JSON) is kept
as ``--out``/trace_<size>.json.gz and summarized for the last fit. On a GPU the kernels are the device
stream's events. For accelerators: XLA:CPU's traces name no modules (the CPU's per-part times are
`benchmarks/engine_profile.py`'s). Measures; asserts nothing.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

ENGINE_PROGRAM = "_fit_program_of_one"
_WHILE = re.compile(r"while\.\d+$")


def _events(path: Path):
    """The trace's complete events, each with its process and thread name."""
    with gzip.open(path) as handle:
        data = json.load(handle)
    events = data["traceEvents"] if isinstance(data, dict) else data
    names = {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") in ("process_name", "thread_name"):
            key = (e["pid"], e.get("tid") if e["name"] == "thread_name" else None)
            names[key] = e["args"]["name"]
    complete = []
    for e in events:
        if e.get("ph") == "X":
            e["process"] = names.get((e["pid"], None), str(e["pid"]))
            e["thread"] = names.get((e["pid"], e["tid"]), str(e["tid"]))
            complete.append(e)
    return complete


def _family(name: str) -> str:
    """A kernel's name without arguments and numeric suffix (``loop_add_fusion.3`` -> ``loop_add_fusion``)."""
    return re.sub(r"[._]\d+$", "", re.sub(r"\(.*", "", name))[:60]


def summarize(path: Path, log) -> dict:
    """Print the summary of one trace (module docstring); returns the engine program's figures."""
    events = _events(path)
    kernels = [e for e in events if e["process"].startswith("/device:")]  # the device streams' events
    modules = sorted((e for e in events if "XLA" in e["name"] and "module" in e["name"]),
                     key=lambda e: e["ts"])
    if not modules:
        # XLA:CPU's traces name no modules and run programs asynchronously to the host's calls: the per-part
        # times on the CPU are `benchmarks/engine_profile.py`'s
        raise SystemExit(f"{path}: no XLA module events: a trace of the CPU backend, or not taken around a "
                         "fit; this summary is for accelerators (on the CPU: benchmarks/engine_profile.py)")
    engine = [m for m in modules if ENGINE_PROGRAM in m["name"]]
    last = engine[-1] if engine else modules[-1]
    # the programs of the last fit: from the module before the engine's that ends the previous fit
    start = max((m["ts"] + m["dur"] for m in engine[:-1]), default=modules[0]["ts"])
    log("| program | wall ms | kernels | device busy ms |\n|---|---|---|---|")
    totals = collections.Counter()
    for m in modules:
        if m["ts"] < start or m["ts"] > last["ts"] + last["dur"] + 5e4:
            continue
        inside = [k for k in kernels if m["ts"] <= k["ts"] <= m["ts"] + m["dur"]]
        busy = sum(k.get("dur", 0) for k in inside)
        name = m["name"].split(":")[0]
        totals["wall"] += m["dur"]
        totals["kernels"] += len(inside)
        log(f"| {name} | {m['dur'] / 1e3:.2f} | {len(inside)} | {busy / 1e3:.2f} |")
    t0, t1 = last["ts"], last["ts"] + last["dur"]
    inside = sorted((k for k in kernels if t0 <= k["ts"] <= t1), key=lambda k: k["ts"])
    busy = sum(k.get("dur", 0) for k in inside)
    log(f"\nengine program ({last['name'].split(':')[0]}): wall {last['dur'] / 1e3:.2f} ms, "
        f"{len(inside)} kernels, device busy {busy / 1e3:.2f} ms; all programs of the fit: "
        f"{totals['kernels']} kernels, {totals['wall'] / 1e3:.2f} ms\n")
    host = [e for e in events if e["thread"] == "python" and t0 <= e["ts"] <= t1]
    loops = sorted((e for e in host if _WHILE.match(e["name"])), key=lambda e: e["ts"])
    log("| while loop | starts at ms | wall ms | iterations | kernels |\n|---|---|---|---|---|")
    for loop in loops:
        end = loop["ts"] + loop["dur"]
        iterations = sum(1 for e in host if e["name"].startswith("[iter=") and loop["ts"] <= e["ts"] <= end)
        count = sum(1 for k in inside if loop["ts"] <= k["ts"] <= end)
        log(f"| {loop['name']} | {(loop['ts'] - t0) / 1e3:.2f} | {loop['dur'] / 1e3:.2f} | {iterations} "
            f"| {count} |")
    log("\nkernel families in the engine program (count): "
        + ", ".join(f"{name} {n}" for name, n in collections.Counter(_family(k["name"]) for k in inside)
                    .most_common(15)))
    python = collections.Counter()
    for e in events:
        if (e["thread"] == "python" and e["name"].startswith("$") and e["ts"] >= start
                and not re.match(r"\$(contextlib|profiler)\.py", e["name"])):
            python[e["name"][1:]] += e.get("dur", 0)
    log("\nhost Python of the last fit, inclusive ms: " + "; ".join(
        f"{name} {dur / 1e3:.1f}" for name, dur in python.most_common(14)))
    return {"engine_wall_ms": last["dur"] / 1e3, "engine_kernels": len(inside), "engine_busy_ms": busy / 1e3}


def trace(size: int, repeats: int, out: Path, log) -> Path:
    import jax
    import numpy as np

    import lightfit as lf
    from benchmarks.engine import Scene, whole_fit

    scene, rng, options = Scene(size), np.random.default_rng(size), lf.FitOptions()
    for _ in range(3):  # compile and warm up
        whole_fit(scene, scene.photo(rng), options)
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            runs = [whole_fit(scene, scene.photo(rng), options) for _ in range(repeats)]
        found = sorted(Path(folder).rglob("perfetto_trace.json.gz"))
        if not found:
            raise SystemExit("jax.profiler wrote no perfetto trace")
        kept = out / f"trace_{size}.json.gz"
        shutil.copy(found[-1], kept)
    last = runs[-1]
    log(f"\n## {size}² on {jax.devices()[0].device_kind} (jax {jax.__version__}): last traced fit whole "
        f"{last['whole_s'] * 1e3:.1f} ms = build {last['build_s'] * 1e3:.1f} + engine "
        f"{last['engine_s'] * 1e3:.1f} + words {last['words_s'] * 1e3:.1f} ms (under the profiler), "
        f"{last['result'].steps} steps; trace {kept}\n")
    return kept


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="512")
    parser.add_argument("--repeats", type=int, default=3, help="traced steady fits per size")
    parser.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "lightfit-trace")
    parser.add_argument("--summarize", type=Path, nargs="*", help="summarize these traces; trace nothing")
    args = parser.parse_args(argv)

    def log(message):
        print(message, flush=True)

    if args.summarize:
        for path in args.summarize:
            log(f"\n## {path}\n")
            summarize(path, log)
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    for size in (int(s) for s in args.sizes.split(",")):
        summarize(trace(size, args.repeats, args.out, log), log)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
