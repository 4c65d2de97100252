"""`scpipe whatif`: the logged outcome of an episode beside each algorithm's replay."""

from __future__ import annotations

import difflib
import hashlib
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import polars as pl

from scpipeline.common import outcome_frames
from scpipeline.contract import vocabulary
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params
from scpipeline.core.types import Rollout
from scpipeline.replay import closedloop, inputs, run
from scpipeline.store import Store, episode_filter

__all__ = [
    "EpisodeRuns",
    "ReplayRun",
    "WhatIfError",
    "episode_runs",
    "episode_whatif",
    "list_episodes",
    "plot_episode",
    "plot_name",
    "plot_set",
    "select_episodes",
    "set_whatif",
    "where_filter",
]

SHOWN = (
    "leader",
    "tta_s",
    "full_stop",
    "danger",
    "aeb",
    "collision",
    "pet_s",
    "lag_distance_m",
    "lag_speed_mps",
    "fidelity_m",
    "invalid_reason",
)


class WhatIfError(ValueError):
    """A question the store cannot answer (unknown episode, bad condition, no replays)."""


#: The words a ``--where`` condition may use besides the episodes' columns.
WHERE_KEYWORDS = frozenset(
    "AND OR NOT IS NULL TRUE FALSE IN BETWEEN LIKE ILIKE CASE WHEN THEN ELSE END".split()
)
#: The (pure, scalar) functions a ``--where`` condition may call.
WHERE_FUNCTIONS = frozenset(
    "ABS ROUND FLOOR CEIL CEILING SQRT LOWER UPPER LENGTH COALESCE NULLIF".split()
)
#: Words of queries and statements, named in the refusal of a ``--where`` that holds one.
_QUERY_WORDS = frozenset(
    "SELECT FROM WITH JOIN UNION EXCEPT INTERSECT EXISTS VALUES TABLE INTO INSERT UPDATE "
    "DELETE DROP CREATE ALTER COPY ATTACH PRAGMA LIMIT OFFSET ORDER GROUP HAVING OVER".split()
)
#: The longest ``--where`` condition, in characters, and the most operators it may hold
#: (AND, OR, NOT, comparisons, arithmetic, IS, IN, LIKE, BETWEEN), and how deep its
#: parentheses may nest: checked before the condition is parsed, whose cost grows with the
#: cube of its operators (150 parse in well under a second; thousands take minutes, and a
#: chain of ten thousand overflows the parser's stack).
WHERE_MAX_CHARS = 10_000
WHERE_MAX_OPERATORS = 150
WHERE_MAX_DEPTH = 32
#: The operator words :data:`WHERE_MAX_OPERATORS` counts (besides the operator symbols).
_OPERATOR_WORDS = frozenset("AND OR NOT IS IN LIKE ILIKE BETWEEN".split())
#: A refused condition up to this long is shown whole in its error; a longer one by its
#: first ``_SHOWN_CHARS`` characters and its length.
_SHOWN_WHOLE = 200
_SHOWN_CHARS = 100
_WHERE_TOKEN = re.compile(
    r"""(?P<space>\s+)
    |(?P<string>'(?:[^']|'')*')
    |(?P<quoted>"(?:[^"]|"")+")
    |(?P<comment>--|/\*|\*/)
    |(?P<number>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)
    |(?P<word>[A-Za-z_][A-Za-z0-9_]*)
    |(?P<op><=|>=|<>|!=|=|<|>|\+|-|\*|/|%|\(|\)|,)""",
    re.VERBOSE,
)


def where_filter(where: str, columns: Sequence[str]) -> pl.Expr:
    """The polars expression of ``where``, a condition on the episodes' ``columns`` only.

    The condition is checked token by token before polars sees it: literals, the columns,
    comparison and arithmetic operators, parentheses, :data:`WHERE_KEYWORDS` and calls of
    :data:`WHERE_FUNCTIONS`. Anything else (a subquery, a table function such as
    ``read_csv``, another table, a comment, a semicolon, an unknown column) is refused with a
    :class:`WhatIfError` of one line, so no file is read and no query runs; only then is it
    parsed by ``pl.sql_expr`` (which parses an expression, not a query; it runs the
    subqueries it meets, so it never sees one here). A condition longer than
    :data:`WHERE_MAX_CHARS`, with more than :data:`WHERE_MAX_OPERATORS` operators or with
    parentheses nested deeper than :data:`WHERE_MAX_DEPTH` is refused before it is parsed.
    """
    if len(where) > WHERE_MAX_CHARS:
        raise _refused(
            where, f"the condition is {len(where):,} characters long; at most {WHERE_MAX_CHARS:,}"
        )
    known = set(columns)
    tokens = [(m.lastgroup or "", m.group()) for m in _where_tokens(where)]
    tokens = [(kind, text) for kind, text in tokens if kind != "space"]
    for i, (kind, text) in enumerate(tokens):
        called = i + 1 < len(tokens) and tokens[i + 1][1] == "("
        why = _token_refusal(kind, text, called, known)
        if why is not None:
            raise _refused(where, why)
    why = _size_refusal(tokens)
    if why is not None:
        raise _refused(where, why)
    try:
        expr = pl.sql_expr(where)
    except Exception as err:  # polars raises several error types for bad SQL
        raise _refused(where, " ".join(str(err).split())) from None
    outside = set(expr.meta.root_names()) - known
    if outside:
        name = sorted(outside)[0]
        raise _refused(where, f"unknown column {name!r}{_close_columns(name, known)}")
    return expr


def _token_refusal(kind: str, text: str, called: bool, known: set[str]) -> str | None:
    """Why a token cannot be in a ``--where`` condition (``called``: a ``(`` follows it);
    None if it can."""
    if kind == "comment":
        return "comments are not allowed"
    if kind == "quoted":
        name = text[1:-1].replace('""', '"')
        if called or name not in known:
            return f"unknown column {text}{_close_columns(name, known)}"
    if kind != "word":
        return None
    upper = text.upper()
    if upper in WHERE_KEYWORDS or (called and upper in WHERE_FUNCTIONS):
        return None
    if upper in _QUERY_WORDS:
        return f"{text} is not allowed: a condition on the episodes' columns, not a query"
    if called:
        return f"function {text}() is not allowed (only {', '.join(sorted(WHERE_FUNCTIONS))})"
    if text in known:
        return None
    return f"unknown column {text!r}{_close_columns(text, known)}"


def _close_columns(name: str, known: set[str]) -> str:
    """What follows "unknown column NAME": the close column names, if any."""
    close = difflib.get_close_matches(name, sorted(known), n=3)
    if close:
        return f" (did you mean {', '.join(close)}?)"
    return " (not a column of the episodes table)"


def _where_tokens(where: str) -> list[re.Match[str]]:
    """The tokens of ``where``; refused at the first character no token starts with."""
    out: list[re.Match[str]] = []
    pos = 0
    while pos < len(where):
        m = _WHERE_TOKEN.match(where, pos)
        if m is None:
            what = (
                "a string literal is not closed"
                if where[pos] in "'\""
                else (f"{where[pos]!r} is not allowed (one condition on the episodes' columns)")
            )
            raise _refused(where, f"at character {pos + 1}: {what}")
        out.append(m)
        pos = m.end()
    return out


def _size_refusal(tokens: Sequence[tuple[str, str]]) -> str | None:
    """Why a condition of these tokens is too large to parse (its operators, or the
    nesting of its parentheses); None if it is not."""
    operators = depth = deepest = 0
    for kind, text in tokens:
        if kind == "op" and text not in "(),":
            operators += 1
        elif kind == "word" and text.upper() in _OPERATOR_WORDS:
            operators += 1
        depth += (text == "(") - (text == ")")
        deepest = max(deepest, depth)
    if operators > WHERE_MAX_OPERATORS:
        return (
            f"the condition has {operators:,} operators (AND, OR, comparisons, arithmetic); "
            f"at most {WHERE_MAX_OPERATORS}"
        )
    if deepest > WHERE_MAX_DEPTH:
        return f"parentheses nested {deepest} deep; at most {WHERE_MAX_DEPTH}"
    return None


def _shown(where: str) -> str:
    """``where`` as a refusal quotes it: escaped, and abbreviated to its first characters
    (with its length) when it is long."""
    if len(where) <= _SHOWN_WHOLE:
        return repr(where)
    return f"{where[:_SHOWN_CHARS]!r}... ({len(where):,} characters)"


def _refused(where: str, why: str) -> WhatIfError:
    """The one-line error of a ``--where`` condition that cannot be evaluated; the
    condition (also where ``why`` repeats it, as polars' errors do) abbreviated."""
    if len(where) > _SHOWN_WHOLE:
        why = why.replace(where, "<the condition>")
    return WhatIfError(f"cannot evaluate --where {_shown(where)}: {why}")


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


def episode_whatif(store_dir: Path | str, episode_id: str) -> dict[str, Any]:
    """Logged outcome and every replay of one episode, as plain values."""
    # Only the episode's partition of each table is read.
    snap = Store(store_dir).snapshot()
    if "episodes" not in snap.tables():
        raise WhatIfError(f"store {store_dir} has no episodes (run scpipe ingest first)")
    row = snap.read("episodes", where=episode_filter("episodes", [episode_id]))
    if row.height == 0:
        raise WhatIfError(f"no episode {episode_id!r} in {store_dir}")
    logged = {k: _clean(v) for k, v in row.row(0, named=True).items()}
    replays: list[dict[str, Any]] = []
    if "replays" in snap.tables():
        sel = snap.read("replays", where=episode_filter("replays", [episode_id]))
        sel = sel.sort(["algorithm", "hv_mode"])
        replays = [{k: _clean(v) for k, v in r.items()} for r in sel.iter_rows(named=True)]
    return {"episode_id": episode_id, "logged": logged, "replays": replays}


def select_episodes(store_dir: Path | str, where: str | None) -> pl.DataFrame:
    """The rows of the ``episodes`` table matching ``where``, an SQL condition on its
    columns (e.g. ``algorithm = 'rss' AND danger``; None: every row), sorted by id."""
    eps = Store(store_dir).read("episodes")
    if eps.height == 0:
        raise WhatIfError(f"store {store_dir} has no episodes (run scpipe ingest first)")
    if where is None:
        return eps.sort("episode_id")
    expr = where_filter(where, eps.columns)
    try:
        chosen = eps.filter(expr)
    except Exception as err:  # polars raises several error types for bad SQL
        raise _refused(where, " ".join(str(err).split())) from None
    return chosen.sort("episode_id")


#: The columns ``scpipe episodes`` lists (``outcome`` is the outcome class).
LISTED = ("episode_id", "subject_id", "algorithm", "speed_bin", "initial_speed_kmh", "failed")


def list_episodes(store_dir: Path | str, where: str | None = None) -> list[dict[str, Any]]:
    """One dict per episode matching ``where`` (see :func:`select_episodes`): the
    ``LISTED`` columns the table has, the outcome class and the number of stored replays."""
    chosen = select_episodes(store_dir, where)
    classes = outcome_frames.outcome_class(chosen.to_pandas())
    counts: dict[str, int] = {}
    store = Store(store_dir)
    if "replays" in store.tables():
        per = store.scan("replays", ["episode_id"]).group_by("episode_id").len().collect()
        counts = dict(zip(per["episode_id"].to_list(), per["len"].to_list(), strict=True))
    cols = [c for c in LISTED if c in chosen.columns]
    rows = []
    for r, cls in zip(chosen.select(cols).iter_rows(named=True), list(classes), strict=True):
        row = {k: _clean(v) for k, v in r.items()}
        row["outcome"] = str(cls)
        row["replays"] = counts.get(str(r["episode_id"]), 0)
        rows.append(row)
    return rows


def set_whatif(store_dir: Path | str, where: str) -> dict[str, Any]:
    """Transitions (logged class -> replayed class) for the episodes matching ``where``,
    a condition on the columns of the ``episodes`` table (e.g. ``algorithm = 'rss' AND
    danger``; what it may hold: :func:`where_filter`)."""

    store = Store(store_dir)
    chosen = select_episodes(store_dir, where)
    if "replays" not in store.tables():
        raise WhatIfError(f"store {store_dir} has no replays (run scpipe replay first)")
    ids = chosen["episode_id"].to_list()
    reps = store.read("replays", where=episode_filter("replays", ids))
    table = outcome_frames.transition_table(chosen.to_pandas(), reps.to_pandas())
    classes = outcome_frames.outcome_class(chosen.to_pandas())
    episodes = [
        {"episode_id": e, "algorithm": a, "logged_class": c}
        for e, a, c in zip(ids, chosen["algorithm"].to_list(), list(classes), strict=True)
    ]
    return {
        "where": where,
        "n_episodes": len(ids),
        "transitions": table.to_dict(orient="records"),
        "episodes": episodes,
    }


@dataclass(frozen=True)
class ReplayRun:
    """One replay of an episode in the core: row 0 of ``rollout`` (recorded), its outcome
    (``Outcomes.row(0)``) and the crossing it ran on."""

    algorithm: str
    hv_mode: str
    rollout: Rollout
    outcome: dict[str, Any]
    crossing: Crossing


@dataclass(frozen=True)
class EpisodeRuns:
    """The logged run of an episode and the replays asked for: ``logged`` is its
    ``episodes`` row (empty if none), ``samples`` every logged sample from spawn, sorted
    by ``k`` (``t_s`` from switch-on)."""

    episode_id: str
    logged: dict[str, Any]
    samples: pl.DataFrame
    replays: list[ReplayRun]


def episode_runs(
    store_dir: Path | str,
    episode_id: str,
    params: Params,
    runs: Sequence[tuple[str, str]] | None = None,
) -> EpisodeRuns:
    """The logged samples of one episode and a fresh replay of it in the core for each
    ``(algorithm, hv_mode)`` of ``runs`` (default: every algorithm and HV mode)."""
    store = Store(store_dir)
    if "samples" not in store.tables():
        raise WhatIfError(f"store {store_dir} has no samples")
    # Only the episode's partition is read.
    s = store.read("samples", where=episode_filter("samples", [episode_id])).sort("k")
    if s.height == 0:
        raise WhatIfError(f"no samples for episode {episode_id!r}")
    eps = store.read("episodes", where=episode_filter("episodes", [episode_id]))
    logged = eps.row(0, named=True) if eps.height else {}
    if runs is None:
        modes = closedloop.store_modes(store.tables())
        runs = [(a, m) for a in vocabulary.ALGORITHMS for m in modes]
    replays: list[ReplayRun] = []
    drivers_of = {m for _, m in runs}
    one = (
        inputs.load_episodes(store, params, only=[episode_id], drivers_of=drivers_of)
        if runs
        else None
    )
    if one is not None and one.n and eps.height:
        if one.n > 1:
            raise WhatIfError(
                f"episode {episode_id!r} is a real-data pair (replayed in both roles), "
                "which is not drawn"
            )
        for alg, mode in runs:
            r, out, crossing = run.replay_batch(one, alg, mode, params)
            replays.append(ReplayRun(alg, mode, r, out.row(0), crossing))
    return EpisodeRuns(episode_id, logged, s, replays)


def plot_episode(store_dir: Path | str, episode_id: str, path: Path, params: Params) -> Path:
    """Fig. 11 for the logged run and the replays of each algorithm (both HV modes)."""
    # Imported here: matplotlib is for the figures only, not for every what-if question.
    from scpipeline.viz import interaction

    runs = episode_runs(store_dir, episode_id, params)
    s = runs.samples.filter(pl.col("t_s") >= -1e-9)
    logged = runs.logged
    traces = [
        interaction.InteractionTrace(
            title=f"logged {episode_id}",
            algorithm=str(logged.get("algorithm", "")),
            tta_s=logged.get("tta_s"),
            initial_speed_kmh=logged.get("initial_speed_kmh"),
            t=s["t_s"].to_numpy(),
            av_dist=s["av_dist"].to_numpy(),
            hv_dist=s["hv_dist"].to_numpy(),
            av_speed=s["av_speed"].to_numpy(),
            hv_speed=s["hv_speed"].to_numpy(),
            av_cmd=s["av_accel"].to_numpy(),
            av_accel=s["av_accel"].to_numpy(),
            visibility=s["visibility"].to_numpy(),
            hidden=s["in_blind_zone"].to_numpy().astype(bool),
        )
    ]
    for rep in runs.replays:
        traces.append(
            interaction.trace_of(
                rep.rollout,
                0,
                rep.crossing,
                params,
                f"replay, HV {rep.hv_mode}",
                rep.algorithm,
                rep.outcome,
            )
        )
    return interaction.interaction_figure(traces, path)


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def plot_name(episode_id: str) -> str:
    """A PNG file name for an episode that stays in its folder whatever the id holds: the
    id with other characters than ``A-Za-z0-9._-`` as ``_``, then 8 hex digits of its
    SHA-256 (ids that sanitise alike still get their own files)."""
    stem = _UNSAFE.sub("_", episode_id).lstrip(".")[:80] or "episode"
    return f"{stem}.{hashlib.sha256(episode_id.encode('utf-8')).hexdigest()[:8]}.png"


def plot_set(store_dir: Path | str, where: str, folder: Path, params: Params) -> list[Path]:
    """:func:`plot_episode` for each episode matching ``where``, as ``folder/<plot_name>``
    (the folder created); the paths written, in episode order."""
    ids = [str(e) for e in select_episodes(store_dir, where)["episode_id"].to_list()]
    folder.mkdir(parents=True, exist_ok=True)
    root = folder.resolve()
    out = []
    for eid in ids:
        path = root / plot_name(eid)
        if path.parent != root:
            raise WhatIfError(f"episode id {eid!r} gives no file name inside {folder}")
        out.append(plot_episode(store_dir, eid, path, params))
    return out
