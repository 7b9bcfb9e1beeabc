"""The protocol-v2 sections of the report, as Markdown: the summary table (every row with its paired
95 % interval against Random and whether it differs), how each training stopped, label efficiency,
error per stored byte, each row's mode temperature beside its wADE, per-location / per-behaviour test error
and the location mix of the selections."""

from __future__ import annotations

from curator.experiment.config import STRATEGY_NAMES


def _ms(ms: dict | None, digits: int = 3) -> str:
    if not ms or ms.get("mean") is None:
        return "n/a"
    return f"{ms['mean']:.{digits}f} ± {ms['std']:.{digits}f}"


def fmt_ci(c: dict, digits: int = 3) -> str:
    """A paired difference as ``mean [low, high]`` (``mean`` alone with one seed, n/a without)."""
    if c.get("mean") is None:
        return "n/a"
    if c.get("ci_low") is None:
        return f"{c['mean']:+.{digits}f}"
    return f"{c['mean']:+.{digits}f} [{c['ci_low']:+.{digits}f}, {c['ci_high']:+.{digits}f}]"


def differs(c: dict | None) -> str:
    """The verdict of a paired interval of (row - Random): better / worse / no / one seed."""
    if not c or c.get("ci_low") is None:
        return "n/a (one seed)" if c and c.get("mean") is not None else "—"
    if c["ci_high"] < 0:
        return "yes: lower"
    if c["ci_low"] > 0:
        return "yes: higher"
    return "no"


def _stops(tr: dict) -> str:
    """Epochs run over the seeds and what ended the trainings, e.g. ``97-128 (3 early-stopped; 2 ran the
    whole schedule)``; the wording of a row whose every training early-stopped is ``(early-stopped)``."""
    ep = [e for e in tr.get("epochs_run", []) if e is not None]
    span = f"{min(ep)}-{max(ep)}" if ep and min(ep) != max(ep) else (str(ep[0]) if ep else "?")
    capped, ended, shared = tr.get("capped", 0), tr.get("schedule_end", 0), tr.get("shared", 0)
    early = sum(1 for x in tr.get("stopped_by", []) if x == "early stopping")
    how = ([f"{early} early-stopped"] if early and (capped or ended) else []) + \
          ([f"{capped} capped"] if capped else []) + ([f"{ended} ran the whole schedule"] if ended else [])
    how = how or ["early-stopped"]
    how += [f"{shared} shared with the other scenario's run"] if shared else []
    return f"{span} ({'; '.join(how)})"


def summary_markdown(results: dict) -> str:
    """Every row: test minADE / minFDE, minADE minus Random's [95 % t interval], whether it differs
    from Random with 95 % confidence, epochs run, whether the epoch cap ended any seed, and the
    validation minFDE of the kept epochs."""
    vr = results["paired"].get("vs Random", {})
    lines = ["| row | minADE | minFDE | minADE − Random [95 % CI] | differs from Random? | epochs (stop) "
             "| validation minFDE (kept epoch) |", "|---|---|---|---|---|---|---|"]
    for label in results["row_order"]:
        r = results["rows"][label]
        tr, c = r.get("training", {}), vr.get(label, {}).get("minADE")
        if c is None:
            ci, verdict = "(reference)", "—"
        else:
            ci = fmt_ci(c)
            verdict = differs(c)
            if vr[label].get("against") and r.get("strategy") is None:
                ci += f" (vs {vr[label]['against']})"
        lines.append(f"| {label} | {_ms(r['metrics']['minADE'])} | {_ms(r['metrics']['minFDE'])} | {ci} | "
                     f"{verdict} | {_stops(tr)} | {_ms(tr.get('best_val_minFDE'))} |")
    return "\n".join(lines) + "\n"


def validation_per_seed_lines(results: dict) -> list[str]:
    """Each training's kept validation minFDE, seed by seed: a row whose seeds stopped in different
    regimes (e.g. some before the driving model's knee, docs/results/importance-sampling-v2.md) shows
    it here, where a mean +- std would blur it."""
    seeds = results["seeds"]
    lines = ["## Validation minFDE at the kept epoch, per seed", "",
             "| row | " + " | ".join(f"seed {s}" for s in seeds) + " |", "|---|" + "---:|" * len(seeds)]
    for label in results["row_order"]:
        tr = results["rows"][label].get("training", {})
        best = tr.get("best_val_minFDE_per_seed") or [None] * len(seeds)
        halved = tr.get("lr_halved_epoch_per_seed") or [None] * len(seeds)
        cells = ("n/a" if v is None else f"{v:.3f} ({'—' if h is None else h})" for v, h in zip(best, halved))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines + ["", "In brackets: the first epoch at half the starting learning rate or less (—: never). "
                    "A row that stopped at a much higher minFDE than its peers often halved early.", ""]


def efficiency_lines(results: dict) -> list[str]:
    eff, epb = results.get("label_efficiency"), results.get("error_per_byte")
    lines: list[str] = []
    if eff:
        lines += ["## Label efficiency (added share of the pool needed to reach Full-from-Base's test minADE)", "",
                  "| strategy | reached? | added share of pool | labelled share | best minADE (at added share) |",
                  "|---|---|---|---|---|"]
        for s, e in eff.items():
            added = "not reached" if not e["reached"] else f"{100 * e['added_fraction']:.1f}%"
            lab = "—" if not e["reached"] else f"{100 * e['labelled_fraction']:.1f}%"
            lines.append(f"| {STRATEGY_NAMES[s]} | {'yes' if e['reached'] else 'no'} | {added} | {lab} | "
                         f"{e['best_minADE']:.3f} ({100 * e['best_at_added_fraction']:g}%) |")
        target = next(iter(eff.values()))["target_minADE"]
        lines += ["", f"Target: Full-from-Base's mean test minADE {target:.3f} m (linear interpolation between "
                      "Base at 0 and each budget). Descriptive: it reads the means over seeds and carries no "
                      "interval; whether a row differs from Random is the paired table's question.", ""]
    if epb:
        agents = all("labelled_agents" in e for e in epb.values())
        lines += ["## Error per stored byte (labelled set on disk)", "",
                  "| row | labelled MB | test minADE | minADE gain vs Base per added MB |"
                  + (" labelled scored agents | scored agents per added scenario |" if agents else ""),
                  "|---|---|---|---|" + ("---|---|" if agents else "")]
        for label, e in epb.items():
            g = "—" if e["minADE_gain_per_added_MB"] is None else f"{e['minADE_gain_per_added_MB']:+.4f}"
            extra = ""
            if agents:
                per = e["agents_per_added_scenario"]
                extra = f" {e['labelled_agents']:.0f} | {'—' if per is None else f'{per:.2f}'} |"
            lines.append(f"| {label} | {e['labelled_MB']:.2f} | {e['minADE']:.3f} | {g} |" + extra)
        if agents:
            lines += ["", "Budgets are equal in scenarios, not in labelled agents: a ranked strategy scores a "
                          "scenario by the max over its scored agents, which favours crowded scenes, so its added "
                          "scenarios can carry more labelled agents than Random's (last column). Part of any gain "
                          "of such a row is more labels, not better-chosen ones."]
        lines.append("")
    return lines + equal_agents_lines(results)


def equal_agents_lines(results: dict) -> list[str]:
    """The ranked rows against Random's curve at the same labelled scored agents (exploratory)."""
    eq = results.get("at_equal_agents")
    if not eq:
        return []
    lines = ["## At equal labelled agents (exploratory)", "",
             "| row | labelled scored agents | minADE − Random's at the same agents [95 % CI] | differs? | "
             "seeds matched |", "|---|---|---|---|---|"]
    for label, c in eq.items():
        lines.append(f"| {label} | {c['labelled_agents']:.0f} | {fmt_ci(c) if c['n'] else '—'} | "
                     f"{differs(c) if c['n'] > 1 else '—'} | {c['seeds_matched']} of {c['seeds']} |")
    lines += ["", "Random's learning curve in labelled scored agents (Base, Random's rows, Full-from-Base), "
                  "interpolated linearly per seed at the row's labelled agents and paired over the seeds; a "
                  "seed whose row lies beyond Random's curve is not matched. Negative: the row's labels were "
                  "better chosen than Random's, not only more. Exploratory (the curve between measured points "
                  "is assumed linear); the protocol's comparison is the equal-scenario table.", ""]
    return lines


def group_lines(results: dict) -> list[str]:
    """Per-location and per-behaviour test minADE of every row (mean ± std over seeds)."""
    lines: list[str] = []
    for kind, title in (("location", "location"), ("behaviour", "behaviour (scored agents)")):
        groups = sorted({g for r in results["rows"].values() for g in r.get("groups", {}).get(kind, {})})
        if not groups:
            continue
        lines += [f"## Test minADE per {title}", "", "| row | " + " | ".join(groups) + " |",
                  "|" + "---|" * (len(groups) + 1)]
        for label in results["row_order"]:
            g = results["rows"][label].get("groups", {}).get(kind, {})
            lines.append(f"| {label} | " + " | ".join(_ms(g.get(x, {}).get("minADE")) for x in groups) + " |")
        first = results["rows"][results["row_order"][0]]["groups"][kind]
        lines += ["", "Agents per group: " + ", ".join(f"{x} {first[x]['agents']['mean']:.0f}" for x in groups
                                                         if x in first), ""]
    return lines


def group_paired_lines(results: dict) -> list[str]:
    """Per-location / per-behaviour test minADE of each row minus its Random partner's, paired over seeds."""
    lines: list[str] = []
    seed_mix = (results.get("location_mix") or {}).get("seed_split") or {}
    for kind, block in (results.get("paired_groups") or {}).items():
        groups = sorted({g for v in block.values() for g in v})
        if not groups or not block:
            continue
        def head(g: str) -> str:  # locations the seed split never saw: the shift the pool brings
            return f"{g} (new)" if kind == "location" and seed_mix and not seed_mix.get(g) else g
        lines += [f"## Paired minADE difference against Random per {kind} (exploratory)", "",
                  "Mean over seeds [95 % t interval], negative = better than Random at the same budget. Not "
                  "among the protocol's comparisons and many at once: read it as a map of where a strategy's "
                  "picks moved the error, not as findings.", "",
                  "| row | " + " | ".join(head(g) for g in groups) + " |", "|" + "---|" * (len(groups) + 1)]
        for label, by_group in block.items():
            lines.append(f"| {label} | " + " | ".join(_diff(by_group.get(g)) for g in groups) + " |")
        lines.append("")
    return lines


def _diff(c: dict | None) -> str:
    """``fmt_ci``, bold where the interval excludes 0."""
    if not c or c.get("mean") is None:
        return "—"
    mark = "**" if differs(c).startswith("yes") else ""
    return f"{mark}{fmt_ci(c)}{mark}"


def temperature_lines(results: dict) -> list[str]:
    """Each row's mode temperature (fitted on validation after its training) beside its test wADE: a
    larger T flattens the mode probabilities that wADE / wFDE weight (minADE / minFDE ignore them)."""
    rows = [(label, results["rows"][label]) for label in results["row_order"]]
    if not any((r.get("training", {}).get("mode_temperature") or {}).get("mean") is not None for _, r in rows):
        return []
    lines = ["## Mode temperature (fitted on validation) and the probability-weighted error", "",
             "| row | T | wADE | wFDE |", "|---|---|---|---|"]
    n_seeds = len(results["seeds"])
    lines += [f"| {label} | {_temperature(r['training'].get('mode_temperature'), n_seeds)} | "
              f"{_ms(r['metrics'].get('wADE'))} | {_ms(r['metrics'].get('wFDE'))} |" for label, r in rows]
    return lines + [""]


def _temperature(ms: dict | None, n_seeds: int) -> str:
    """``mean ± sd`` of the row's fitted T; says over how many seeds when records older than the
    temperature's recording leave some out (a single value has no spread to show)."""
    n = (ms or {}).get("n") or 0
    if n == 0:
        return "n/a"
    if n == 1:
        return f"{ms['mean']:.2f} (1 of {n_seeds} seeds)"
    return _ms(ms, 2) + ("" if n == n_seeds else f" ({n} of {n_seeds} seeds)")


def location_mix_lines(results: dict) -> list[str]:
    lm = results.get("location_mix")
    if not lm or len(lm["pool"]) < 2:
        return []
    names = sorted(lm["pool"], key=lambda n: -lm["pool"][n])
    lines = ["## Location mix (share of scenarios; headline budget)", "",
             "| set | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
    sets = [("unlabelled pool", lm["pool"]), ("seed split", lm["seed_split"])]
    sets += [(STRATEGY_NAMES[s], m) for s, m in lm["selections"].items()]
    for title, m in sets:
        lines.append(f"| {title} | " + " | ".join(f"{100 * (m.get(n) or 0):.1f}%" for n in names) + " |")
    return lines + [""]


__all__ = ["differs", "efficiency_lines", "fmt_ci", "group_lines", "group_paired_lines", "location_mix_lines",
           "summary_markdown", "temperature_lines"]
