"""The `scpipe` command line. Each command parses its options and calls one library
function; errors in the user's input end with a one-line message, never a traceback
(:mod:`scpipeline.app.options`: the shared options, the exit codes, the printing of store
strings). A command imports the library it calls when it runs, so that a command that does
not draw or build a report does not load matplotlib, statsmodels or the report.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

import scpipeline
from scpipeline.app import episodes_cmd, fit_cli, identify_cmd, options, progress, store_cli
from scpipeline.app.options import (
    AllowMixedOpt,
    MemoryGbOpt,
    ParamsOpt,
    PopulationOpt,
    StoreOpt,
    StoreParamsOpt,
    WhereOpt,
    WorkersOpt,
)

if TYPE_CHECKING:
    from scpipeline.core.params import Params

# rich_markup_mode=None: the plain help, which shows a flag as `--compare`, not `<bool>`
app = typer.Typer(
    cls=options.RootGroup,
    help="scpipeline: analysis and replay of AV-truck interaction studies.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
params_app = typer.Typer(
    help="The model's parameter set.", no_args_is_help=True, rich_markup_mode=None
)
app.add_typer(params_app, name="params")
app.add_typer(store_cli.app, name="store")
app.command("episodes", cls=options.EpisodesCommand)(episodes_cmd.episodes)
app.command("fit")(fit_cli.fit)
app.command("identify")(identify_cmd.identify)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"scpipeline {scpipeline.__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """scpipeline: analysis and replay of AV-truck interaction studies."""


@params_app.command("show")
def params_show(
    params: ParamsOpt = None,
    population: Annotated[
        str | None,
        typer.Option(
            "--population", help="Show with this population (paper, legacy or a file) laid over."
        ),
    ] = None,
    store: Annotated[
        str | None,
        typer.Option(
            "--store",
            help="Show the set a store records (the one replay, report and whatif use on it), "
            "--params laid over it.",
        ),
    ] = None,
) -> None:
    """Print the parameter set as TOML: the defaults (with --population, that population
    laid over them), or with --store the store's recorded set; --params overrides either.
    The first line, a comment, says which."""
    from scpipeline.common import paramfile

    if store is not None:
        if population is not None:
            options.fail("give --store or --population, not both")
        choice = options.store_params(store, params)
        typer.echo(f"# {choice.said}")
        typer.echo(paramfile.dumps(choice.params))
        return
    p = options.load_params(params, population)
    what = "the defaults" if population is None else f"population {population!r} over the defaults"
    if params is not None:
        what = f"{params} laid over {what}"
    note = "" if population is not None else " (scpipe demo and simulate use --population paper)"
    typer.echo(f"# parameters: {what}{note}; hash {paramfile.params_hash(p)}")
    typer.echo(paramfile.dumps(p))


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
    from scpipeline.contract import vocabulary
    from scpipeline.explore.sim import run_scenario

    p = options.load_params(params)
    if hv not in ("reactive", "constant"):
        options.fail(f"--hv must be reactive or constant, not {hv!r}")
    algorithms = list(vocabulary.ALGORITHMS) if compare else [algorithm]
    for a in algorithms:
        if a not in vocabulary.ALGORITHMS:
            options.fail(f"--algorithm must be sc, nosc or rss, not {a!r}")
    if not 0 < speed_kmh <= 200:
        options.fail(f"--speed-kmh must be in (0, 200], not {speed_kmh}")
    if limit_kmh is not None and not 0 < limit_kmh <= 200:
        options.fail(f"--limit-kmh must be in (0, 200], not {limit_kmh}")
    limit = speed_kmh if limit_kmh is None else limit_kmh
    results = run_scenario(algorithms, speed_kmh, limit, hv, seed, p)
    setting = _sim_setting(speed_kmh, limit, hv, seed, p)
    if plot is not None:
        from scpipeline.viz.interaction import interaction_figure

        interaction_figure([r.trace() for r in results], plot, title=f"scpipe sim: {setting}")
    if json_out:
        payload: Any
        if compare:
            payload = {r.algorithm: r.outcome for r in results}
        else:
            payload = results[0].outcome
        typer.echo(options.json_text(payload, sort_keys=True))
    else:
        typer.echo(setting)
        _print_outcomes([(r.algorithm, r.outcome) for r in results])
    if plot is not None and not json_out:
        typer.echo(f"figure: {plot}")
    failed = [r.algorithm for r in results if r.outcome.get("failed")]
    if failed:
        margin = p.scenario.failed_overspeed_kmh
        typer.echo(
            f"failed interaction ({', '.join(failed)}): the truck exceeded the "
            f"{limit:g} km/h limit by more than {margin:g} km/h, so the study would leave it "
            "out of Table 3 (give --limit-kmh at or above --speed-kmh)",
            err=True,
        )
        raise typer.Exit(options.EXIT_PROBLEMS)


def _sim_setting(speed_kmh: float, limit_kmh: float, hv: str, seed: int, p: Params) -> str:
    """What ``sim`` ran, in one line: the speeds, the truck driver, its seed, the population."""
    return (
        f"initial speed {speed_kmh:g} km/h, limit {limit_kmh:g} km/h, truck {hv}, seed {seed}, "
        f"population {p.population.name}"
    )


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
    workers: Annotated[int, typer.Option(min=1, help="Worker processes for writing.")] = 1,
    params: ParamsOpt = None,
    population: PopulationOpt = "paper",
) -> None:
    """Synthesise a whole study (sessions as logs, ratings.csv, subjects.csv, truth.parquet)."""
    from scpipeline.synth.study import simulate_study

    p = options.load_params(params, population)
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
            progress=progress.Bar("simulate"),
        )
    except (ValueError, FileExistsError) as err:
        options.fail(str(err))
    typer.echo(f"{files.n_episodes} interactions of {subjects} subjects in {files.out_dir}")
    for fmt, paths in files.recordings.items():
        typer.echo(f"  {fmt}: {len(paths)} recordings, {files.sizes[fmt] / 1e6:.1f} MB")
    typer.echo(f"  {files.ratings.name}, {files.subjects.name}, {files.truth.name}")


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        options.fail(f"--shard must look like I/N (e.g. 0/4), not {text!r}")
    if not (n >= 1 and 0 <= i < n):
        options.fail(f"--shard {text}: need 0 <= I < N")
    return i, n


@app.command()
def ingest(
    paths: Annotated[list[Path], typer.Argument(help="Log files or folders (walked).")],
    store: StoreOpt,
    ratings: Annotated[Path | None, typer.Option(help="Questionnaire ratings CSV.")] = None,
    subjects: Annotated[Path | None, typer.Option(help="Subjects (self-assessment) CSV.")] = None,
    truth: Annotated[
        Path | None,
        typer.Option(help="A synthetic study's truth.parquet: its true drivers (driver_truth)."),
    ] = None,
    mapping: Annotated[
        Path | None, typer.Option(help="TOML mapping of a lab's own topic/field names.")
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Read and check everything; write nothing.")
    ] = False,
    params: ParamsOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    workers: Annotated[
        int, typer.Option(min=1, help="Processes decoding the recordings (same result as 1).")
    ] = 1,
    replace: Annotated[
        bool,
        typer.Option(
            "--replace",
            help="Let a recording replace the source that stored its episode ids before "
            "(without it such a recording is refused: one recording under two paths).",
        ),
    ] = False,
    max_problems: Annotated[
        int, typer.Option(help="Problems listed (and stored) per source; the rest counted.")
    ] = 20,
    max_gap_s: Annotated[
        float,
        typer.Option(help="Longest gap in an episode's states that is interpolated, s."),
    ] = 0.2,
) -> None:
    """Read logged episodes (MCAP, ROS 1/2 bags) and questionnaires into the store.

    Exit status: 0 every source went in; 1 something was quarantined or lost (see the
    quarantine table); 2 refused (a missing path, a file that is not a log, a recording
    already stored from another source...): docs/ingest.md.
    """
    from scpipeline.ingest.pipeline import IngestError, ProgressEvent
    from scpipeline.ingest.pipeline import ingest as run_ingest

    p = options.load_params(params)
    bar = progress.Bar("ingest")

    def on_file(ev: ProgressEvent) -> None:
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
            progress=on_file,
            workers=workers,
            replace=replace,
            max_problems=max_problems,
            max_gap_s=max_gap_s,
        )
    except IngestError as err:
        options.fail(str(err))
    if truth is not None and not dry_run:
        from scpipeline.ingest.truth import ingest_truth

        try:
            ingest_truth(truth, store)
        except ValueError as err:
            options.fail(str(err))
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
        str | None,
        typer.Option(
            help="Comma-separated HV modes: log,reactive,identified,true "
            "(default: log, reactive and the drivers the store holds)."
        ),
    ] = None,
    params: StoreParamsOpt = None,
    shard: Annotated[str, typer.Option(help="This process's share I/N of the episodes.")] = "0/1",
    workers: WorkersOpt = 1,
    samples: Annotated[
        bool, typer.Option("--samples", help="Also store the per-step arrays (replay_samples).")
    ] = False,
    memory_gb: MemoryGbOpt = 1.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Re-run the algorithms on every logged episode (counterfactuals) into `replays`, with
    the store's recorded parameter set (--params laid over it)."""
    from scpipeline.replay import replay as run_replay
    from scpipeline.store import StoreError

    choice = options.store_params(store, params)
    try:
        summary = run_replay(
            store,
            algorithms=[a.strip() for a in algorithms.split(",") if a.strip()],
            hv_modes=None if hv is None else [m.strip() for m in hv.split(",") if m.strip()],
            params=choice.params,
            shard=_parse_shard(shard),
            workers=workers,
            samples=samples,
            memory_gb=memory_gb,
            progress=None if json_out else progress.Bar("replay"),
        )
    except (ValueError, StoreError) as err:
        options.fail(str(err))
    if json_out:
        typer.echo(options.json_text({**summary.to_dict(), "params": choice.said}))
        return
    typer.echo(
        f"{summary.replays} replays of {summary.episodes} episodes "
        f"(shard {summary.shard[0]}/{summary.shard[1]}), {summary.invalid} flagged invalid, "
        f"{summary.extrapolated} ran on the logged truck's constant-speed extension; "
        f"largest self-replay deviation {summary.fidelity_max_m:.3g} m"
    )
    typer.echo(choice.said)


@app.command(cls=options.WhereCommand)
def whatif(
    store: StoreOpt,
    episode_id: Annotated[str | None, typer.Argument(help="The episode to answer for.")] = None,
    where: WhereOpt = None,
    plot: Annotated[
        Path | None,
        typer.Option(
            help="Draw Fig. 11 (logged + replays) as a PNG (EPISODE_ID: this file; "
            "--where: one file per episode in this folder)."
        ),
    ] = None,
    mcap: Annotated[
        Path | None,
        typer.Option(
            help="Write the logged run and every stored replay as a Foxglove MCAP file "
            "(EPISODE_ID: this file; --where: one file per episode in this folder)."
        ),
    ] = None,
    params: StoreParamsOpt = None,
    allow_mixed: AllowMixedOpt = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the answer as JSON.")] = False,
) -> None:
    """What would each algorithm have done? For one episode, or a set (--where): the stored
    replays, drawn (--plot) and written (--mcap) as the table shows them."""
    from scpipeline.replay import whatif as W
    from scpipeline.store import StoreError

    if (episode_id is None) == (where is None):
        options.fail("give either an EPISODE_ID or --where CONDITION")
    options.need_store(store)
    # A --params file only helps to recognise the stored replays' own set (by its hash)
    # when their part does not record it: the figures and files draw the stored replays.
    p = options.load_params(params) if params is not None else None
    written: list[Path] = []
    figures: list[Path] = []
    try:
        if episode_id is not None:
            answer = W.episode_whatif(store, episode_id)
        else:
            assert where is not None
            answer = W.set_whatif(store, where, allow_mixed=allow_mixed)
        if plot is not None or mcap is not None:
            figures, written = _whatif_files(store, episode_id, where, plot, mcap, p)
    except (W.WhatIfError, StoreError) as err:
        options.fail(str(err))
    if json_out:
        typer.echo(options.json_text(answer))
    elif episode_id is not None:
        _print_whatif(answer)
    else:
        _print_transitions(answer)
    if not json_out:
        for path in figures:
            typer.echo(f"figure: {options.printable(str(path))}")
        for path in written:
            typer.echo(f"mcap: {options.printable(str(path))}")


def _whatif_files(
    store: str,
    episode_id: str | None,
    where: str | None,
    plot: Path | None,
    mcap: Path | None,
    params: Params | None,
) -> tuple[list[Path], list[Path]]:
    """The figures (``--plot``) and the MCAP files (``--mcap``) of one episode or of the
    episodes ``where`` selects; matplotlib and the viewer are loaded only for them."""
    from scpipeline import viewer
    from scpipeline.replay import whatif as W

    def files(
        one: Callable[[str, str, Path, Params | None], Path],
        each: Callable[[str, str, Path, Params | None], list[Path]],
        target: Path | None,
    ) -> list[Path]:
        """``one`` file for the episode, or ``each`` episode's file in the folder."""
        if target is None:
            return []
        if episode_id is not None:
            return [one(store, episode_id, target, params)]
        assert where is not None
        return each(store, where, target, params)

    return (
        files(W.plot_episode, W.plot_set, plot),
        files(viewer.write_episode_mcap, viewer.write_set_mcaps, mcap),
    )


@app.command()
def report(
    store: StoreOpt,
    out: Annotated[Path, typer.Option(help="Output folder, e.g. reports/NAME.")],
    case: Annotated[
        list[str] | None, typer.Option(help="Episode id for Fig. 11 (repeat; default: automatic).")
    ] = None,
    mcap_cases: Annotated[
        bool,
        typer.Option(
            "--mcap-cases",
            help="Also write each shown case as a Foxglove MCAP file (OUT/mcap/), linked "
            "from the counterfactual section.",
        ),
    ] = False,
    params: StoreParamsOpt = None,
    allow_mixed: AllowMixedOpt = False,
    as_of: Annotated[
        int | None,
        typer.Option(
            "--as-of",
            min=0,
            help="Build from the store as it was at this version (its generation, as a "
            "report's provenance or `scpipe store versions` names it).",
        ),
    ] = None,
    section: Annotated[
        list[str] | None,
        typer.Option(
            help="Build only this section, named by its anchor on the page (table3 for "
            "index.html#table3; repeat; default: every section; a name that is none lists "
            "them).",
        ),
    ] = None,
) -> None:
    """Build the paper's tables, figures and statistics from the store (index.html ...),
    with the store's recorded parameter set (--params laid over it)."""
    from scpipeline import viewer
    from scpipeline.replay.whatif import WhatIfError
    from scpipeline.report import build
    from scpipeline.store import StoreError

    choice = options.store_params(store, params)

    def case_file(episode_id: str, folder: Path) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        return viewer.write_episode_mcap(store, episode_id, folder, choice.params)

    try:
        build.check_sections(section)
        build.check_out_dir(out)
        result = build.build_report(
            store,
            out,
            cases=case or None,
            params=choice.params,
            params_said=choice.said,
            progress=progress.Bar("report"),
            case_files=case_file if mcap_cases else None,
            as_of=as_of,
            allow_mixed=allow_mixed,
            sections=section or None,
        )
    except (
        StoreError,
        WhatIfError,
        build.ReportPathError,
        build.ReportCaseError,
        build.ReportMixedError,
        build.ReportSectionError,
    ) as err:
        options.fail(str(err))
    typer.echo(choice.said)
    for what in result.missing:
        typer.echo(f"missing: {options.printable(what)}")
    for section_error in result.errors:
        typer.echo(f"section failed: {options.printable(section_error)}", err=True)
    typer.echo(f"report: {result.index_html}")
    typer.echo(f"episodes: {result.episodes_html}")
    if result.errors:
        raise typer.Exit(options.EXIT_PROBLEMS)


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Output folder (study/, store/, report/).")] = Path(
        "demo-out"
    ),
    subjects: Annotated[int, typer.Option(help="Number of subjects.")] = 24,
    seed: Annotated[int, typer.Option(help="Seed of the synthetic study.")] = 0,
    workers: WorkersOpt = 2,
    params: ParamsOpt = None,
    population: PopulationOpt = "paper",
) -> None:
    """The whole pipeline on a synthetic study: simulate -> ingest -> replay -> report."""
    from scpipeline.app.demo import run_demo

    p = options.load_params(params, population)
    try:
        res = run_demo(
            out,
            subjects=subjects,
            seed=seed,
            workers=workers,
            params=p,
            say=typer.echo,
            progress=progress.Bar("demo"),
        )
    except FileExistsError as err:
        options.fail(str(err))
    for line in res.problems:
        typer.echo(f"problem: {options.printable(line)}", err=True)
    times = ", ".join(f"{k} {v:.0f} s" for k, v in res.seconds.items())
    typer.echo(f"{res.episodes} episodes, {res.replays} replays ({times})")
    typer.echo(f"largest self-replay deviation: {res.fidelity_max_m:.3g} m")
    typer.echo(f"report: {res.index_html.resolve()}")
    if res.problems:
        raise typer.Exit(options.EXIT_PROBLEMS)


@app.command()
def calibrate(
    samples: Annotated[int, typer.Option(help="Sampled scenarios per candidate.")] = 2000,
    seed: Annotated[int, typer.Option(help="Seed of scenarios and candidates.")] = 0,
    out: Annotated[Path, typer.Option(help="Parameter file to write (TOML).")] = Path(
        "params.toml"
    ),
    candidates: Annotated[int, typer.Option(help="Candidates of the random search.")] = 32,
    workers: WorkersOpt = 2,
    plot: Annotated[
        Path | None, typer.Option(help="Pareto plot PNG (default: next to --out).")
    ] = None,
    params: ParamsOpt = None,
) -> None:
    """Calibrate the SC weights by randomly sampled simulations (Pareto front, chosen set)."""
    from scpipeline.explore import calibrate

    if samples < 1 or candidates < 1:
        options.fail("--samples and --candidates must be at least 1")
    base = options.load_params(params)
    result = calibrate.calibrate(
        samples=samples,
        seed=seed,
        candidates=candidates,
        base=base,
        workers=workers,
        progress=progress.Bar("calibrate"),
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
    workers: WorkersOpt = 2,
    plot: Annotated[Path | None, typer.Option(help="Plot PNG.")] = None,
    csv: Annotated[Path | None, typer.Option(help="Write the table as CSV.")] = None,
    params: ParamsOpt = None,
) -> None:
    """Outcome rates per algorithm across parameter ranges (a table and a plot)."""
    from scpipeline.core.params import ParamError
    from scpipeline.explore import sensitivity

    base = options.load_params(params)
    try:
        df = sensitivity.sensitivity(
            specs,
            samples=samples,
            seed=seed,
            base=base,
            workers=workers,
            progress=progress.Bar("sensitivity"),
        )
    except (sensitivity.SpecError, ParamError) as err:
        options.fail(str(err))
    typer.echo(df.to_string(index=False))
    if csv is not None:
        df.to_csv(csv, index=False, lineterminator="\n")
    if plot is not None:
        sensitivity.plot_sensitivity(df, plot)
        typer.echo(f"plot: {plot}")


def _print_whatif(answer: dict[str, Any]) -> None:
    """The logged run beside each replay, one column each; an invalid replay's outcomes are
    not shown (its reason is a footnote under the table). Store strings are printed
    escaped (:func:`options.printable`)."""
    from scpipeline.replay.whatif import SHOWN as KEYS

    def label(r: dict[str, Any]) -> str:
        role = r.get("av_replaces") or "av"  # real data: the AV took the yielder's or leader's
        name = f"{r['algorithm']}/{r['hv_mode']}" + ("" if role == "av" else f" ({role})")
        return options.printable(name)

    cols = [("logged", answer["logged"])] + [(label(r), r) for r in answer["replays"]]
    notes: list[str] = []
    shown: list[tuple[str, dict[str, Any]]] = []
    for name, c in cols:
        reason = c.get("invalid_reason") if name != "logged" else None
        if reason:
            notes.append(f"[{len(notes) + 1}] {name}: {options.printable(str(reason))}")
            c = {"invalid_reason": f"yes [{len(notes)}]"}
        elif name != "logged":
            c = {**c, "invalid_reason": "no"}
        shown.append((name, c))
    eid, logged_alg = answer["episode_id"], answer["logged"].get("algorithm")
    typer.echo(f"episode {options.cell(eid)} (logged algorithm {options.cell(logged_alg)})")
    names = {"invalid_reason": "invalid"}
    width = max(len(names.get(k, k)) for k in KEYS) + 2
    widths = [max(12, len(name) + 2) for name, _ in shown]
    typer.echo(
        "".ljust(width) + "".join(n.rjust(w) for (n, _), w in zip(shown, widths, strict=True))
    )
    for key in KEYS:
        typer.echo(
            names.get(key, key).ljust(width)
            + "".join(
                options.cell(c.get(key)).rjust(w) for (_, c), w in zip(shown, widths, strict=True)
            )
        )
    for line in notes:
        typer.echo(line)
    if not answer["replays"]:  # say why the table has the logged run only
        why = (
            "the interaction failed (the truck drove more than the failed-overspeed margin "
            "over the limit: docs/model.md section 9), and failed interactions are not replayed"
            if answer["logged"].get("failed")
            else "none stored (scpipe replay adds them)"
        )
        typer.echo(f"no replays: {why}")
    overlap = [n for n, c in shown if _negative_pet_apart(c)]
    if overlap:
        typer.echo(f"pet_s < 0 without a collision ({', '.join(overlap)}): {PET_APART}")
    if answer.get("params"):
        typer.echo(options.printable(str(answer["params"])))
    for r in answer.get("stale", []):
        typer.echo(
            f"left out: {options.printable(str(r.get('algorithm')))}/"
            f"{options.printable(str(r.get('hv_mode')))}: {options.printable(str(r.get('why')))}"
        )


#: Why a run can have a negative PET and no collision (docs/model.md section 9).
PET_APART = (
    "both vehicles were in the conflict area (the square where the lanes cross) at once, "
    "but their footprints, narrower than the lanes, never overlapped (docs/model.md section 9)"
)


def _negative_pet_apart(run: dict[str, Any]) -> bool:
    """The run's PET is negative (the lagging vehicle entered the conflict area before the
    leading one had cleared it) while its footprints never touched."""
    pet = run.get("pet_s")
    return isinstance(pet, int | float) and pet < 0 and run.get("collision") is False


def _print_transitions(answer: dict[str, Any]) -> None:
    typer.echo(f"{answer['n_episodes']} episodes where {options.printable(answer['where'])}")
    rows = [r for r in answer["transitions"] if r.get("n")]  # the transitions that occur
    if rows:
        keys = list(rows[0])
        cells = [[options.cell(r[k]) for k in keys] for r in rows]
        numeric = [isinstance(rows[0][k], int | float) for k in keys]
        widths = [max([len(k), *(len(c[i]) for c in cells)]) for i, k in enumerate(keys)]

        def line(values: list[str]) -> str:
            return "  ".join(
                v.rjust(w) if num else v.ljust(w)
                for v, w, num in zip(values, widths, numeric, strict=True)
            ).rstrip()

        typer.echo(line(keys))
        for c in cells:
            typer.echo(line(c))
    inv = answer.get("invalid", {})
    if inv.get("n"):
        runs = ", ".join(
            f"{options.printable(str(r['algorithm']))}/{options.printable(str(r['hv_mode']))} "
            f"{r['n']}"
            for r in inv.get("by_run", [])
        )
        typer.echo(
            f"left out: {inv['n']} of {inv['of']} replays invalid ({runs}; --json lists them)"
        )
    if answer.get("stale"):
        typer.echo(
            f"left out: {len(answer['stale'])} stale replays (their log was ingested again "
            "since; scpipe replay brings them back)"
        )
    typer.echo("episodes:")
    for e in answer["episodes"]:
        typer.echo(
            "  "
            + "  ".join(options.cell(e[k]) for k in ("episode_id", "algorithm", "logged_class"))
        )


#: The outcomes ``sim`` prints, with their labels.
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
    ("av_peak_decel_mps2", "AV peak decel (m/s^2)"),
    ("av_clear_time_s", "AV clear (s)"),
)


def _print_outcomes(rows: list[tuple[str, dict[str, Any]]]) -> None:
    width = max(len(label) for _, label in SHOWN) + 2
    typer.echo("".ljust(width) + "".join(name.rjust(10) for name, _ in rows))
    for key, label in SHOWN:
        typer.echo(
            label.ljust(width) + "".join(options.cell(o.get(key)).rjust(10) for _, o in rows)
        )


def main() -> None:  # pragma: no cover - entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
