"""Plain functions behind the Airflow DAG ``dags/scpipe_regenerate.py`` (no Airflow import).

Each function is one DAG task, so it can be unit-tested (and run by hand) without Airflow:

- :func:`find_new_files`: raw files that are new or changed against the store's manifest
  (``Store.parts()`` entries hold ``path`` and ``sha256``), plus whether anything at all has to
  be redone (see "When is there nothing to do" below);
- :func:`ingest_file`: ingest one recording (a quarantined file is a success with a warning;
  only infrastructure errors raise, so that Airflow retries them);
- :func:`ingest_questionnaires`: the ``subjects*.csv`` then ``ratings*.csv`` files of the raw
  folder (after the recordings: ratings are checked against the episodes in the store);
- :func:`plan_shards` / :func:`replay_shard`: the counterfactual replays, one shard each;
- :func:`build_report`: the report of the store, into ``REPORTS/<run-id>/``;
- :func:`publish`: atomically point ``REPORTS/latest`` at it (``os.replace`` of a symlink).

When is there nothing to do
---------------------------
The run has work when a raw file is new or changed (its sha256 differs from the store's
manifest entry for its path), or when the store's content differs from the one the published
report was built from (``REPORTS/latest/.scpipe-build.json`` records a digest of the store's
manifest entries). The second rule makes the pipeline converge after a run that ingested files
and then failed before publishing. Otherwise everything downstream is skipped: the store, the
reports and ``latest`` stay byte-for-byte as they were.

Files that the ingest reads but writes no part for (``skipped``: not a study log; ``failed``:
unreadable as a log) are remembered, with their sha256, in ``REPORTS/.scpipe-state.json``, so
they are not retried until their content changes. The same file caches the sha256 of every
raw file under its (size, mtime) so that a daily run does not re-hash the whole study.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from scpipeline.common import paramfile
from scpipeline.core.params import Params
from scpipeline.ingest.pipeline import (
    FileReport,
    IngestSummary,
    expand_paths,
    ingest,
)
from scpipeline.ingest.sources import sha256 as _sha256
from scpipeline.replay import replay
from scpipeline.report import build as report_build
from scpipeline.store import Store

__all__ = [
    "BUILD_INFO",
    "READY_MARKER",
    "STATE_FILE",
    "Config",
    "InfrastructureError",
    "Plan",
    "build_report",
    "classify",
    "config_from",
    "find_new_files",
    "ingest_file",
    "ingest_questionnaires",
    "plan_shards",
    "publish",
    "replay_shard",
    "store_changed",
    "store_digest",
]

log = logging.getLogger(__name__)

#: Written into every report directory built by :func:`build_report`.
BUILD_INFO = ".scpipe-build.json"
#: The ingest state (hash cache, files read but not ingested), in the reports folder.
STATE_FILE = ".scpipe-state.json"
#: Touching ``RAW/.scpipe-ready`` triggers the DAG through the raw folder's asset watcher.
READY_MARKER = ".scpipe-ready"
LATEST = "latest"
STATE_VERSION = 1

_SAFE_RE = re.compile(r"[^A-Za-z0-9._-]+")
_T = TypeVar("_T")


class InfrastructureError(RuntimeError):
    """Not the data's fault (store unwritable, file unreadable): retry."""


# ------------------------------------------------------------------------------ config


@dataclass(frozen=True)
class Config:
    raw: Path
    store: Path | str  # a folder, or a URL (s3://...): docs/store.md
    reports: Path
    shards: int
    min_age_s: float = 0.0
    keep_reports: int = 10
    params_file: Path | None = None

    def params(self) -> Params:
        return paramfile.load(self.params_file)

    def to_dict(self) -> dict[str, Any]:
        return {
            "raw": str(self.raw),
            "store": str(self.store),
            "reports": str(self.reports),
            "shards": self.shards,
            "min_age_s": self.min_age_s,
            "keep_reports": self.keep_reports,
            "params_file": str(self.params_file) if self.params_file else "",
        }


def _home(env: Mapping[str, str]) -> Path:
    return Path(env.get("SCPIPE_HOME") or Path.home() / "scpipe").expanduser()


def env_defaults(env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The defaults of every setting from the ``SCPIPE_*`` environment variables.

    ``SCPIPE_RAW``, ``SCPIPE_STORE``, ``SCPIPE_REPORTS`` default to ``raw/``, ``store/``,
    ``reports/`` under ``SCPIPE_HOME`` (default ``~/scpipe``); ``SCPIPE_SHARDS`` to 4,
    ``SCPIPE_MIN_AGE_S`` to 120, ``SCPIPE_KEEP_REPORTS`` to 10, ``SCPIPE_PARAMS`` (a TOML
    parameter file) to none.
    """
    env = os.environ if env is None else env
    home = _home(env)
    return {
        "raw": env.get("SCPIPE_RAW") or str(home / "raw"),
        "store": env.get("SCPIPE_STORE") or str(home / "store"),
        "reports": env.get("SCPIPE_REPORTS") or str(home / "reports"),
        "shards": int(env.get("SCPIPE_SHARDS") or 4),
        "min_age_s": float(env.get("SCPIPE_MIN_AGE_S") or 120),
        "keep_reports": int(env.get("SCPIPE_KEEP_REPORTS") or 10),
        "params_file": env.get("SCPIPE_PARAMS") or "",
    }


def config_from(
    params: Mapping[str, Any] | None = None, env: Mapping[str, str] | None = None
) -> Config:
    """DAG params (a value of ``None`` or ``""`` means "not given") over environment defaults."""
    values = env_defaults(env)
    for k, v in (params or {}).items():
        if k in values and v is not None and v != "":
            values[k] = v
    shards = int(values["shards"])
    if shards < 1:
        raise ValueError(f"shards must be at least 1, got {shards}")
    return Config(
        raw=Path(values["raw"]).expanduser().absolute(),
        store=_store_location(str(values["store"])),
        reports=Path(values["reports"]).expanduser().absolute(),
        shards=shards,
        min_age_s=float(values["min_age_s"]),
        keep_reports=max(1, int(values["keep_reports"])),
        params_file=Path(values["params_file"]).expanduser() if values["params_file"] else None,
    )


def _store_location(text: str) -> Path | str:
    """A store URL as given (a ``Path`` would fold its ``//``), a folder made absolute."""
    return text.rstrip("/") if "://" in text else Path(text).expanduser().absolute()


# ------------------------------------------------------------------------------ helpers


def classify(path: Path) -> str:
    """``ratings`` / ``subjects`` for the questionnaire CSVs (by name: ``ratings*.csv``,
    ``subjects*.csv``, any case), else ``log`` (the ingest decides what it really is)."""
    name = path.name.lower()
    if path.is_file() and name.endswith(".csv"):
        for kind in ("subjects", "ratings"):
            if name.startswith(kind):
                return kind
    return "log"


def _write_json_atomic(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)


@contextlib.contextmanager
def _state(reports: Path) -> Iterator[dict[str, Any]]:
    """Read-modify-write the state file under an exclusive (blocking) ``flock``."""
    reports.mkdir(parents=True, exist_ok=True)
    path = reports / STATE_FILE
    with open(reports / f"{STATE_FILE}.lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            state = _read_state(path)
            before = json.dumps(state, sort_keys=True)
            yield state
            if json.dumps(state, sort_keys=True) != before:
                _write_json_atomic(path, state)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _read_state(path: Path) -> dict[str, Any]:
    empty: dict[str, Any] = {"version": STATE_VERSION, "hashes": {}, "not_ingested": {}}
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return empty
    except ValueError:
        log.warning("%s is not valid JSON: starting from an empty state", path)
        return empty
    if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
        return empty
    state.setdefault("hashes", {})
    state.setdefault("not_ingested", {})
    return state


def _stat_signature(path: Path) -> list[Any]:
    """What must not change for a cached sha256 to stay valid (a folder: all its files)."""
    files = sorted(q for q in path.rglob("*") if q.is_file()) if path.is_dir() else [path]
    sig: list[Any] = []
    for q in files:
        st = q.stat()
        sig.append([str(q.relative_to(path)) if path.is_dir() else "", st.st_size, st.st_mtime_ns])
    return sig


def _newest_mtime(path: Path) -> float:
    if path.is_dir():
        return max((q.stat().st_mtime for q in path.rglob("*") if q.is_file()), default=0.0)
    return path.stat().st_mtime


def store_digest(store_dir: Path | str) -> str:
    """sha256 of the store's manifest entries (``""`` if there is no store yet)."""
    if not Store.exists(store_dir):
        return ""
    parts = Store(store_dir).parts()
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def _published_digest(reports: Path) -> str | None:
    try:
        info = json.loads((reports / LATEST / BUILD_INFO).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    digest = info.get("store_digest") if isinstance(info, dict) else None
    return digest if isinstance(digest, str) else None


# ------------------------------------------------------------------------------ tasks


@dataclass
class Plan:
    """What :func:`find_new_files` found (``to_dict`` is the XCom value)."""

    logs: list[str]
    questionnaires: list[str]  # changed ones (all are re-ingested when the run has work)
    deferred: list[str]  # younger than min_age_s: maybe still being copied
    reasons: list[str]
    changed: bool

    def to_dict(self) -> dict[str, Any]:
        return {
            "logs": self.logs,
            "questionnaires": self.questionnaires,
            "deferred": self.deferred,
            "reasons": self.reasons,
            "changed": self.changed,
        }


def find_new_files(cfg: Config, *, force: bool = False, now: float | None = None) -> Plan:
    """Raw files (recordings and questionnaire CSVs) whose content the store does not hold.

    Compared by path and sha256 with ``Store(cfg.store).parts()``; files the ingest already
    read without writing a part (state file) count as known while their sha256 is unchanged.
    ``force``: every recording counts as new (e.g. after changing the parameters).
    Raises :class:`FileNotFoundError` if the raw folder does not exist (a configuration error).
    """
    if not cfg.raw.is_dir():
        raise FileNotFoundError(f"raw folder {cfg.raw} does not exist (SCPIPE_RAW / param raw)")
    now = time.time() if now is None else now
    known: dict[str, str] = {}
    if Store.exists(cfg.store):
        for entry in Store(cfg.store).parts().values():
            if isinstance(entry.get("path"), str) and isinstance(entry.get("sha256"), str):
                known[entry["path"]] = entry["sha256"]
    logs: list[str] = []
    questionnaires: list[str] = []
    deferred: list[str] = []
    with _state(cfg.reports) as state:
        hashes: dict[str, Any] = state["hashes"]
        seen: set[str] = set()
        for src in expand_paths([cfg.raw]):
            key = str(src)
            try:
                if now - _newest_mtime(src) < cfg.min_age_s:
                    deferred.append(key)
                    continue
                sig = _stat_signature(src)
                cached = hashes.get(key)
                if isinstance(cached, dict) and cached.get("sig") == sig:
                    sha = str(cached["sha256"])
                else:
                    sha, _size = _sha256(src)
                    hashes[key] = {"sig": sig, "sha256": sha}
            except FileNotFoundError:
                continue  # vanished while we looked: the next run sees what is there
            seen.add(key)
            kind = classify(src)
            skipped = state["not_ingested"].get(key)
            if known.get(key) == sha and not (force and kind == "log"):
                continue
            if isinstance(skipped, dict) and skipped.get("sha256") == sha and not force:
                continue
            (logs if kind == "log" else questionnaires).append(key)
        for gone in set(hashes) - seen - set(deferred):
            del hashes[gone]
    reasons = []
    if logs:
        reasons.append(f"{len(logs)} new or changed recording(s)")
    if questionnaires:
        reasons.append(f"{len(questionnaires)} new or changed questionnaire file(s)")
    digest = store_digest(cfg.store)
    if not reasons and digest and digest != _published_digest(cfg.reports):
        reasons.append("the store differs from the published report's")
    if deferred:
        log.warning(
            "deferred %d file(s) modified less than %s s ago (maybe still being copied): %s",
            len(deferred),
            cfg.min_age_s,
            ", ".join(deferred),
        )
    plan = Plan(logs, questionnaires, deferred, reasons, changed=bool(reasons))
    log.info("plan: %s", "; ".join(reasons) if reasons else "nothing new")
    return plan


def _log_summary(what: str, problems: list[str], warnings: list[str]) -> None:
    for p in problems[:50]:
        log.warning("%s: quarantined: %s", what, p)
    if len(problems) > 50:
        log.warning("%s: ... and %d more quarantined problems", what, len(problems) - 50)
    for w in warnings[:50]:
        log.warning("%s: %s", what, w)


def ingest_file(cfg: Config, path: str) -> dict[str, Any]:
    """Ingest one recording into the store.

    Returns the file's report (``status``, ``episodes``, ``quarantined``, ``exit_code``...).
    Quarantined problems (``exit_code`` 1) are logged as warnings, not raised: the good
    episodes are in the store and the problems in its ``quarantine`` table. A file the ingest
    reads but does not store (``skipped`` / ``failed``) is remembered in the state file.
    Raises :class:`InfrastructureError` when the store cannot be written or the file cannot
    be read (so the task is retried), ``IngestError`` for an unusable store.
    """
    src = Path(path)
    # No lock: ingests of other files (other mapped tasks) commit into the store at once.
    summary = ingest([src], cfg.store, params=cfg.params())
    if not summary.files:  # the file vanished before expand_paths saw it
        log.warning("%s: no such file any more; nothing ingested", src)
        return {"path": path, "status": "gone", "exit_code": 0}
    rep = summary.files[0]
    if rep.status == "failed":
        if rep.reason.startswith(("cannot write to the store", "cannot read")):
            raise InfrastructureError(f"{src}: {rep.reason}")
        if rep.reason.startswith("no such file"):
            log.warning("%s: vanished before it was read; nothing ingested", src)
            return {"path": path, "status": "gone", "exit_code": 0}
    if rep.status in ("skipped", "failed", "refused"):
        try:
            sha, _size = _sha256(src)
        except OSError as exc:
            raise InfrastructureError(f"{src}: cannot read: {exc}") from exc
        with _state(cfg.reports) as state:
            state["not_ingested"][str(src)] = {
                "sha256": sha,
                "status": rep.status,
                "reason": rep.reason,
            }
        if _not_a_log(rep.status, rep.reason):
            # the raw folder's other files (truth.parquet, a README): skipped, as dags/README.md
            # says, and nothing of them is quarantined
            log.info(
                "%s: skipped, not a study log (%s); not retried until it changes", src, rep.reason
            )
            return _file_result(path, rep, summary.exit_code)
        log.warning("%s: %s (%s); not retried until it changes", src, rep.status, rep.reason)
    else:
        with _state(cfg.reports) as state:
            state["not_ingested"].pop(str(src), None)
    _log_summary(str(src), rep.problems, rep.warnings + summary.warnings)
    return _file_result(path, rep, summary.exit_code)


def _not_a_log(status: str, reason: str) -> bool:
    """A file the ingest did not take because it is no log at all (skipped in a folder,
    refused when named), not one that is a damaged or refused log."""
    return status == "skipped" or (status == "refused" and reason.startswith("not a log"))


def _file_result(path: str, rep: FileReport, exit_code: int) -> dict[str, Any]:
    """What :func:`ingest_file` returns for one file's report ``rep``."""
    return {
        "path": path,
        "status": rep.status,
        "episodes": rep.episodes,
        "quarantined": rep.quarantined,
        "reason": rep.reason,
        "exit_code": exit_code,
    }


def ingest_questionnaires(cfg: Config) -> list[dict[str, Any]]:
    """Ingest every ``subjects*.csv``, then every ``ratings*.csv`` of the raw folder.

    Run after all recordings (ratings are checked against the store's episodes, and are
    re-checked whenever those change); unchanged files change nothing in the store.
    """
    files = [q for q in expand_paths([cfg.raw]) if classify(q) != "log"]
    order = sorted(files, key=lambda q: (classify(q) != "subjects", str(q)))
    out = []
    for q in order:
        kind = classify(q)

        def run(q: Path = q, kind: str = kind) -> IngestSummary:
            return ingest(
                [],
                cfg.store,
                ratings=q if kind == "ratings" else None,
                subjects=q if kind == "subjects" else None,
                params=cfg.params(),
            )

        summary = run()
        rep = summary.files[0]
        if rep.status == "failed" and not rep.reason.startswith("unexpected error"):
            raise InfrastructureError(f"{q}: {rep.reason}")
        _log_summary(str(q), rep.problems, rep.warnings + summary.warnings)
        out.append(
            {
                "path": str(q),
                "kind": kind,
                "status": rep.status,
                "quarantined": rep.quarantined,
                "exit_code": summary.exit_code,
            }
        )
    return out


def store_changed(cfg: Config, *, force: bool = False) -> bool:
    """Whether the store differs from what the published report was built from.

    Checked after the ingest: new files that added nothing (all skipped, or re-written with
    identical rows) leave the store as it was, and replay, report and publish are skipped.
    """
    digest = store_digest(cfg.store)
    changed = force or (bool(digest) and digest != _published_digest(cfg.reports))
    log.info("store %s the published report's", "differs from" if changed else "matches")
    return changed


def plan_shards(cfg: Config) -> list[list[int]]:
    """``[[0, n], [1, n], ...]`` for ``n = cfg.shards`` (the ``replay_shard`` map input)."""
    return [[i, cfg.shards] for i in range(cfg.shards)]


def replay_shard(cfg: Config, shard: tuple[int, int] | list[int]) -> dict[str, Any]:
    """Replay one shard (part ``replay:<i>/<n>``; identical results change nothing).

    The shard reads only its own partitions of the store (its buckets) and commits its own
    part, so the shards of a run replay at once, on any workers that reach the store.
    """
    i, n = int(shard[0]), int(shard[1])
    if not Store.exists(cfg.store):
        log.warning("no store at %s yet: nothing to replay", cfg.store)
        return {"shard": [i, n], "episodes": 0, "replays": 0}
    summary = replay(cfg.store, params=cfg.params(), shard=(i, n))
    return summary.to_dict()


def _safe_name(run_id: str) -> str:
    name = _SAFE_RE.sub("_", run_id).strip("._") or "run"
    return name[:120]


def build_report(cfg: Config, run_id: str) -> dict[str, Any]:
    """Build the report into ``REPORTS/<run-id>/`` (a fresh directory; not published yet).

    Built in a hidden temporary directory first, then renamed, so a half-built report never
    has its final name. Records the store's digest in ``<dir>/.scpipe-build.json``.
    """
    cfg.reports.mkdir(parents=True, exist_ok=True)
    digest = store_digest(cfg.store)
    tmp = cfg.reports / f".tmp-{_safe_name(run_id)}-{uuid.uuid4().hex[:8]}"
    try:
        result = report_build.build_report(cfg.store, tmp, params=cfg.params())
        _write_json_atomic(
            tmp / BUILD_INFO,
            {"run_id": run_id, "store_digest": digest, "errors": list(result.errors)},
        )
        name = _safe_name(run_id)
        if (cfg.reports / name).exists():  # a re-run of this run id: never touch that one
            name = f"{name}-{uuid.uuid4().hex[:8]}"
        os.rename(tmp, cfg.reports / name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for err in result.errors:
        log.warning("report section failed: %s", err)
    return {"name": name, "dir": str(cfg.reports / name), "errors": list(result.errors)}


def publish(cfg: Config, name: str) -> str:
    """Point ``REPORTS/latest`` at ``REPORTS/<name>`` in one step; prune old reports.

    A temporary symlink is created next to ``latest`` and renamed over it (``os.replace``),
    so a reader sees either the old report or the new one, never a missing or mixed one.
    Keeps the newest ``cfg.keep_reports`` built reports (always the published one).
    """
    target = cfg.reports / name
    if not (target / "index.html").is_file():
        raise InfrastructureError(f"{target} has no index.html: not publishing it")
    latest = cfg.reports / LATEST
    if latest.exists() and not latest.is_symlink():
        raise InfrastructureError(f"{latest} exists and is not a symlink: move it away")
    tmp = cfg.reports / f".{LATEST}-{uuid.uuid4().hex[:8]}"
    os.symlink(name, tmp)  # relative: the reports folder can be moved or mounted elsewhere
    try:
        os.replace(tmp, latest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _prune(cfg.reports, keep=cfg.keep_reports, current=name)
    log.info("published %s as %s", target, latest)
    return str(target)


def _prune(reports: Path, *, keep: int, current: str) -> None:
    built = [d for d in reports.iterdir() if d.is_dir() and not d.is_symlink()]
    ours = [d for d in built if (d / BUILD_INFO).is_file() and not d.name.startswith(".")]
    ours.sort(key=lambda d: (d.stat().st_mtime, d.name), reverse=True)
    for old in ours[keep:]:
        if old.name != current:
            shutil.rmtree(old, ignore_errors=True)
    day = 24 * 3600.0
    for d in built:  # temporary build dirs of crashed builds
        if d.name.startswith(".tmp-") and time.time() - d.stat().st_mtime > day:
            shutil.rmtree(d, ignore_errors=True)
