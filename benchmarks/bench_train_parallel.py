"""Training throughput on both cores (issue 18.4): one process with 1 and with 2 torch threads, and
two DDP processes (gloo, loopback) with one thread each; prints JSON.

    .venv/bin/python benchmarks/bench_train_parallel.py                     # ETH/UCY- and Av1-sized
    .venv/bin/python benchmarks/bench_train_parallel.py --configs eth_b32 --rounds 5

Every arrangement trains the same seeded model on the same seeded batches (those of
``bench_train_step.py``); a DDP rank takes every other batch, so one DDP step trains two batches.
The arrangements run in alternating subprocesses (``rounds`` each) and the wall clock is what
counts (two busy threads double the CPU time by design). Throughput is scenes per wall second,
median over rounds; ``speedup`` is each arrangement against 1 process x 1 thread of the same round
set. On a shared box the figure is only meaningful when nothing else runs: the script samples the
box's busy share from ``/proc/stat`` around every measurement and reports the largest share that
was *not* this benchmark (``other_load_max``; ~0 means the box was idle).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ARRANGEMENTS = {"1p x 1t": (1, 1), "1p x 2t": (1, 2), "2p x 1t (DDP)": (2, 1)}


def _cpu_times() -> tuple[float, float]:
    """(busy, total) jiffies of the whole machine."""
    f = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    v = [float(x) for x in f]
    idle = v[3] + (v[4] if len(v) > 4 else 0.0)
    return sum(v) - idle, sum(v)


def _rank(rank: int, world: int, port: int, threads: int, config: str, head: str, steps: int, q) -> None:
    sys.path.insert(0, str(REPO))
    import torch
    import torch.distributed as dist

    from benchmarks.bench_train_step import CONFIGS, train_step, training_setup

    # every rank builds the same 2 * world batches and takes every other one
    model, batches, loss_fn, opt = training_setup(str(REPO), config, head, threads, 2 * world)
    if world > 1:
        dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    spec = CONFIGS[config]
    mine = batches[rank::world]
    # as the trainer wraps it (curator/train.py): maps without lanes leave the lane encoder unused
    net = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True) if world > 1 else model
    train_step(net, loss_fn, opt, mine[0])
    if world > 1:
        dist.barrier()
    (b0, m0), t0, c0 = _cpu_times(), time.perf_counter(), time.process_time()
    for i in range(steps):
        train_step(net, loss_fn, opt, mine[i % len(mine)])
    if world > 1:
        dist.barrier()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    b1, m1 = _cpu_times()
    if world > 1:
        dist.destroy_process_group()
    q.put({"rank": rank, "wall_s": wall, "cpu_s": cpu, "scenes": steps * spec["batch"],
           "machine_busy": b1 - b0, "machine_total": m1 - m0})


def measure(procs: int, threads: int, config: str, head: str, steps: int) -> dict:
    """One arrangement, in this (fresh) process: scenes per wall second over ``steps`` steps."""
    import torch.multiprocessing as tmp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = tmp.get_context("spawn")
    q = ctx.Queue()
    ps = [ctx.Process(target=_rank, args=(r, procs, port, threads, config, head, steps, q)) for r in range(procs)]
    for p in ps:
        p.start()
    rows = []
    while len(rows) < len(ps):  # a rank that dies puts nothing: do not wait for it forever
        try:
            rows.append(q.get(timeout=5))
        except queue.Empty:
            if any(p.exitcode for p in ps):
                raise RuntimeError(f"a rank failed (exit codes {[p.exitcode for p in ps]})") from None
    for p in ps:
        p.join()
        if p.exitcode:
            raise RuntimeError(f"rank exited with {p.exitcode}")
    wall = max(r["wall_s"] for r in rows)
    # the machine's busy share during rank 0's timed window, less what the ranks themselves used
    r0, jiffy, ncpu = rows[0] if rows[0]["rank"] == 0 else rows[1], os.sysconf("SC_CLK_TCK"), os.cpu_count() or 1
    own = sum(r["cpu_s"] for r in rows)
    other = max(0.0, r0["machine_busy"] / jiffy - own) / max(r0["machine_total"] / jiffy / ncpu, 1e-9)
    return {"scenes_per_s": sum(r["scenes"] for r in rows) / wall, "cpu_s": own, "wall_s": wall,
            "other_load": round(other, 2)}


def run_arrangement(procs: int, threads: int, config: str, head: str, steps: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS=str(threads))
    out = subprocess.run([sys.executable, __file__, "--measure", str(procs), str(threads), config, head,
                          str(steps)], check=True, capture_output=True, text=True, env=env, cwd=REPO)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    if sys.argv[1:2] == ["--measure"]:
        procs, threads, config, head, steps = sys.argv[2:7]
        print(json.dumps(measure(int(procs), int(threads), config, head, int(steps))))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", default="eth_b32,av1_b16")
    ap.add_argument("--heads", default="evidential")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=8)
    args = ap.parse_args()
    out: dict = {"rounds": args.rounds, "steps": args.steps, "cpus": os.cpu_count(),
                 "loadavg_start": os.getloadavg()[0], "results": {}}
    for config in args.configs.split(","):
        for head in args.heads.split(","):
            samples: dict[str, list[dict]] = {name: [] for name in ARRANGEMENTS}
            for _ in range(args.rounds):
                for name, (procs, threads) in ARRANGEMENTS.items():  # alternate: load changes hit all
                    samples[name].append(run_arrangement(procs, threads, config, head, args.steps))
            row = {name: {"scenes_per_s": round(statistics.median(r["scenes_per_s"] for r in runs), 2),
                          "other_load_max": max(r["other_load"] for r in runs)}
                   for name, runs in samples.items()}
            base = row["1p x 1t"]["scenes_per_s"]
            for name in ARRANGEMENTS:
                row[name]["speedup"] = round(row[name]["scenes_per_s"] / base, 3)
            out["results"][f"{config}/{head}"] = row
            print(json.dumps({f"{config}/{head}": row}), file=sys.stderr, flush=True)
    out["loadavg_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
