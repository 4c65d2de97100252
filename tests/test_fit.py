"""The population fit (docs/model.md section 11): budget and search box, determinism for
any worker count (through ``scpipe fit --target-store``), recovery of known parameters
from a study simulated with them, and the bootstrap p-value's calibration."""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from scpipeline.app import cli
from scpipeline.common import table3
from scpipeline.contract import paper, tables, vocabulary
from scpipeline.core import params as core_params
from scpipeline.core.params import Params
from scpipeline.explore import fit, fit_study
from scpipeline.store import Store

#: The tests' model: a coarse integration step (five times fewer steps than the default),
#: the same for the target and the fit, so that small fits run in seconds.
COARSE = {"scenario.dt": 0.1}


def _coarse() -> Params:
    return core_params.replace(Params(), COARSE)


def test_budget_parses_and_refuses_bad_items() -> None:
    b = fit.Budget.parse("design=16, replicates=3")
    assert (b.design, b.replicates, b.refine) == (16, 3, fit.Budget().refine)
    assert fit.Budget.parse(b.text()) == b
    with pytest.raises(ValueError, match="KEY=N"):
        fit.Budget.parse("points=3")
    with pytest.raises(ValueError, match="not an integer"):
        fit.Budget.parse("design=many")
    with pytest.raises(ValueError, match="replicates"):
        fit.Budget(replicates=0)


def test_search_space_follows_the_fit_bounds() -> None:
    bounds = core_params.fit_bounds()
    space = fit.search_space()
    assert {d.key for d in space} == set(bounds)
    ranges = [k for k, v in core_params.to_dict(Params())["driver"].items() if isinstance(v, list)]
    for d in space:
        lo, hi = bounds[d.key]
        if d.part == "half":
            assert d.key.split(".")[1] in ranges
            assert (d.lo, d.hi) == (0.0, (hi - lo) / 2)
        else:
            assert (d.lo, d.hi) == (lo, hi)
    with pytest.raises(ValueError, match=r"game\.alpha"):
        fit.search_space(["game.alpha"])  # an algorithm's parameter is never fitted
    # a range point: centre +- half, clipped to the bounds, rounded as the file writes it
    (c, h) = fit.search_space(["driver.g_0_s"])
    lo, hi = bounds["driver.g_0_s"]
    vals = fit.values_of((c, h), (hi - 0.1, 0.3333333))
    assert vals["driver.g_0_s"] == [round(hi - 0.4333333, fit.DECIMALS), hi]


def _store_of(root: Path, n_subjects: int, seed: int) -> Path:
    """A store whose episodes table holds one simulated nosc-only study's outcomes."""
    params = _coarse()
    design = fit_study.Design(n_subjects=n_subjects, algorithms=("nosc",))
    rows = []
    for alg, o in fit_study.study_outcomes(params, seed, design.n_subjects, design.algorithms):
        for i in range(o.speed_bin.size):
            rows.append(
                {
                    "episode_id": f"{alg}-{i}",
                    "subject_id": f"S{i % n_subjects:02d}",
                    "algorithm": alg,
                    "speed_bin": str(o.speed_bin[i]),
                    **{name: bool(o.values[name][i]) for name in ("danger", "full_stop", "failed")},
                    **{
                        f"{name}_valid": bool(o.valid[name][i])
                        for name in ("danger", "full_stop", "failed")
                    },
                }
            )
    store = Store.create(root)
    # the registry's episodes frame: the columns not set here are null
    store.write_part("study", {"episodes": tables.table("episodes").frame(rows)})
    return root


def test_fit_command_is_deterministic_for_any_worker_count(tmp_path: Path) -> None:
    store = _store_of(tmp_path / "store", n_subjects=2, seed=11)
    base = tmp_path / "coarse.toml"
    base.write_text("[scenario]\ndt = 0.1\n", encoding="utf-8")
    runner = CliRunner()
    texts = []
    for workers in (1, 2):
        out = tmp_path / f"fit{workers}.toml"
        res = runner.invoke(
            cli.app,
            [
                "fit",
                "--target-store",
                str(store),
                "--seed",
                "3",
                "--free",
                "driver.delta_mean",
                "--budget",
                "design=2,refine=1,replicates=1,starts=1,validation=1,bootstrap=1",
                "--workers",
                str(workers),
                "--params",
                str(base),
                "--out",
                str(out),
            ],
        )
        assert res.exit_code == 0, res.output
        texts.append(out.read_bytes())
        assert "bootstrap p-value" in res.output and "Pearson" in res.output
    assert texts[0] == texts[1]
    tree = tomllib.loads(texts[0].decode())
    pop = tree["population"]
    assert pop["name"] == "store" and pop["fit_target"] == f"store:{store}"
    assert pop["fit_seed"] == 3 and pop["fit_replicates"] == 1
    # the base point and two design points, two modes each, then one refinement step
    assert pop["fit_evaluations"] == (1 + 2) * 2 + 1
    assert "--workers" not in pop["fit_command"] and "--seed 3" in pop["fit_command"]
    assert len(pop["fit_heldout_seeds"].split(",")) == 2
    assert set(tree) == {"driver", "rss", "population"}
    lo, hi = core_params.fit_bounds()["driver.delta_mean"]
    assert lo <= tree["driver"]["delta_mean"] <= hi
    core_params.from_dict(tree)  # a valid overlay of the parameter tree


def test_fit_command_refuses_bad_input(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(cli.app, ["fit", "--target", "table4", "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "--target must be paper" in res.output
    res = runner.invoke(cli.app, ["fit", "--budget", "design=0"])
    assert res.exit_code == 2 and "budget design" in res.output
    res = runner.invoke(cli.app, ["fit", "--free", "rss.rho_av"])
    assert res.exit_code == 2 and "cannot fit rss.rho_av" in res.output
    res = runner.invoke(cli.app, ["fit", "--target-store", str(tmp_path / "none")])
    assert res.exit_code == 2 and "none" in res.output
    assert not (tmp_path / "x").exists()


def test_fit_recovers_a_known_run_up_distance() -> None:
    """The run-up D_run sets the speeds at switch-on, so the bin totals: a target simulated
    at D_run = 90 m (bounds 50-300 m) is fitted back within 25 m."""
    truth = {"study.run_up_m": 90.0}
    design = fit_study.Design(n_subjects=4, algorithms=("nosc",))
    studies = design.simulate(core_params.replace(_coarse(), truth), list(range(1000, 1012)))
    target = {k: float(np.mean([s[k] for s in studies])) for k in studies[0]}
    result = fit.fit(
        target,
        design,
        base=_coarse(),
        free=list(truth),
        modes=("blame_time",),
        budget=fit.Budget(design=4, refine=6, replicates=4, starts=1, validation=1, bootstrap=1),
        seed=5,
    )
    assert abs(result.values()["study.run_up_m"] - truth["study.run_up_m"]) < 25.0
    assert result.search_deviance <= min(e.deviance for e in result.trace if e.stage == "design")


@dataclass(frozen=True)
class _PoissonDesign:
    """A stand-in model: every cell Poisson with mean 6 (1 + 4 delta_mean), seeded by the
    study seed (fast, and its p-value distribution is known: uniform)."""

    algorithms: tuple[str, ...] = vocabulary.ALGORITHMS

    def simulate(
        self, params: Params, seeds: Sequence[int], only: Sequence[str] | None = None
    ) -> list[table3.Cells]:
        algs = tuple(only) if only else None
        return self.simulate_studies([fit_study.Study(params, s, algs) for s in seeds])

    def simulate_studies(self, studies: Sequence[fit_study.Study]) -> list[table3.Cells]:
        out = []
        for study in studies:
            lam = 6.0 * (1 + 4 * study.params.driver.delta_mean)
            rng = np.random.default_rng(study.seed)
            out.append(
                {
                    (a, c): float(rng.poisson(lam))
                    for a in (study.algorithms or self.algorithms)
                    for c in paper.TABLE3_CELLS
                }
            )
        return out


def test_bootstrap_p_value_is_uniform_for_targets_from_the_model() -> None:
    design = _PoissonDesign()
    params = Params()
    val, boot = list(range(100, 140)), list(range(200, 400))
    p_model = []
    for k in range(60):
        (target,) = design.simulate(params, [10_000 + k])
        p_model.append(fit.validate(params, target, design, val, boot)["p_value"])
    p = np.array(p_model)
    assert 0.35 < p.mean() < 0.65
    assert np.mean(p < 0.1) < 0.2 and np.mean(p > 0.9) < 0.2
    (far,) = design.simulate(core_params.replace(params, {"driver.delta_mean": 0.2}), [7])
    assert fit.validate(params, far, design, val, boot)["p_value"] < 0.01


def test_bootstrap_p_value_is_sane_on_a_simulated_study() -> None:
    design = fit_study.Design(n_subjects=2, algorithms=("nosc",))
    params = _coarse()
    (own,) = design.simulate(params, [424242])
    check = fit.validate(params, own, design, list(range(8)), list(range(8, 24)))
    assert check["p_value"] > 0.01
    far_params = core_params.replace(params, {"study.run_up_m": 50.0})
    (far,) = design.simulate(far_params, [424242])
    assert fit.validate(params, far, design, list(range(8)), list(range(8, 24)))["p_value"] < 0.05


def test_the_base_point_is_a_candidate_of_the_design() -> None:
    """The search starts from the base population's own point: values_of inverts point_of,
    so the first design candidate is the base population itself."""
    space = fit.search_space()
    base = Params()
    x = fit.point_of(base, space)
    tree = core_params.to_dict(base)
    for name, value in fit.values_of(space, x).items():
        sec, key = name.split(".", 1)
        want = tree[sec][key]
        if isinstance(want, list | tuple):
            assert value == pytest.approx([float(w) for w in want], abs=1e-4), name
        else:
            assert value == pytest.approx(float(want), abs=1e-4), name
