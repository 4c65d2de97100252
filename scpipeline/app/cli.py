"""The `scpipe` command line. Each command parses its options and calls one library
function; errors in the user's input end with a one-line message, never a traceback."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer

from scpipeline.app import fit_cli
from scpipeline.common import paramfile
from scpipeline.contract import vocabulary
from scpipeline.core.params import Params

app = typer.Typer(
    help="scpipeline: analysis and replay of AV-truck interaction studies.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
params_app = typer.Typer(help="The model's parameter set.", no_args_is_help=True)
app.add_typer(params_app, name="params")

ParamsOpt = Annotated[
    Path | None,
    typer.Option("--params", help="TOML file overriding any subset of the parameters."),
]


PopulationOpt = Annotated[
    str,
    typer.Option(
        "--population",
        help="Truck-driver population: a shipped preset (paper, legacy) or a population "
        "TOML file; --params applies on top.",
    ),
]


def fail(message: str, code: int = 2) -> NoReturn:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def load_params(path: Path | None, population: str | None = None) -> Params:
    """The parameters: the defaults, with the population file (if any), then ``path``."""
    try:
        base = None if population is None else paramfile.load_population(population)
        return paramfile.load(path, base=base)
    except paramfile.ParamFileError as err:
        fail(str(err))


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


@params_app.command("show")
def params_show(
    params: ParamsOpt = None,
    population: Annotated[
        str | None,
        typer.Option(
            "--population", help="Show with this population (paper, legacy or a file) laid over."
        ),
    ] = None,
) -> None:
    """Print the parameter set (defaults, or with --population, overridden by --params) as
    TOML."""
    typer.echo(paramfile.dumps(load_params(params, population)))


@app.command()
def sim(
    algorithm: Annotated[
        str, typer.Option(help="sc, nosc or rss (ignored with --compare).")
    ] = "sc",
    speed_kmh: Annotated[float, typer.Option(help="Initial speed of both vehicles, km/h.")] = 50.0,
    limit_kmh: Annotated[
        float | None, typer.Option(help="Speed limit, km/h (default: the initial speed).")
    ] = None,
    hv: Annotated[str, typer.Option(help="Truck driver: reactive or constant.")] = "reactive",
    seed: Annotated[int, typer.Option(help="Seed of the reactive truck driver.")] = 1,
    params: ParamsOpt = None,
    compare: Annotated[
        bool, typer.Option("--compare", help="Run sc, nosc and rss on the same seed.")
    ] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the outcomes as JSON.")] = False,
    plot: Annotated[
        Path | None, typer.Option(help="Draw the paper's Fig. 11 for the run(s) to this PNG.")
    ] = None,
) -> None:
    """Simulate one interaction of the paper's protocol and print its outcome metrics."""
    from scpipeline.explore.sim import run_scenario

    p = load_params(params)
    if hv not in ("reactive", "constant"):
        fail(f"--hv must be reactive or constant, not {hv!r}")
    algorithms = list(vocabulary.ALGORITHMS) if compare else [algorithm]
    for a in algorithms:
        if a not in vocabulary.ALGORITHMS:
            fail(f"--algorithm must be sc, nosc or rss, not {a!r}")
    if not 0 < speed_kmh <= 200:
        fail(f"--speed-kmh must be in (0, 200], not {speed_kmh}")
    limit = speed_kmh if limit_kmh is None else limit_kmh
    results = run_scenario(algorithms, speed_kmh, limit, hv, seed, p)
    if plot is not None:
        from scpipeline.viz.interaction import interaction_figure

        interaction_figure([r.trace for r in results], plot)
    if json_out:
        payload: Any
        if compare:
            payload = {
                r.algorithm: {k: _jsonable(v) for k, v in r.outcome.items()} for r in results
            }
        else:
            payload = {k: _jsonable(v) for k, v in results[0].outcome.items()}
        typer.echo(json.dumps(payload, indent=2, sort_keys=True))
    else:
        _print_outcomes([(r.algorithm, r.outcome) for r in results])
    if plot is not None and not json_out:
        typer.echo(f"figure: {plot}")


class _Bar:
    """A one-line progress bar on stderr (silent when stderr is not a terminal)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.tty = sys.stderr.isatty()

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.tty:
            if done == total:
                typer.echo(f"{self.label}: {stage} {done}/{total}", err=True)
            return
        width = 30
        fill = int(width * done / max(total, 1))
        bar = "#" * fill + "-" * (width - fill)
        end = "\n" if done == total else ""
        sys.stderr.write(f"\r{self.label}: {stage} [{bar}] {done}/{total}{end}")
        sys.stderr.flush()


@app.command()
def simulate(
    out: Annotated[Path, typer.Option(help="Folder to write the study into (new or empty).")],
    subjects: Annotated[int, typer.Option(help="Number of subjects.")] = 24,
    seed: Annotated[int, typer.Option(help="Seed of the whole study.")] = 0,
    format: Annotated[
        list[str] | None,
        typer.Option(help="mcap, mcap-ros2, ros1 or ros2; repeat for several (default mcap)."),
    ] = None,
    protocol: Annotated[
        str, typer.Option(help="compact (20 s free driving) or full (3-5 min, as the paper).")
    ] = "compact",
    workers: Annotated[int, typer.Option(help="Worker processes for writing.")] = 1,
    params: ParamsOpt = None,
    population: PopulationOpt = "paper",
) -> None:
    """Synthesise a whole study (sessions as logs, ratings.csv, subjects.csv, truth.parquet)."""
    from scpipeline.synth.study import simulate_study

    p = load_params(params, population)
    formats = format or ["mcap"]
    try:
        files = simulate_study(
            out,
            n_subjects=subjects,
            seed=seed,
            formats=formats,
            protocol=protocol,
            workers=workers,
            params=p,
            progress=_Bar("simulate"),
        )
    except (ValueError, FileExistsError) as err:
        fail(str(err))
    typer.echo(f"{files.n_episodes} interactions of {subjects} subjects in {files.out_dir}")
    for fmt, paths in files.recordings.items():
        typer.echo(f"  {fmt}: {len(paths)} recordings, {files.sizes[fmt] / 1e6:.1f} MB")
    typer.echo(f"  {files.ratings.name}, {files.subjects.name}, {files.truth.name}")


StoreOpt = Annotated[Path, typer.Option("--store", help="The store folder.")]


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        fail(f"--shard must look like I/N (e.g. 0/4), not {text!r}")
    if not (n >= 1 and 0 <= i < n):
        fail(f"--shard {text}: need 0 <= I < N")
    return i, n


@app.command()
def ingest(
    paths: Annotated[list[Path], typer.Argument(help="Log files or folders (walked).")],
    store: StoreOpt,
    ratings: Annotated[Path | None, typer.Option(help="Questionnaire ratings CSV.")] = None,
    subjects: Annotated[Path | None, typer.Option(help="Subjects (self-assessment) CSV.")] = None,
    mapping: Annotated[
        Path | None, typer.Option(help="TOML mapping of a lab's own topic/field names.")
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Read and check everything; write nothing.")
    ] = False,
    params: ParamsOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Read logged episodes (MCAP, ROS 1/2 bags) and questionnaires into the store."""
    from scpipeline.ingest.pipeline import IngestError, ProgressEvent
    from scpipeline.ingest.pipeline import ingest as run_ingest

    p = load_params(params)
    bar = _Bar("ingest")

    def progress(ev: ProgressEvent) -> None:
        if not json_out and ev.kind == "end":
            bar("files", ev.index + 1, ev.n_files)

    try:
        summary = run_ingest(
            paths,
            store,
            ratings=ratings,
            subjects=subjects,
            mapping=mapping,
            dry_run=dry_run,
            params=p,
            progress=progress,
        )
    except IngestError as err:
        fail(str(err))
    if json_out:
        typer.echo(summary.to_json())
    else:
        typer.echo("\n".join(summary.lines()))
    raise typer.Exit(summary.exit_code)


@app.command()
def replay(
    store: StoreOpt,
    algorithms: Annotated[str, typer.Option(help="Comma-separated: sc,nosc,rss.")] = "sc,nosc,rss",
    hv: Annotated[
        str, typer.Option(help="Comma-separated HV modes: log,reactive.")
    ] = "log,reactive",
    params: ParamsOpt = None,
    shard: Annotated[str, typer.Option(help="This process's share I/N of the episodes.")] = "0/1",
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 1,
    samples: Annotated[
        bool, typer.Option("--samples", help="Also store the per-step arrays (replay_samples).")
    ] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Re-run the algorithms on every logged episode (counterfactuals) into `replays`."""
    from scpipeline.replay import replay as run_replay
    from scpipeline.store import StoreError

    p = load_params(params)
    try:
        summary = run_replay(
            store,
            algorithms=[a.strip() for a in algorithms.split(",") if a.strip()],
            hv_modes=[m.strip() for m in hv.split(",") if m.strip()],
            params=p,
            shard=_parse_shard(shard),
            workers=workers,
            samples=samples,
            progress=None if json_out else _Bar("replay"),
        )
    except (ValueError, StoreError) as err:
        fail(str(err))
    if json_out:
        typer.echo(json.dumps(summary.to_dict(), indent=2))
        return
    typer.echo(
        f"{summary.replays} replays of {summary.episodes} episodes "
        f"(shard {summary.shard[0]}/{summary.shard[1]}), {summary.invalid} flagged invalid; "
        f"largest self-replay deviation {summary.fidelity_max_m:.3g} m; "
        f"parameters {summary.params_hash}"
    )


@app.command()
def whatif(
    store: StoreOpt,
    episode_id: Annotated[str | None, typer.Argument(help="The episode to answer for.")] = None,
    where: Annotated[
        str | None,
        typer.Option(help="SQL condition on episodes, e.g. \"algorithm = 'rss' AND danger\"."),
    ] = None,
    plot: Annotated[Path | None, typer.Option(help="Draw Fig. 11 (logged + replays).")] = None,
    mcap: Annotated[
        Path | None,
        typer.Option(
            help="Write the logged run and every stored replay as a Foxglove MCAP file "
            "(EPISODE_ID: this file; --where: one file per episode in this folder)."
        ),
    ] = None,
    params: ParamsOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the answer as JSON.")] = False,
) -> None:
    """What would each algorithm have done? For one episode, or a set (--where)."""
    from scpipeline import viewer
    from scpipeline.replay import whatif as W
    from scpipeline.store import StoreError

    if (episode_id is None) == (where is None):
        fail("give either an EPISODE_ID or --where CONDITION")
    written: list[Path] = []
    try:
        if episode_id is not None:
            answer = W.episode_whatif(store, episode_id)
            if plot is not None:
                W.plot_episode(store, episode_id, plot, load_params(params))
            if mcap is not None:
                written = [viewer.write_episode_mcap(store, episode_id, mcap, load_params(params))]
        else:
            assert where is not None
            answer = W.set_whatif(store, where)
            if mcap is not None:
                written = viewer.write_set_mcaps(store, where, mcap, load_params(params))
    except (W.WhatIfError, StoreError) as err:
        fail(str(err))
    if json_out:
        typer.echo(json.dumps(answer, indent=2, default=str))
    elif episode_id is not None:
        _print_whatif(answer)
    else:
        _print_transitions(answer)
    if plot is not None and not json_out:
        typer.echo(f"figure: {plot}")
    if not json_out:
        for path in written:
            typer.echo(f"mcap: {path}")


@app.command()
def report(
    store: StoreOpt,
    out: Annotated[Path, typer.Option(help="Output folder, e.g. reports/NAME.")],
    case: Annotated[
        list[str] | None, typer.Option(help="Episode id for Fig. 11 (repeat; default: automatic).")
    ] = None,
    params: ParamsOpt = None,
) -> None:
    """Build the paper's tables, figures and statistics from the store (index.html ...)."""
    from scpipeline.report.build import build_report
    from scpipeline.store import StoreError

    p = load_params(params)
    if not store.is_dir():
        fail(f"no store at {store}")
    try:
        result = build_report(store, out, cases=case or None, params=p, progress=_echo_err)
    except StoreError as err:
        fail(str(err))
    for what in result.missing:
        typer.echo(f"missing: {what}")
    for section_error in result.errors:
        typer.echo(f"section failed: {section_error}", err=True)
    typer.echo(f"report: {result.index_html}")
    if result.errors:
        raise typer.Exit(1)


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Output folder (study/, store/, report/).")] = Path(
        "demo-out"
    ),
    subjects: Annotated[int, typer.Option(help="Number of subjects.")] = 24,
    seed: Annotated[int, typer.Option(help="Seed of the synthetic study.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    params: ParamsOpt = None,
    population: PopulationOpt = "paper",
) -> None:
    """The whole pipeline on a synthetic study: simulate -> ingest -> replay -> report."""
    from scpipeline.app.demo import run_demo

    p = load_params(params, population)
    try:
        res = run_demo(
            out,
            subjects=subjects,
            seed=seed,
            workers=workers,
            params=p,
            say=typer.echo,
            progress=_Bar("demo"),
        )
    except FileExistsError as err:
        fail(str(err))
    for line in res.problems:
        typer.echo(f"problem: {line}", err=True)
    times = ", ".join(f"{k} {v:.0f} s" for k, v in res.seconds.items())
    typer.echo(f"{res.episodes} episodes, {res.replays} replays ({times})")
    typer.echo(f"largest self-replay deviation: {res.fidelity_max_m:.3g} m")
    typer.echo(f"report: {res.index_html.resolve()}")
    if res.problems:
        raise typer.Exit(1)


@app.command()
def calibrate(
    samples: Annotated[int, typer.Option(help="Sampled scenarios per candidate.")] = 2000,
    seed: Annotated[int, typer.Option(help="Seed of scenarios and candidates.")] = 0,
    out: Annotated[Path, typer.Option(help="Parameter file to write (TOML).")] = Path(
        "params.toml"
    ),
    candidates: Annotated[int, typer.Option(help="Candidates of the random search.")] = 32,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    plot: Annotated[
        Path | None, typer.Option(help="Pareto plot PNG (default: next to --out).")
    ] = None,
    params: ParamsOpt = None,
) -> None:
    """Calibrate the SC weights by randomly sampled simulations (Pareto front, chosen set)."""
    from scpipeline.explore import calibrate

    if samples < 1 or candidates < 1:
        fail("--samples and --candidates must be at least 1")
    base = load_params(params)
    result = calibrate.calibrate(
        samples=samples,
        seed=seed,
        candidates=candidates,
        base=base,
        workers=workers,
        progress=_Bar("calibrate"),
        out=out,
    )
    png = plot or out.with_suffix(".pareto.png")
    calibrate.plot_pareto(result, png)
    typer.echo(result.table.to_string(index=False))
    typer.echo(f"Pareto front: {len(result.front)} of {len(result.scores)} candidates")
    typer.echo(f"chosen candidate {result.chosen}: written to {out}; plot {png}")


@app.command()
def sensitivity(
    specs: Annotated[
        list[str], typer.Argument(help="PARAM=LOW:HIGH[:STEPS], e.g. visibility.p_min=0.1:0.9")
    ],
    samples: Annotated[int, typer.Option(help="Sampled scenarios per value.")] = 500,
    seed: Annotated[int, typer.Option(help="Seed of the scenarios.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    plot: Annotated[Path | None, typer.Option(help="Plot PNG.")] = None,
    csv: Annotated[Path | None, typer.Option(help="Write the table as CSV.")] = None,
    params: ParamsOpt = None,
) -> None:
    """Outcome rates per algorithm across parameter ranges (a table and a plot)."""
    from scpipeline.core.params import ParamError
    from scpipeline.explore import sensitivity

    base = load_params(params)
    try:
        df = sensitivity.sensitivity(
            specs,
            samples=samples,
            seed=seed,
            base=base,
            workers=workers,
            progress=_Bar("sensitivity"),
        )
    except (sensitivity.SpecError, ParamError) as err:
        fail(str(err))
    typer.echo(df.to_string(index=False))
    if csv is not None:
        df.to_csv(csv, index=False, lineterminator="\n")
    if plot is not None:
        sensitivity.plot_sensitivity(df, plot)
        typer.echo(f"plot: {plot}")


def _echo_err(message: str) -> None:
    typer.echo(message, err=True)


def _print_whatif(answer: dict[str, Any]) -> None:
    from scpipeline.replay.whatif import SHOWN as KEYS

    def label(r: dict[str, Any]) -> str:
        role = (
            r.get("av_replaces") or "av"
        )  # real data: the AV took the yielder's or leader's place
        return f"{r['algorithm']}/{r['hv_mode']}" + ("" if role == "av" else f" ({role})")

    cols = [("logged", answer["logged"])] + [(label(r), r) for r in answer["replays"]]
    typer.echo(
        f"episode {answer['episode_id']} (logged algorithm {answer['logged'].get('algorithm')})"
    )
    width = max(len(k) for k in KEYS) + 2
    widths = [max(12, len(name) + 2) for name, _ in cols]
    typer.echo(
        "".ljust(width) + "".join(n.rjust(w) for (n, _), w in zip(cols, widths, strict=True))
    )
    for key in KEYS:
        typer.echo(
            key.ljust(width)
            + "".join(_cell(c.get(key)).rjust(w) for (_, c), w in zip(cols, widths, strict=True))
        )


def _print_transitions(answer: dict[str, Any]) -> None:
    typer.echo(f"{answer['n_episodes']} episodes where {answer['where']}")
    rows = [r for r in answer["transitions"] if r.get("n")]  # the transitions that occur
    if rows:
        keys = list(rows[0])
        typer.echo("  ".join(k.rjust(12) for k in keys))
        for r in rows:
            typer.echo("  ".join(_cell(r[k]).rjust(12) for k in keys))
    typer.echo("episodes:")
    for e in answer["episodes"]:
        typer.echo(f"  {e['episode_id']}  {e['algorithm']}  {e['logged_class']}")


SHOWN = (
    ("leader", "leader"),
    ("tta_s", "TTA (s)"),
    ("full_stop", "full stop"),
    ("danger", "danger"),
    ("aeb", "AEB"),
    ("collision", "collision"),
    ("pet_s", "PET (s)"),
    ("min_ta_s", "min TA (s)"),
    ("lag_distance_m", "lag L (m)"),
    ("lag_speed_mps", "lag v (m/s)"),
    ("f_min", "min F"),
    ("blind_zone_time_s", "blind zone (s)"),
    ("decision_switches", "switches"),
    ("av_peak_decel_mps2", "AV peak decel"),
    ("av_clear_time_s", "AV clear (s)"),
)


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        return f"{v:.2f}" if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    return str(v)


def _print_outcomes(rows: list[tuple[str, dict[str, Any]]]) -> None:
    width = max(len(label) for _, label in SHOWN) + 2
    typer.echo("".ljust(width) + "".join(name.rjust(10) for name, _ in rows))
    for key, label in SHOWN:
        typer.echo(label.ljust(width) + "".join(_cell(o.get(key)).rjust(10) for _, o in rows))


app.command("fit")(fit_cli.fit)


def main() -> None:  # pragma: no cover - entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
