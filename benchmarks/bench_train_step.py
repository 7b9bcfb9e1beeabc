"""Training-step throughput (forward + loss + backward + AdamW), this tree vs another; prints JSON.

    .venv/bin/python benchmarks/bench_train_step.py                       # this tree only
    .venv/bin/python benchmarks/bench_train_step.py --before /path/to/old  # side by side
    .venv/bin/python benchmarks/bench_train_step.py --before OLD --quick   # fewer rounds

Configurations (issue 18): Av1-sized (20+30 steps, 30 agents, 300 lanes, K=6) batch 16, ETH/UCY-sized
(8+12, 8 agents, no map, K=20) batch 32, Av2-sized (50+60, 50 agents, 600 lanes, K=6) batch 8, the
protocol-v2 driving trainings' HiVT-32 (50+60, 9 agents, 256 lanes) batch 16; the evidential and
laplace heads; one torch thread unless ``--threads``.

On a shared box the trees are measured in alternating subprocesses (``rounds`` each, every
subprocess builds the same seeded batches and model), and both the wall clock and the process CPU
time per step are reported; read the ratio of medians (``speedup``), not absolute figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

CONFIGS = {
    "av1_b16": dict(batch=16, agents=30, obs=20, fut=30, lanes=300, K=6),
    "eth_b32": dict(batch=32, agents=8, obs=8, fut=12, lanes=0, K=20, hz=2.5, agent_radius=6.0),
    "av2_b8": dict(batch=8, agents=50, obs=50, fut=60, lanes=600, K=6),
    # the protocol-v2 driving trainings: HiVT-32 on the synthetic corpus (~9 agents, 256 lane vectors)
    "drive32_b16": dict(batch=16, agents=9, obs=50, fut=60, lanes=256, K=6,
                        model=dict(embed_dim=32, num_temporal_layers=2, num_global_layers=1)),
}


def training_setup(tree: str, config: str, head: str, threads: int, n_batches: int):
    """(model, batches, loss, optimiser) of a benchmark configuration, built in this process the same
    way by every benchmark: the tree's trainer float mode, ``n_batches`` seeded batches, the model
    from torch seed 0, the tree's own optimiser. ``sys.path`` must already start with ``tree``."""
    import torch

    from benchmarks.bench_model import make_batches
    from model.hivt import HiVT, ModelConfig
    from model.losses import TrajectoryLoss

    torch.set_num_threads(threads)
    _trainer_float_mode()
    spec = CONFIGS[config]
    batches = make_batches(n_batches, spec["batch"], spec["agents"], spec["obs"], spec["fut"], spec["lanes"], seed=2,
                           hz=spec.get("hz", 10.0), agent_radius=spec.get("agent_radius", 24.0))
    torch.manual_seed(0)
    model = HiVT(ModelConfig(num_observed=spec["obs"], num_future=spec["fut"], num_modes=spec["K"], head=head,
                             **spec.get("model", {})))
    model.train()
    return model, batches, TrajectoryLoss(head), _optimizer(tree, model)


def train_step(net, loss_fn, opt, b) -> float:
    """One optimiser step on batch ``b``; the loss."""
    opt.zero_grad(set_to_none=True)
    loss = loss_fn(net(b), b.y, b.y_valid)["loss"]
    loss.backward()
    opt.step()
    return float(loss.detach())


def check_tree(tree: str) -> None:
    """Refuse a measurement that imported the model from somewhere other than ``tree``."""
    import model as model_pkg

    if not str(Path(model_pkg.__file__).resolve()).startswith(str(Path(tree).resolve())):
        raise RuntimeError(f"imported {model_pkg.__file__}, not the tree {tree}")


def measure(tree: str, config: str, head: str, steps: int, threads: int) -> dict:
    """Run inside a subprocess whose ``sys.path`` starts with ``tree``."""
    sys.path.insert(0, tree)
    model, batches, loss_fn, opt = training_setup(tree, config, head, threads, 2)
    train_step(model, loss_fn, opt, batches[0])
    wall, cpu = [], []
    for i in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        train_step(model, loss_fn, opt, batches[i % 2])
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    check_tree(tree)
    return {"wall_s": statistics.median(wall), "cpu_s": statistics.median(cpu), "batch": CONFIGS[config]["batch"]}


def _trainer_float_mode() -> None:
    """What the tree's trainer sets for the process before training (``model.device.flush_denormals``
    since it exists; nothing before)."""
    try:
        from model.device import flush_denormals  # type: ignore[attr-defined]
    except ImportError:
        return
    flush_denormals()


def _optimizer(tree: str, model):
    """The tree's own training optimiser when it exposes one (``curator.train.make_optimizer``),
    else AdamW as the trainer built it before."""
    import torch

    try:
        from curator.train import make_optimizer  # type: ignore[attr-defined]
    except ImportError:
        return torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4)
    return make_optimizer(model.parameters(), lr=5e-4, weight_decay=1e-4)


def run_tree(tree: str, config: str, head: str, steps: int, threads: int) -> dict:
    env = dict(os.environ, PYTHONPATH=tree, OMP_NUM_THREADS=str(threads))
    out = subprocess.run(
        [sys.executable, __file__, "--measure", tree, config, head, str(steps), str(threads)],
        check=True, capture_output=True, text=True, env=env, cwd=tree,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    if sys.argv[1:2] == ["--measure"]:
        tree, config, head, steps, threads = sys.argv[2:7]
        print(json.dumps(measure(tree, config, head, int(steps), int(threads))))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", help="another checkout to compare against (e.g. a git worktree of main)")
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--heads", default="evidential,laplace")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="2 rounds of 3 steps")
    args = ap.parse_args()
    if args.quick:
        args.rounds, args.steps = 2, 3
    here = str(Path(__file__).resolve().parents[1])
    trees = {"after": here} | ({"before": str(Path(args.before).resolve())} if args.before else {})
    out: dict = {"threads": args.threads, "rounds": args.rounds, "steps": args.steps, "results": {}}
    for config in args.configs.split(","):
        for head in args.heads.split(","):
            samples: dict[str, list[dict]] = {name: [] for name in trees}
            for _ in range(args.rounds):
                for name, tree in trees.items():  # alternate, so that load changes hit both
                    samples[name].append(run_tree(tree, config, head, args.steps, args.threads))
            row = {}
            for name, runs in samples.items():
                bs = runs[0]["batch"]
                wall = statistics.median(r["wall_s"] for r in runs)
                cpu = statistics.median(r["cpu_s"] for r in runs)
                row[name] = {"scenes_per_s_wall": round(bs / wall, 2), "scenes_per_s_cpu": round(bs / cpu, 2)}
            if "before" in row:
                row["speedup_wall"] = round(row["after"]["scenes_per_s_wall"] / row["before"]["scenes_per_s_wall"], 3)
                row["speedup_cpu"] = round(row["after"]["scenes_per_s_cpu"] / row["before"]["scenes_per_s_cpu"], 3)
            out["results"][f"{config}/{head}"] = row
            print(json.dumps({f"{config}/{head}": row}), file=sys.stderr, flush=True)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
