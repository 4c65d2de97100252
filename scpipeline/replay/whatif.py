"""`scpipe whatif`: the logged outcome of an episode beside each algorithm's replay."""

from __future__ import annotations

import difflib
import hashlib
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd
import polars as pl

from scpipeline.common import outcome_frames, replay_status
from scpipeline.core.params import Params
from scpipeline.replay import stored
from scpipeline.store import Snapshot, Store, episode_filter

if TYPE_CHECKING:
    # Loaded for the figures only (matplotlib): not for every what-if question.
    from scpipeline.viz import interaction

__all__ = [
    "WhatIfError",
    "episode_whatif",
    "figure_traces",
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


def _snapshot(store_dir: Path | str) -> Snapshot:
    """The store's state to answer from (one snapshot for every table read)."""
    return Store(store_dir).snapshot()


def _episode(
    snap: Snapshot, store_dir: Path | str, episode_id: str, *, steps: bool, known: Sequence[Params]
) -> stored.EpisodeReplays:
    """:func:`stored.episode_replays`, its failures as :class:`WhatIfError`."""
    if "episodes" not in snap.tables():
        raise WhatIfError(f"store {store_dir} has no episodes (run scpipe ingest first)")
    try:
        return stored.episode_replays(snap, episode_id, steps=steps, known=known)
    except KeyError:
        raise WhatIfError(f"no episode {episode_id!r} in {store_dir}") from None
    except stored.ReplayMismatch as exc:
        raise WhatIfError(str(exc)) from None


def episode_whatif(store_dir: Path | str, episode_id: str) -> dict[str, Any]:
    """Logged outcome and every current stored replay of one episode, as plain values:
    each replay's row with ``invalid`` (its reason in ``invalid_reason``) and
    ``extrapolated_s``; ``invalid``: how many; ``stale``: the replays left out (made from a
    log the store no longer holds) and why; ``params``: the replays' parameter set. Only
    the episode's partition of each table is read."""
    er = _episode(_snapshot(store_dir), store_dir, episode_id, steps=False, known=())
    replays = [
        {**{k: _clean(v) for k, v in r.row.items()}, "invalid": bool(r.invalid_reason)}
        for r in er.runs
    ]
    return {
        "episode_id": episode_id,
        "logged": {k: _clean(v) for k, v in er.logged.items()},
        "replays": replays,
        "invalid": sum(r["invalid"] for r in replays),
        "stale": er.stale,
        "params": er.said,
        "params_hashes": er.params_hashes,
    }


def select_episodes(store_dir: Path | str, where: str | None) -> pl.DataFrame:
    """The rows of the ``episodes`` table matching ``where``, an SQL condition on its
    columns (e.g. ``algorithm = 'rss' AND danger``; None: every row), sorted by id."""
    return _matching(_episodes(_snapshot(store_dir), store_dir), where)


def _episodes(snap: Snapshot, store_dir: Path | str) -> pl.DataFrame:
    """The ``episodes`` table (refused when the store has none)."""
    eps = snap.read("episodes") if "episodes" in snap.tables() else pl.DataFrame()
    if eps.height == 0:
        raise WhatIfError(f"store {store_dir} has no episodes (run scpipe ingest first)")
    return eps


def _matching(eps: pl.DataFrame, where: str | None) -> pl.DataFrame:
    """The rows of ``eps`` matching ``where`` (on its columns; None: all), sorted by id."""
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
#: The columns ``list_episodes`` adds to the episodes' own, which a condition may use too:
#: the episode's valid stored replays and its invalid ones.
REPLAY_COUNTS = ("replays", "invalid_replays")


def list_episodes(store_dir: Path | str, where: str | None = None) -> list[dict[str, Any]]:
    """One dict per episode matching ``where`` (see :func:`select_episodes`; it may also
    use :data:`REPLAY_COUNTS`): the ``LISTED`` columns the table has, the outcome class, the
    number of valid stored replays (``replays``) and of invalid ones."""
    store = Store(store_dir)
    eps = store.read("episodes")
    if eps.height == 0:
        raise WhatIfError(f"store {store_dir} has no episodes (run scpipe ingest first)")
    counts = pl.DataFrame(
        schema={"episode_id": eps.schema["episode_id"], **dict.fromkeys(REPLAY_COUNTS, pl.Int64)}
    )
    if "replays" in store.tables():
        bad = pl.col("invalid_reason").fill_null("") != ""
        counts = (
            # Read through the store (checked, one error line if damaged), then counted.
            store.read("replays", ["episode_id", "invalid_reason"], ordered=False)
            .group_by("episode_id")
            .agg(
                (~bad).sum().cast(pl.Int64).alias("replays"),
                bad.sum().cast(pl.Int64).alias("invalid_replays"),
            )
        )
    eps = eps.join(counts, on="episode_id", how="left").with_columns(
        pl.col(c).fill_null(0) for c in REPLAY_COUNTS
    )
    chosen = _matching(eps, where)
    classes = outcome_frames.outcome_class(chosen.to_pandas())
    cols = [c for c in (*LISTED, *REPLAY_COUNTS) if c in chosen.columns]
    rows = []
    for r, cls in zip(chosen.select(cols).iter_rows(named=True), list(classes), strict=True):
        row = {k: _clean(v) for k, v in r.items() if k not in REPLAY_COUNTS}
        row["outcome"] = str(cls)
        row.update({k: int(r[k]) for k in REPLAY_COUNTS})
        rows.append(row)
    return rows


def set_whatif(store_dir: Path | str, where: str, *, allow_mixed: bool = False) -> dict[str, Any]:
    """Transitions (logged class -> replayed class) for the episodes matching ``where``,
    a condition on the columns of the ``episodes`` table (e.g. ``algorithm = 'rss' AND
    danger``; what it may hold: :func:`where_filter`), over their current valid replays.

    Nothing is left out silently: ``invalid`` counts the invalid replays (by run, and each
    with its reason), ``stale`` those made from a log the store no longer holds. Replays of
    several parameter sets are refused (:class:`WhatIfError`) unless ``allow_mixed``: then
    each transition row names its set (``params_hash``)."""
    snap = _snapshot(store_dir)
    chosen = _matching(_episodes(snap, store_dir), where)
    if "replays" not in snap.tables():
        raise WhatIfError(f"store {store_dir} has no replays (run scpipe replay first)")
    ids = chosen["episode_id"].to_list()
    eps = chosen.to_pandas()
    reps = snap.read("replays", where=episode_filter("replays", ids)).to_pandas()
    current, stale = replay_status.split_stale(reps, eps, replay_status.log_txns(snap.records))
    hashes = replay_status.params_hashes(current)
    if len(hashes) > 1 and not allow_mixed:
        counts = current["params_hash"].astype(str).value_counts().to_dict()
        raise WhatIfError(replay_status.mixed_message("these replays", hashes, counts))
    tables = []
    for h in hashes or [""]:
        mine = current[current["params_hash"].astype(str) == h] if h else current
        t = outcome_frames.transition_table(eps, mine)
        tables.append(t.assign(params_hash=h) if len(hashes) > 1 else t)
    classes = outcome_frames.outcome_class(eps)
    episodes = [
        {"episode_id": e, "algorithm": a, "logged_class": c}
        for e, a, c in zip(ids, chosen["algorithm"].to_list(), list(classes), strict=True)
    ]
    return {
        "where": where,
        "n_episodes": len(ids),
        "params_hashes": hashes,
        "transitions": pd.concat(tables, ignore_index=True).to_dict(orient="records"),
        "invalid": _invalid(current),
        "stale": stale.to_dict(orient="records"),
        "episodes": episodes,
    }


def _invalid(replays: pd.DataFrame) -> dict[str, Any]:
    """The invalid replays among ``replays``: how many, per run, and each with its reason."""
    if replays.empty or "invalid_reason" not in replays.columns:
        return {"n": 0, "of": len(replays), "by_run": [], "replays": []}
    bad = replays[replays["invalid_reason"].fillna("").astype(str) != ""]
    by_run = bad.groupby(["algorithm", "hv_mode"]).size().rename("n").reset_index()
    cols = [c for c in ("episode_id", "algorithm", "hv_mode", "invalid_reason") if c in bad]
    return {
        "n": len(bad),
        "of": len(replays),
        "by_run": by_run.to_dict(orient="records"),
        "replays": bad[cols].sort_values(cols[:3]).to_dict(orient="records"),
    }


def _trace(run: stored.StoredRun) -> interaction.InteractionTrace:
    """A stored replay as a Fig. 11 column: its steps, its stored outcome in the title."""
    from scpipeline.viz import interaction

    st = run.steps
    row = run.row
    return interaction.InteractionTrace(
        title=f"replay, HV {run.hv_mode}",
        algorithm=run.algorithm,
        tta_s=row.get("tta_s"),
        initial_speed_kmh=row.get("initial_speed_kmh"),
        t=st["t_s"].to_numpy(),
        av_dist=st["av_dist"].to_numpy(),
        hv_dist=st["hv_dist"].to_numpy(),
        av_speed=st["av_speed"].to_numpy(),
        hv_speed=st["hv_speed"].to_numpy(),
        av_cmd=st["av_cmd"].to_numpy(),
        av_accel=st["av_accel"].to_numpy(),
        visibility=st["visibility"].to_numpy(),
        hidden=st["in_blind_zone"].fill_null(False).to_numpy().astype(bool),
        danger=row.get("danger"),
        full_stop=row.get("full_stop"),
        invalid_reason=run.invalid_reason,
        extrapolated_s=float(row.get("extrapolated_s") or 0.0),
    )


def figure_traces(
    store_dir: Path | str, episode_id: str, params: Params | None = None
) -> list[interaction.InteractionTrace]:
    """The columns of an episode's Fig. 11: the logged run, then every current stored
    replay (:func:`stored.episode_replays` with steps; ``params``: a set to recognise the
    replays' own by its hash when their part does not record it). Each column's numbers are
    the stored outcome's; an invalid replay carries its reason."""
    from scpipeline.viz import interaction

    known = (params,) if params is not None else ()
    er = _episode(_snapshot(store_dir), store_dir, episode_id, steps=True, known=known)
    if er.samples.height == 0:
        raise WhatIfError(f"no samples for episode {episode_id!r}")
    s = er.samples.filter(pl.col("t_s") >= -1e-9)
    logged = er.logged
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
            hidden=s["in_blind_zone"].fill_null(False).to_numpy().astype(bool),
            danger=logged.get("danger"),
            full_stop=logged.get("full_stop"),
        )
    ]
    return traces + [_trace(r) for r in er.runs]


def plot_episode(
    store_dir: Path | str, episode_id: str, path: Path, params: Params | None = None
) -> Path:
    """Fig. 11 of the logged run and every stored replay (:func:`figure_traces`)."""
    from scpipeline.viz import interaction

    title = f"Episode {episode_id}: the logged run and each replay"
    traces = figure_traces(store_dir, episode_id, params)
    return interaction.interaction_figure(traces, path, title=title)


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def plot_name(episode_id: str) -> str:
    """A PNG file name for an episode that stays in its folder whatever the id holds: the
    id with other characters than ``A-Za-z0-9._-`` as ``_``, then 8 hex digits of its
    SHA-256 (ids that sanitise alike still get their own files)."""
    stem = _UNSAFE.sub("_", episode_id).lstrip(".")[:80] or "episode"
    return f"{stem}.{hashlib.sha256(episode_id.encode('utf-8')).hexdigest()[:8]}.png"


def plot_set(
    store_dir: Path | str, where: str, folder: Path, params: Params | None = None
) -> list[Path]:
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
