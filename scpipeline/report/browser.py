"""``episodes.html``: every episode and replay of the store in one offline page, a table that
sorts by any column (a click on its heading) and filters by text, each row linked to its
episode's Fig. 11 figure and MCAP file where the report drew or wrote one, and otherwise
showing the command that makes them (``scpipe whatif``).

One row per run: the logged run of each episode, then each stored replay (algorithm x truck
mode), with the run's outcome class (``invalid`` for an invalid replay), TTA, PET and F at
the end. Every value from the store is escaped; the script and the style are inline, so the
file opens without a network, and the same store gives the same bytes.
"""

from __future__ import annotations

import math
import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import pandas as pd

from scpipeline.common import outcome_frames
from scpipeline.report import html

__all__ = ["COLUMNS", "Links", "episode_links", "page", "runs_frame"]

#: The columns of the table, in order: (key of :func:`runs_frame`, heading, numeric).
COLUMNS: Final = (
    ("episode_id", "episode", False),
    ("subject_id", "subject", False),
    ("run", "run", False),
    ("algorithm", "algorithm", False),
    ("logged_algorithm", "logged algorithm", False),
    ("speed_bin", "bin", False),
    ("initial_speed_kmh", "v0 (km/h)", True),
    ("outcome", "outcome", False),
    ("tta_s", "TTA (s)", True),
    ("pet_s", "PET (s)", True),
    ("f_end", "F at the end", True),
    ("collision", "collision", False),
)


@dataclass(frozen=True)
class Links:
    """Where a row's episode can be seen: ``figures`` (episode id -> a link inside the
    report to its Fig. 11), ``mcap`` (episode id -> the MCAP file the report wrote), and
    ``store``, the store's location, for the commands that make the others."""

    figures: Mapping[str, str]
    mcap: Mapping[str, str]
    store: str


def runs_frame(episodes: pd.DataFrame, replays: pd.DataFrame) -> pd.DataFrame:
    """One row per run, sorted by episode: its logged run, then its replays by algorithm
    and truck mode; the keys of :data:`COLUMNS`."""
    keys = [k for k, _h, _n in COLUMNS]
    if episodes.empty or "episode_id" not in episodes.columns:
        return pd.DataFrame(columns=keys)
    ep = episodes.assign(episode_id=episodes["episode_id"].astype(str))
    logged = _runs(ep, "logged", ep.get("algorithm", pd.Series("", ep.index)))
    frames = [logged.assign(_order=0, _mode="")]
    if not replays.empty and {"episode_id", "algorithm", "hv_mode"} <= set(replays.columns):
        rp = replays.assign(episode_id=replays["episode_id"].astype(str))
        info = ep.set_index("episode_id")
        run = "replay " + rp["algorithm"].astype(str) + "/" + rp["hv_mode"].astype(str)
        rows = _runs(rp, "", info.get("algorithm", pd.Series(dtype=str)).reindex(rp["episode_id"]))
        rows = rows.assign(run=run.to_numpy())
        for col in ("subject_id", "speed_bin", "initial_speed_kmh"):
            if col in info.columns:
                rows[col] = info[col].reindex(rp["episode_id"]).to_numpy()
        if "invalid_reason" in rp.columns:  # an invalid replay's outcomes are not shown
            bad = (rp["invalid_reason"].fillna("").astype(str) != "").to_numpy()
            rows.loc[bad, "outcome"] = "invalid"
            rows.loc[bad, ["tta_s", "pet_s", "f_end"]] = math.nan
            rows["collision"] = rows["collision"].astype(object)
            rows.loc[bad, "collision"] = None
        frames.append(rows.assign(_order=1, _mode=run.to_numpy()))
    out = pd.concat(frames, ignore_index=True)
    out = out.sort_values(["episode_id", "_order", "_mode"], kind="stable")
    return out[keys].reset_index(drop=True)


def _runs(df: pd.DataFrame, run: str, logged_algorithm: pd.Series) -> pd.DataFrame:
    """The columns of :data:`COLUMNS` of the runs in ``df`` (episodes or replays)."""

    def col(name: str) -> Any:
        return df[name].to_numpy() if name in df.columns else [None] * len(df)

    return pd.DataFrame(
        {
            "episode_id": df["episode_id"].astype(str).to_numpy(),
            "subject_id": col("subject_id"),
            "run": run,
            "algorithm": col("algorithm"),
            "logged_algorithm": logged_algorithm.to_numpy(),
            "speed_bin": col("speed_bin"),
            "initial_speed_kmh": col("initial_speed_kmh"),
            "outcome": outcome_frames.outcome_class(df).to_numpy(),
            "tta_s": outcome_frames.value(df, "tta_s").to_numpy(),
            "pet_s": outcome_frames.value(df, "pet_s").to_numpy(),
            "f_end": outcome_frames.value(df, "f_end").to_numpy(),
            "collision": outcome_frames.flag(df, "collision").to_numpy()
            if "collision" in df.columns
            else [None] * len(df),
        }
    )


def _cell(key: str, value: Any, numeric: bool) -> str:
    """A ``<td>`` with the value shown and, for a number, its sort key in ``data-v``."""
    if numeric:
        try:
            v = math.nan if value is None else float(value)
        except (TypeError, ValueError):
            v = math.nan
        if key == "tta_s" and v == -1.0:  # a stopped vehicle never arrives: sorted as inf
            return '<td data-v="1e308">full stop</td>'
        if math.isnan(v):
            return '<td data-v=""></td>'
        shown = "inf" if math.isinf(v) else f"{v:.2f}"
        return f'<td data-v="{"1e308" if v > 0 and math.isinf(v) else repr(v)}">{shown}</td>'
    text = "" if value is None or (isinstance(value, float) and math.isnan(value)) else value
    return f'<td class="s">{html.esc(html.fmt(text))}</td>'


def _link_cells(episode_id: str, links: Links) -> str:
    """The figure and MCAP cells of a row: links where the report has the file, else the
    option of ``scpipe whatif`` that makes it (a click shows the whole command)."""
    out = []
    for kind, where, option in (
        ("figure", links.figures, "--plot"),
        ("mcap", links.mcap, "--mcap"),
    ):
        target = where.get(episode_id)
        if target is not None:
            text = "Fig. 11" if kind == "figure" else "MCAP"
            out.append(f'<td class="s">{html.link(target, text)}</td>')
        else:
            out.append(
                f'<td class="s"><code class="cmd" data-opt="{option}">whatif {option}</code></td>'
            )
    return "".join(out)


def _rows(runs: pd.DataFrame, links: Links) -> str:
    body = []
    for row in runs.itertuples(index=False):
        values = dict(zip(runs.columns, row, strict=True))
        cells = "".join(_cell(k, values[k], num) for k, _h, num in COLUMNS)
        body.append(f"<tr>{cells}{_link_cells(str(values['episode_id']), links)}</tr>")
    return "".join(body)


CSS: Final = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:1em 2em;color:#222}
table{border-collapse:collapse;font-size:.8em}th,td{border:1px solid #ccc;padding:.15em .4em;
text-align:right;white-space:nowrap}th{background:#f0f0f0;cursor:pointer;position:sticky;top:0}
td.s,th.s{text-align:left}code.cmd{cursor:pointer;color:#1a4f8b}
th[aria-sort=ascending]::after{content:" \\25B2"}
th[aria-sort=descending]::after{content:" \\25BC"}tr.hide{display:none}
input{font-size:1em;width:28em;padding:.2em}code{font-size:.95em;color:#444}
.note{font-size:.9em;color:#444;max-width:60em}
"""
#: Filtering (every word of the box in the row's text) and sorting (a click on a heading:
#: ascending, again descending; numbers by their data-v, empty cells last).
SCRIPT: Final = r"""
(function(){
var box=document.getElementById('filter'),tb=document.querySelector('#runs tbody'),
rows=Array.prototype.slice.call(tb.rows),count=document.getElementById('count');
rows.forEach(function(r){r.dataset.text=r.textContent.toLowerCase();});
function filter(){var words=box.value.toLowerCase().split(/\s+/).filter(Boolean),n=0;
rows.forEach(function(r){var ok=words.every(function(w){return r.dataset.text.indexOf(w)>=0;});
r.classList.toggle('hide',!ok);if(ok){n++;}});count.textContent=n+' of '+rows.length+' runs';}
box.addEventListener('input',filter);
document.querySelectorAll('#runs th').forEach(function(th,i){th.addEventListener('click',
function(){var asc=th.getAttribute('aria-sort')!=='ascending',num=th.dataset.num==='1';
document.querySelectorAll('#runs th').forEach(function(o){o.removeAttribute('aria-sort');});
th.setAttribute('aria-sort',asc?'ascending':'descending');
rows.sort(function(a,b){var x=a.cells[i],y=b.cells[i],c;
if(num){var p=x.dataset.v,q=y.dataset.v;if(p===''||q===''){return (p==='')-(q==='');}
c=parseFloat(p)-parseFloat(q);}else{c=x.textContent.localeCompare(y.textContent);}
return asc?c:-c;});rows.forEach(function(r){tb.appendChild(r);});});});
var cmd=document.getElementById('cmd'),store=document.getElementById('runs').dataset.store;
function q(s){return /^[A-Za-z0-9_@%+=:,.\/-]+$/.test(s)?s:"'"+s.replace(/'/g,"'\"'\"'")+"'";}
tb.addEventListener('click',function(e){var c=e.target.closest('code.cmd');if(!c){return;}
var id=c.closest('tr').cells[0].textContent,opt=c.dataset.opt,
name=id.replace(/[^A-Za-z0-9._-]/g,'_')+(opt==='--plot'?'.png':'.mcap');
cmd.textContent='scpipe whatif --store '+q(store)+' '+q(id)+' '+opt+' '+q(name);});
filter();})();
"""


def page(runs: pd.DataFrame, links: Links, title: str = "scpipeline episodes") -> str:
    """The whole ``episodes.html`` of ``runs`` (:func:`runs_frame`)."""
    heads = (
        "".join(
            f'<th data-num="{int(num)}" class="{"" if num else "s"}">{html.esc(h)}</th>'
            for _k, h, num in COLUMNS
        )
        + '<th class="s">figure</th><th class="s">MCAP</th>'
    )
    store = html.esc(shlex.quote(links.store))
    note = (
        "One row per run: each episode's logged run, then each stored replay. Click a "
        "heading to sort (again: descending); type words to keep the rows that hold them all "
        "(e.g. <code>rss danger High</code>). Figure and MCAP: the Fig. 11 cases of the "
        f"{html.link('index.html', 'report')} link theirs (MCAP files with "
        "<code>scpipe report --mcap-cases</code>); for any other episode a click on its "
        "<code>whatif</code> cell shows the command that makes them, "
        f"<code>scpipe whatif --store {store} EPISODE --plot FILE.png</code> (or "
        "<code>--mcap FILE.mcap</code>):"
    )
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{html.esc(title)}</title><style>{CSS}</style></head><body>"
        f'<h1>{html.esc(title)}</h1><p class="note">{note}</p>'
        '<p><code id="cmd"></code></p>'
        '<p><input id="filter" type="search" placeholder="filter: words every shown row holds" '
        'aria-label="filter"> <span id="count"></span></p>'
        f'<table id="runs" data-store="{html.esc(links.store)}"><thead><tr>{heads}</tr></thead>'
        f"<tbody>{_rows(runs, links)}</tbody>"
        f"</table><script>{SCRIPT}</script></body></html>\n"
    )


def episode_links(
    cases: Sequence[str], mcap: Mapping[str, str], store: str, figure: str = "index.html#fig11"
) -> Links:
    """The links of a report: each Fig. 11 case to ``figure``, the MCAP files written."""
    return Links({c: figure for c in cases}, dict(mcap), store)
