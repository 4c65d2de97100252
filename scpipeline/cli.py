"""The `scpipe` command line. Each command parses its options and calls one library
function; errors in the user's input end with a one-line message, never a traceback."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer

from scpipeline import paramfile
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


def fail(message: str, code: int = 2) -> NoReturn:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def load_params(path: Path | None) -> Params:
    try:
        return paramfile.load(path)
    except paramfile.ParamFileError as err:
        fail(str(err))


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


@params_app.command("show")
def params_show(params: ParamsOpt = None) -> None:
    """Print the parameter set (defaults, or overridden by --params) as TOML."""
    typer.echo(paramfile.dumps(load_params(params)))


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
    from scpipeline.sim import run_scenario

    p = load_params(params)
    if hv not in ("reactive", "constant"):
        fail(f"--hv must be reactive or constant, not {hv!r}")
    algorithms = ["sc", "nosc", "rss"] if compare else [algorithm]
    for a in algorithms:
        if a not in ("sc", "nosc", "rss"):
            fail(f"--algorithm must be sc, nosc or rss, not {a!r}")
    if not 0 < speed_kmh <= 200:
        fail(f"--speed-kmh must be in (0, 200], not {speed_kmh}")
    limit = speed_kmh if limit_kmh is None else limit_kmh
    results = run_scenario(algorithms, speed_kmh, limit, hv, seed, p)
    if plot is not None:
        from scpipeline.plots import interaction_figure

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
        return f"{v:.2f}" if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    return str(v)


def _print_outcomes(rows: list[tuple[str, dict[str, Any]]]) -> None:
    width = max(len(label) for _, label in SHOWN) + 2
    typer.echo("".ljust(width) + "".join(name.rjust(10) for name, _ in rows))
    for key, label in SHOWN:
        typer.echo(label.ljust(width) + "".join(_cell(o.get(key)).rjust(10) for _, o in rows))


def main() -> None:  # pragma: no cover - entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
