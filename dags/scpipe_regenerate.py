"""Regenerate the study report when raw files arrive, and daily (Airflow 3, ``airflow.sdk``).

find_new_files -> anything_new (short-circuit) -> recordings -> ingest_file.expand(path=...)
(one mapped task per new/changed recording, all at once) -> ingest_questionnaires ->
store_changed (short-circuit) -> plan_shards -> replay_shard.expand(shard=...) ->
build_report -> publish.

Every task calls a plain function of :mod:`scpipeline.app.tasks` (the library, never the
CLI); see dags/README.md for settings, scheduling, idempotence and scaling out.
"""

from __future__ import annotations

import os
from datetime import timedelta
from pathlib import Path
from typing import Any

import pendulum
from airflow.providers.standard.triggers.file import FileDeleteTrigger
from airflow.sdk import (
    Asset,
    AssetOrTimeSchedule,
    AssetWatcher,
    CronTriggerTimetable,
    Param,
    dag,
    get_current_context,
    task,
)

from scpipeline.app import tasks as pt

DEFAULTS = pt.env_defaults()
SCHEDULE = os.environ.get("SCPIPE_SCHEDULE", "@daily").strip()
WATCH = os.environ.get("SCPIPE_WATCH", "1").strip().lower() not in ("0", "false", "no", "")
WATCH_INTERVAL_S = float(os.environ.get("SCPIPE_WATCH_INTERVAL_S", "60"))
TIMEZONE = os.environ.get("SCPIPE_TIMEZONE", "UTC")

_raw = Path(DEFAULTS["raw"]).expanduser().absolute()
#: The raw folder as an asset. An event on it (a producer task with ``outlets=[RAW]``, the
#: REST API ``POST /api/v2/assets/events``, or the watcher: ``touch RAW/.scpipe-ready``)
#: starts a run; so does the daily timetable.
RAW = Asset(
    name="scpipe_raw",
    uri=_raw.as_uri(),
    watchers=(
        [
            AssetWatcher(
                name="scpipe_raw_ready",
                trigger=FileDeleteTrigger(
                    filepath=str(_raw / pt.READY_MARKER), poke_interval=WATCH_INTERVAL_S
                ),
            )
        ]
        if WATCH
        else []
    ),
)

if SCHEDULE.lower() in ("", "none", "asset"):
    schedule: Any = RAW
else:
    schedule = AssetOrTimeSchedule(
        timetable=CronTriggerTimetable(SCHEDULE, timezone=TIMEZONE), assets=RAW
    )

NONE_FAILED = "none_failed"


def _cfg() -> pt.Config:
    return pt.config_from(get_current_context()["params"])


@dag(
    dag_id="scpipe_regenerate",
    schedule=schedule,
    start_date=pendulum.datetime(2026, 1, 1, tz=TIMEZONE),
    catchup=False,
    # The store takes concurrent writers, but two runs would replay and report the same
    # changes twice: one run at a time.
    max_active_runs=1,
    default_args={
        "retries": 2,
        "retry_delay": timedelta(minutes=2),
        "retry_exponential_backoff": True,
    },
    params={
        "raw": Param(DEFAULTS["raw"], type="string", description="raw folder (SCPIPE_RAW)"),
        "store": Param(DEFAULTS["store"], type="string", description="store (SCPIPE_STORE)"),
        "reports": Param(
            DEFAULTS["reports"], type="string", description="reports folder (SCPIPE_REPORTS)"
        ),
        "shards": Param(DEFAULTS["shards"], type="integer", minimum=1, maximum=1024),
        "min_age_s": Param(
            DEFAULTS["min_age_s"],
            type="number",
            minimum=0,
            description="files modified more recently are left for the next run",
        ),
        "keep_reports": Param(DEFAULTS["keep_reports"], type="integer", minimum=1),
        "params_file": Param(
            DEFAULTS["params_file"], type="string", description="TOML parameter file or empty"
        ),
        "force": Param(
            False, type="boolean", description="re-ingest every recording and rebuild the report"
        ),
    },
    tags=["scpipeline"],
    doc_md=__doc__,
)
def scpipe_regenerate() -> None:
    @task
    def find_new_files() -> dict[str, Any]:
        ctx = get_current_context()
        cfg = pt.config_from(ctx["params"])
        return pt.find_new_files(cfg, force=bool(ctx["params"].get("force"))).to_dict()

    @task.short_circuit
    def anything_new(plan: dict[str, Any]) -> bool:
        return bool(plan["changed"] or get_current_context()["params"].get("force"))

    @task
    def recordings(plan: dict[str, Any]) -> list[str]:
        return list(plan["logs"])  # (a mapped task cannot expand over a key of a dict XCom)

    # Mapped ingests run concurrently: each commits its own part of the store (no lock).
    @task(map_index_template="{{ source_name }}")
    def ingest_file(path: str) -> dict[str, Any]:
        get_current_context()["source_name"] = Path(path).name  # type: ignore[typeddict-unknown-key]
        return pt.ingest_file(_cfg(), path)

    @task(trigger_rule=NONE_FAILED)
    def ingest_questionnaires() -> list[dict[str, Any]]:
        return pt.ingest_questionnaires(_cfg())

    @task.short_circuit(trigger_rule=NONE_FAILED)
    def store_changed() -> bool:
        ctx = get_current_context()
        return pt.store_changed(_cfg(), force=bool(ctx["params"].get("force")))

    @task
    def plan_shards() -> list[list[int]]:
        return pt.plan_shards(_cfg())

    # Each shard reads only its own buckets of the store and commits its own part.
    @task
    def replay_shard(shard: list[int]) -> dict[str, Any]:
        return pt.replay_shard(_cfg(), shard)

    @task
    def build_report(_replays: list[dict[str, Any]]) -> dict[str, Any]:
        return pt.build_report(_cfg(), get_current_context()["run_id"])

    @task
    def publish(built: dict[str, Any]) -> str:
        return pt.publish(_cfg(), built["name"])

    plan = find_new_files()
    new = recordings(plan)
    anything_new(plan) >> new
    ingested = ingest_file.expand(path=new)
    questionnaires = ingest_questionnaires()
    ingested >> questionnaires
    gate = store_changed()
    questionnaires >> gate
    shards = plan_shards()
    gate >> shards
    replays = replay_shard.expand(shard=shards)
    publish(build_report(replays))


scpipe_regenerate()
