"""Administration of the local catalogue: curation ``policy`` rounds, the ``models`` registry,
``retention`` plans, API ``keys``."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path
from typing import Optional

import typer

from curator.cli import wiring
from curator.cli.app import command_group, settings_of
from curator.cli.output import print_json
from storage.errors import DataError

# -- curation policies -------------------------------------------------------------------------------
policy_app = command_group("policy",
                           "Curation policies: scheduled score -> select -> retrain -> promote rounds.")


@policy_app.command("create")
def policy_create(
    ctx: typer.Context,
    name: str = typer.Option(..., "--name"),
    spec: Path = typer.Option(..., "--spec", help="JSON file with the policy spec (see README: Curation policies)."),
    disabled: bool = typer.Option(False, "--disabled", help="Create it without scheduling it."),
) -> None:
    """Create a policy from a JSON spec (validated; errors name the field)."""
    from curator.policy import PolicySpec
    from storage.registry import create_policy

    try:
        raw = json.loads(Path(spec).read_text())
    except (OSError, ValueError) as e:
        raise DataError(spec, f"cannot read the policy spec ({e})") from None
    with wiring.catalogue(settings_of(ctx)) as cat:
        print_json(create_policy(cat, name, PolicySpec.parse(raw).model_dump(), enabled=not disabled).to_dict())


@policy_app.command("list")
def policy_list(ctx: typer.Context) -> None:
    """Policies and their rounds (status, decision)."""
    from storage.registry import list_policies, list_rounds

    with wiring.catalogue(settings_of(ctx)) as cat:
        print_json([{**p.to_dict(), "rounds": [
            {"id": r.id, "scheduled_for": r.scheduled_for, "status": r.status, "job_id": r.job_id,
             "decision": (r.report or {}).get("decision"), "error": r.error} for r in list_rounds(cat, p.id)]}
            for p in list_policies(cat)])


@policy_app.command("run")
def policy_run(ctx: typer.Context, policy_id: int = typer.Argument(...)) -> None:
    """Run one round of a policy now, in this process (outside the schedule); prints its report."""
    from curator.policy import run_round
    from storage.registry import claim_round, get_policy, update_round

    s = settings_of(ctx)
    with wiring.catalogue(s) as cat:
        pol = get_policy(cat, policy_id)
        rnd = claim_round(cat, pol.id, datetime.now(timezone.utc))
        if rnd is None:
            raise DataError(None, "a round for this second exists already; retry", "scheduled_for")
        try:
            work_dir = Path(s.runs_root) / "rounds" / f"round-{rnd.id}"
            report = run_round(cat, pol, rnd.id, s.scores_root, work_dir,
                               on_progress=lambda f, m: typer.echo(f"[{f:4.0%}] {m}", err=True))
        except Exception as e:
            update_round(cat, rnd.id, status="failed", error=f"{type(e).__name__}: {e}")
            raise
        update_round(cat, rnd.id, status="succeeded", report=json.loads(json.dumps(report, default=str)))
    print_json(report)


# -- the model registry ------------------------------------------------------------------------------
models_app = command_group("models", "The model registry: stages, promotion, rollback.")


@models_app.command("list")
def models_list(ctx: typer.Context,
                stage: Optional[str] = typer.Option(None, "--stage", help="candidate | production | archived")) -> None:
    """Models with their stage and lineage."""
    with wiring.catalogue(settings_of(ctx)) as cat:
        print_json([{k: v for k, v in m.to_dict().items() if k != "config"} for m in cat.list_models(stage=stage)])


@models_app.command("promote")
def models_promote(ctx: typer.Context, model_id: int = typer.Argument(...),
                   reason: str = typer.Option(..., "--reason")) -> None:
    """Make a model the production model (the previous one is archived); the reason is recorded."""
    from storage.registry import set_stage

    with wiring.catalogue(settings_of(ctx)) as cat:
        print_json(set_stage(cat, model_id, "production", reason, actor="cli").to_dict())


@models_app.command("rollback")
def models_rollback(ctx: typer.Context, reason: str = typer.Option(..., "--reason")) -> None:
    """Re-promote the model that was in production before the current one."""
    from storage.registry import rollback

    with wiring.catalogue(settings_of(ctx)) as cat:
        print_json(rollback(cat, reason, actor="cli").to_dict())


# -- retention plans ---------------------------------------------------------------------------------
retention_app = command_group("retention", "Storage-budget retention plans (plan, apply, revert).")


@retention_app.command("plan")
def retention_plan(
    ctx: typer.Context,
    budget: str = typer.Option(..., "--budget", help="Bytes to keep, e.g. 200MB or 1.5GiB."),
    run: Optional[int] = typer.Option(None, "--run", help="Scoring run whose U ranks scenarios."),
    strategy: str = typer.Option("uncertainty", "--strategy", help="uncertainty or random."),
    protect_selection: Optional[list[int]] = typer.Option(None, "--protect-selection"),
    protect_shard: Optional[list[int]] = typer.Option(None, "--protect-shard"),
    protect_source: Optional[list[str]] = typer.Option(None, "--protect-source"),
    seed: int = typer.Option(0, "--seed"),
    out: Path = typer.Option(Path("retention"), "--out", help="Where the plan JSON and PNG go."),
) -> None:
    """Rank every stored scenario by value and list keep / drop under the budget (deletes nothing)."""
    from curator.retention import RetentionSpec, plan_retention
    from curator.select import parse_budget

    b = parse_budget(budget)
    if b.kind != "bytes":
        raise DataError(None, f"--budget {budget!r} must be a byte size (e.g. 200MB)", "budget")
    spec = RetentionSpec(budget_bytes=int(b.value), strategy=strategy, run_id=run, seed=seed,
                         protected_selections=protect_selection or [], protected_shards=protect_shard or [],
                         protected_sources=protect_source or [])
    s = settings_of(ctx)
    with wiring.catalogue(s) as cat:
        plan = plan_retention(cat, s.scores_root, spec, out_dir=out)
    plan.pop("curve")
    print_json(plan)


@retention_app.command("apply")
def retention_apply(ctx: typer.Context, plan_id: int = typer.Argument(...),
                    archive: Path = typer.Option(..., "--archive", help="Where dropped shards are moved.")) -> None:
    """Apply a plan: move / rewrite shards that lose scenarios (reversible with `revert`)."""
    from curator.retention import apply_plan

    with wiring.catalogue(settings_of(ctx)) as cat:
        print_json(apply_plan(cat, plan_id, archive).to_dict())


@retention_app.command("revert")
def retention_revert(ctx: typer.Context, plan_id: int = typer.Argument(...)) -> None:
    """Undo an applied plan: every shard back byte for byte."""
    from curator.retention import revert_plan

    with wiring.catalogue(settings_of(ctx)) as cat:
        print_json(revert_plan(cat, plan_id).to_dict())


# -- API keys ----------------------------------------------------------------------------------------
keys_app = command_group("keys", "Manage API keys (stored hashed; the secret is printed once).")


@keys_app.command("create")
def keys_create(
    ctx: typer.Context,
    scope: str = typer.Option(..., "--scope", help="read | write | admin"),
    name: str = typer.Option("", "--name", help="Who or what the key is for."),
) -> None:
    """Create a key and print it (the only time it is shown)."""
    from storage.keys import create_key

    with wiring.catalogue(settings_of(ctx)) as cat:
        rec, key = create_key(cat, scope, name)
    print_json({**rec.to_dict(), "key": key})


@keys_app.command("list")
def keys_list(ctx: typer.Context,
              all_keys: bool = typer.Option(False, "--all", help="Include revoked keys.")) -> None:
    """List keys (ids, names, scopes, prefixes; never the secrets)."""
    from storage.keys import list_keys

    with wiring.catalogue(settings_of(ctx)) as cat:
        print_json([k.to_dict() for k in list_keys(cat, include_revoked=all_keys)])


@keys_app.command("revoke")
def keys_revoke(ctx: typer.Context, key_id: int = typer.Argument(..., help="The key's id (from `keys list`).")) -> None:
    """Revoke a key; requests with it get 401 from then on."""
    from storage.keys import revoke_key

    with wiring.catalogue(settings_of(ctx)) as cat:
        print_json(revoke_key(cat, key_id).to_dict())
