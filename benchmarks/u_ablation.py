"""Why U is flat, and which aggregation of the evidential outputs ranks errors best — decided on
validation data only. Prints JSON; with --out also writes a Markdown table.

    .venv/bin/python benchmarks/u_ablation.py --model runs/reference-pedestrian/run/model.pt \
        --data runs/reference-pedestrian/data/zara1-val --out docs/results/u_ablation_pedestrian.md

For each variant: Spearman(signal, minADE) per agent, R-AUC gap closure, the coefficient of
variation of the signal (a flat U has CV ~ 0), and Spearman within recordings (the agent-weighted
mean over the recordings of the scenario ids' prefix, ``<recording>-<frame>``): a validation set of
several recordings rewards a signal that only tells easy recordings from hard ones, while a test
set of one recording (zara1/test) asks for the ranking inside one. Evidence collapse: quantiles of nu, alpha, beta and
of the Dirichlet strength S (nu -> 0 or alpha -> 1 everywhere means the NIG carries no evidence).
Evaluated agents: scored, present at the last observed step, with a fully valid future.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model.checkpoint import load_model  # noqa: E402
from model.features import build_features, collate  # noqa: E402
from model.metrics import agent_metrics  # noqa: E402
from model.signal_quality import gap_closure, spearman  # noqa: E402
from model.uncertainty import compute_uncertainty, nig_uncertainty  # noqa: E402
from storage.shards import iter_corpus  # noqa: E402


U_TOP = "U_cls x top-mode total mean_t"  # u_top, what curator ranks by
SPEED = "reference: speed at the last observed step"


def variants(out, unc) -> dict[str, torch.Tensor]:
    """Per-agent signals [A] from one decoder output (see the module docstring)."""
    if out.head == "laplace":
        ale, epi = 2.0 * out.scale**2, torch.zeros_like(out.scale)
    else:
        ale, epi = nig_uncertainty(out.nu, out.alpha, out.beta)
    pi = out.pi
    K = pi.shape[-1]
    best = pi.argmax(-1)
    rows = torch.arange(pi.shape[0])
    tot = (ale + epi).sum(-1)  # [A, K, T]
    parts = {"total": tot, "aleatoric": ale.sum(-1), "epistemic": epi.sum(-1)}
    v = {"u_agent (paper: U_cls-weighted mean)": unc.u_agent, "u_agent_prob": unc.u_agent_prob,
         "u_cls (Dirichlet K/S)": unc.u_cls}
    for pname, p in parts.items():
        for sname, over_t in (("mean_t", p.mean(-1)), ("final_t", p[..., -1]), ("max_t", p.amax(-1))):
            v[f"{pname} {sname} prob-weighted"] = (pi * over_t).sum(-1)
            v[f"{pname} {sname} mean over modes"] = over_t.mean(-1)
            v[f"{pname} {sname} top mode"] = over_t[rows, best]
            v[f"{pname} {sname} max over modes"] = over_t.amax(-1)
    end = out.loc[:, :, -1]  # [A, K, 2]
    mean_end = (pi.unsqueeze(-1) * end).sum(1, keepdim=True)
    v["mode spread (prob-weighted endpoint sd)"] = ((pi * ((end - mean_end) ** 2).sum(-1)).sum(-1)).sqrt()
    v["1 - max p"] = 1.0 - pi.max(-1).values
    v[U_TOP] = (K / out.dirichlet_alpha.sum(-1) if out.head == "evidential"
                                          else unc.u_cls) * parts["total"].mean(-1)[rows, best]
    return v


@torch.no_grad()
def run(model_path: Path, data: Path, batch_size: int = 64) -> dict:
    lm = load_model(model_path)
    model = lm.model.eval()
    scen = list(iter_corpus(data))
    sig: dict[str, list[np.ndarray]] = {}
    err, sid, ev = [], [], {"nu": [], "alpha": [], "beta": [], "S": []}
    for i in range(0, len(scen), batch_size):
        chunk = scen[i:i + batch_size]
        b = collate([build_features(s, lm.feature_config) for s in chunk])
        out = model(b)
        unc = compute_uncertainty(out)
        m = b.scored & b.y_valid.all(-1) & b.obs_valid[:, -1]
        if not m.any():
            continue
        signals = variants(out, unc)
        # not a U: a trivial reference a signal should beat (displacement over the last observed step)
        signals[SPEED] = b.x[:, -1].norm(dim=-1)
        for k, val in signals.items():
            sig.setdefault(k, []).append(val[m].numpy().astype(np.float64))
        err.append(agent_metrics(out.loc[m], b.y[m], b.y_valid[m], out.pi[m])["minADE"])
        sid.append(np.asarray(b.scenario_ids, dtype=object)[b.batch[m].numpy()])
        if out.head != "laplace":
            for name in ("nu", "alpha", "beta"):
                ev[name].append(getattr(out, name)[m].flatten().numpy())
        if out.head == "evidential":
            ev["S"].append(out.dirichlet_alpha[m].sum(-1).numpy())
    e = np.concatenate(err)
    recording = np.asarray([str(i).rsplit("-", 1)[0] for i in np.concatenate(sid)], dtype=object)
    table = {}
    for k, v in sig.items():
        s = np.concatenate(v)
        table[k] = {"spearman_minADE": spearman(s, e), "gap_closure": gap_closure(s, e),
                    "cv": float(s.std() / abs(s.mean())) if s.mean() else float("nan"),
                    "spearman_within_recording": within_groups(s, e, recording)}
    speed = np.concatenate(sig[SPEED])
    per_recording = {}
    for r in np.unique(recording):
        m = recording == r
        per_recording[r] = {"agents": int(m.sum()), "minADE": float(e[m].mean()), "speed": float(speed[m].mean()),
                            **{f"spearman {k}": spearman(np.concatenate(sig[k])[m], e[m]) for k in (U_TOP, SPEED)}}
    q = (0.01, 0.5, 0.99)
    evidence = {k: np.quantile(np.concatenate(v), q).round(4).tolist() for k, v in ev.items() if v}
    return {"model": str(model_path), "data": str(data), "agents": int(e.size), "variants": table,
            "per_recording": per_recording, "evidence_quantiles_1_50_99": evidence}


def within_groups(signal: np.ndarray, error: np.ndarray, group: np.ndarray, min_agents: int = 20) -> float:
    """Agent-weighted mean of Spearman(signal, error) inside each group of at least ``min_agents``."""
    rs, ws = [], []
    for g in np.unique(group):
        m = group == g
        if m.sum() >= min_agents:
            r = spearman(signal[m], error[m])
            if np.isfinite(r):
                rs.append(r)
                ws.append(m.sum())
    return float(np.average(rs, weights=ws)) if rs else float("nan")


def markdown(res: dict) -> str:
    rows = sorted(res["variants"].items(), key=lambda kv: -np.nan_to_num(kv[1]["spearman_minADE"], nan=-9))
    lines = [f"# U aggregation ablation on validation data", "",
             f"model `{res['model']}`, data `{res['data']}`, {res['agents']} agents (scored, full future)", "",
             "| signal | Spearman(minADE) | gap closure | CV | Spearman within recordings |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {k} | {v['spearman_minADE']:.3f} | {v['gap_closure']:.3f} | {v['cv']:.3f} | "
              f"{v['spearman_within_recording']:.3f} |" for k, v in rows]
    lines += ["", "Evidence quantiles (1 %, 50 %, 99 %): " + json.dumps(res["evidence_quantiles_1_50_99"])]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    res = run(args.model, args.data)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(markdown(res))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
