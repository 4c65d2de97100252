"""The parameter tree (scpipeline.core.params) against the defaults in docs/model.md."""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import pytest

from scpipeline.core.params import (
    AEBParams,
    CabParams,
    ParamError,
    Params,
    VisibilityParams,
    fit_bounds,
    from_dict,
    replace,
    to_dict,
)

P = Params()

# (section, key as in TOML, docs/model.md default)
DEFAULTS: list[tuple[str, str, Any]] = [
    # section 1: geometry
    ("scenario", "lane_width", 3.5),
    ("scenario", "av_length", 4.6),
    ("scenario", "av_width", 1.8),
    ("scenario", "hv_length", 12.0),
    ("scenario", "hv_width", 2.5),
    # section 7.1: protocol
    ("scenario", "spawn_distance_m", 120.0),
    ("scenario", "av_spawn_distance_m", 120.0),
    ("scenario", "switch_on_distance_m", 100.0),
    ("scenario", "post_end_s", 6.0),
    ("scenario", "hv_vmax_margin_kmh", 15.0),
    ("scenario", "failed_overspeed_kmh", 15.0),
    # section 5 / 4: steps
    ("scenario", "dt", 0.02),
    ("scenario", "decision_period_s", 0.1),
    # section 2: cab
    ("cab", "w", 2.5),
    ("cab", "w_e", 0.75),
    ("cab", "l_e", 1.3),
    ("cab", "h_e", 2.45),
    ("cab", "h_sm", 1.75),
    ("cab", "h_fm", 2.0),
    ("cab", "cab_length", 2.3),
    ("cab", "reference_point", "front_center"),
    # section 3: visibility
    ("visibility", "omega_left", 0.0),
    ("visibility", "omega_center", 0.17),
    ("visibility", "omega_right", 0.83),
    ("visibility", "mu_left_deg", -45.0),
    ("visibility", "mu_center_deg", 0.0),
    ("visibility", "mu_right_deg", 45.0),
    ("visibility", "a_c_deg", 60.0),
    ("visibility", "a_max_deg", 120.0),
    ("visibility", "xi", 1.0),
    ("visibility", "p_min", 0.3),
    # section 4: game
    ("game", "alpha", 0.6),
    ("game", "beta", 0.4),
    ("game", "gamma", 0.3),
    ("game", "lambda", 0.2),
    ("game", "horizon_s", 2.0),
    ("game", "av_yield_accel", -2.0),
    ("game", "av_go_accel", 1.0),
    ("game", "hv_yield_accel", -2.5),
    ("game", "hv_go_accel", 0.0),
    ("game", "d_safe", 3.5),
    ("game", "v_lead_floor", 0.1),
    ("game", "visibility_at", "predicted"),
    ("game", "t_vis_s", 4.0),
    ("game", "hv_safety_form", "blend"),
    ("game", "efficiency_form", "intended"),
    ("game", "table1_form", "corrected"),
    ("game", "yield_cmd_min", -0.5),
    ("game", "yield_cmd_gain", 3.0),
    ("game", "go_cmd_gain", 1.5),
    ("game", "mixed_yield_threshold", 0.5),
    # section 5: AV
    ("av", "tau_s", 0.2),
    ("av", "accel_min", -5.0),
    ("av", "accel_max", 3.5),
    # section 7.2: AEB
    ("aeb", "horizon_s", 2.0),
    ("aeb", "tta_threshold_s", 0.83),
    ("aeb", "decel", -5.0),
    # section 6: RSS, Table 2
    ("rss", "rho_av", 0.5),
    ("rss", "rho_hv", 2.0),
    ("rss", "a_av", 3.5),
    ("rss", "a_hv", 3.0),
    ("rss", "b_av", 3.0),
    ("rss", "b_hv", 4.43),
    ("rss", "B_av", 5.0),
    ("rss", "B_hv", 8.0),
    ("rss", "priority", "av"),
    ("rss", "tolerance_m", 1e-3),
    ("rss", "tolerance_s", 1e-3),
    ("rss", "go_accel", 1.5),
    ("rss", "brake_accel", -3.0),
    # section 8: driver
    ("driver", "k_v", 0.3),
    ("driver", "accel_min", -2.0),
    ("driver", "accel_max", 1.2),
    ("driver", "delta_mean", 0.04),
    ("driver", "delta_sd", 0.08),
    ("driver", "noise_sigma", 0.15),
    ("driver", "noise_tau_s", 2.0),
    ("driver", "perception_period_s", 0.1),
    ("driver", "tau_detect_s", (0.3, 1.0)),
    ("driver", "rho_s", (0.8, 2.0)),
    ("driver", "reevaluate_s", 0.5),
    ("driver", "comfortable_decel", 2.5),
    ("driver", "seen_yield_accel", -1.0),
    ("driver", "perceived_lag_s", 0.5),
    ("driver", "g_crit_s", (1.0, 3.0)),
    ("driver", "g_0_s", (-1.5, 1.5)),
    ("driver", "stop_margin_m", 2.0),
    ("driver", "yield_decel_max", 4.43),
    ("driver", "min_stop_distance_m", 0.5),
    ("driver", "hard_decel", 8.0),
    ("driver", "confirmations", 2),
    # section 9: metrics
    ("metrics", "full_stop_speed", 0.1),
    ("metrics", "speed_bin_edges_kmh", (10.0, 30.0, 40.0, 50.0, 70.0)),
    ("metrics", "full_stop_rule", "courtesy"),
    # the revised protocol, RSS response and driver
    ("rss", "response", "blame_time"),
    ("study", "approach", "run_up"),
    ("study", "run_up_m", 150.0),
    ("driver", "a_run_mps2", (0.3, 0.9)),
    ("driver", "b_yield_mps2", (0.0, 0.5)),
    ("driver", "run_up_bound", True),
    ("population", "name", "default"),
]


@pytest.mark.parametrize(("section", "key", "expected"), DEFAULTS)
def test_model_md_default(section: str, key: str, expected: Any) -> None:
    value = to_dict(P)[section][key]
    if isinstance(expected, tuple):
        assert tuple(value) == expected
    elif isinstance(expected, str):
        assert value == expected
    else:
        assert value == pytest.approx(expected, rel=0, abs=1e-12)
        assert isinstance(value, type(expected)) or isinstance(value, float)


def test_decision_every_is_five_integration_steps() -> None:
    assert P.scenario.decision_every == 5


def test_omega_and_mu_properties_follow_the_fields() -> None:
    assert P.visibility.omega == (0.0, 0.17, 0.83)
    assert P.visibility.mu_deg == (-45.0, 0.0, 45.0)
    assert math.isclose(sum(P.visibility.omega), 1.0)


# --- invalid values ---------------------------------------------------------------------------


def _err(data: dict[str, dict[str, Any]]) -> ParamError:
    with pytest.raises(ParamError) as info:
        from_dict(data)
    return info.value


@pytest.mark.parametrize(
    ("data", "field", "rule_part"),
    [
        ({"cab": {"h_e": 1.75}}, "cab.h_e", "h_sm"),  # h_e == h_sm
        ({"cab": {"h_e": 1.5}}, "cab.h_e", "h_sm"),  # h_e < h_sm
        ({"cab": {"h_e": 1.9, "h_sm": 1.0}}, "cab.h_e", "h_fm"),  # h_e <= h_fm
        ({"cab": {"w_e": 2.5}}, "cab.w_e", "(0, w)"),  # w_e == w
        ({"cab": {"w_e": 3.0}}, "cab.w_e", "(0, w)"),
        ({"cab": {"w_e": 0.0}}, "cab.w_e", "> 0"),
        ({"cab": {"w_e": -0.1}}, "cab.w_e", "> 0"),
        ({"cab": {"l_e": math.nan}}, "cab.l_e", "finite"),
        ({"cab": {"w": math.inf}}, "cab.w", "finite"),
        ({"cab": {"h_sm": "1.75"}}, "cab.h_sm", "number"),
        ({"cab": {"reference_point": "rear"}}, "cab.reference_point", "front_center"),
        ({"visibility": {"omega_center": 0.2}}, "visibility.omega_right", "= 1"),
        ({"visibility": {"p_min": 0.0}}, "visibility.p_min", "> 0"),
        ({"visibility": {"p_min": 1.5}}, "visibility.p_min", "(0, 1]"),
        ({"visibility": {"xi": 1.2}}, "visibility.xi", "(0, 1]"),
        ({"visibility": {"xi": 0.0}}, "visibility.xi", "> 0"),
        ({"visibility": {"a_c_deg": 120.0}}, "visibility.a_max_deg", "a_c_deg"),
        ({"visibility": {"a_max_deg": 400.0}}, "visibility.a_max_deg", "360"),
        ({"visibility": {"p_min": math.nan}}, "visibility.p_min", "finite"),
        ({"game": {"lambda": 1.5}}, "game.lambda", "[0, 1]"),
        ({"game": {"alpha": -0.1}}, "game.alpha", ">= 0"),
        ({"game": {"av_yield_accel": 1.0}}, "game.av_yield_accel", "< 0"),
        ({"game": {"hv_safety_form": "other"}}, "game.hv_safety_form", "blend"),
        ({"game": {"horizon_s": True}}, "game.horizon_s", "number"),
        ({"rss": {"b_av": 6.0}}, "rss.b_av", "B_av"),
        ({"rss": {"priority": "left"}}, "rss.priority", "av"),
        ({"scenario": {"switch_on_distance_m": 130.0}}, "scenario.switch_on_distance_m", "spawn"),
        ({"scenario": {"decision_period_s": 0.03}}, "scenario.decision_period_s", "multiple"),
        ({"driver": {"confirmations": 1.5}}, "driver.confirmations", "integer"),
        ({"driver": {"rho_s": [2.0, 1.0]}}, "driver.rho_s", "low <= high"),
        (
            {"metrics": {"speed_bin_edges_kmh": [10, 40, 30, 50, 70]}},
            "metrics.speed_bin_edges_kmh",
            "increasing",
        ),
        ({"metrics": {"bins_open_ended": 1}}, "metrics.bins_open_ended", "true or false"),
        ({"metrics": {"full_stop_rule": "all"}}, "metrics.full_stop_rule", "courtesy"),
        ({"rss": {"response": "ad-rss"}}, "rss.response", "blame_time"),
        ({"study": {"approach": "fast"}}, "study.approach", "run_up"),
        ({"study": {"run_up_m": 0.0}}, "study.run_up_m", "> 0"),
        ({"driver": {"a_run_mps2": [0.0, 0.5]}}, "driver.a_run_mps2", "> 0"),
        ({"driver": {"b_yield_mps2": [-0.1, 0.5]}}, "driver.b_yield_mps2", ">= 0"),
        ({"population": {"fit_seed": 1.5}}, "population.fit_seed", "integer"),
        ({"population": {"fit_deviance": math.inf}}, "population.fit_deviance", "number"),
        (
            {"scenario": {"dt": 5e-5, "decision_period_s": 1e-4}},
            "scenario.dt",
            ">= 0.0001",
        ),
    ],
)
def test_invalid_value_is_refused_naming_field_and_rule(
    data: dict[str, dict[str, Any]], field: str, rule_part: str
) -> None:
    err = _err(data)
    assert err.field == field
    assert rule_part in err.rule
    assert field in str(err)


def test_unknown_section_and_key_are_refused() -> None:
    err = _err({"nonsense": {"x": 1}})
    assert err.field == "nonsense"
    assert "section" in err.rule
    err = _err({"cab": {"eye_height": 2.0}})
    assert err.field == "cab.eye_height"
    assert "known key" in err.rule
    err = _err({"cab": 3})  # type: ignore[dict-item]
    assert err.field == "cab"


def test_direct_construction_validates_too() -> None:
    with pytest.raises(ParamError) as info:
        CabParams(h_e=1.7)
    assert info.value.field == "h_e"
    with pytest.raises(ParamError) as info:
        VisibilityParams(omega_left=0.1)
    assert "omega" in info.value.field
    with pytest.raises(ParamError):
        AEBParams(tta_threshold_s=0.0)


def test_param_error_is_a_value_error() -> None:
    assert issubclass(ParamError, ValueError)


# --- overrides and round trip -----------------------------------------------------------------


def test_partial_override_changes_only_the_given_fields() -> None:
    q = from_dict({"visibility": {"p_min": 0.5}, "game": {"lambda": 0.4, "alpha": 1}})
    assert q.visibility.p_min == 0.5
    assert q.game.lambda_ == 0.4
    assert q.game.alpha == 1.0 and isinstance(q.game.alpha, float)  # int accepted for float
    d_new, d_old = to_dict(q), to_dict(P)
    changed = {(s, k) for s in d_old for k in d_old[s] if not _same(d_old[s][k], d_new[s][k])}
    assert changed == {("visibility", "p_min"), ("game", "lambda"), ("game", "alpha")}


def _same(a: Any, b: Any) -> bool:
    """Equal values, nan (not known) equal to nan."""
    return bool(a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)))


def test_override_over_a_base_keeps_the_base() -> None:
    base = from_dict({"cab": {"h_e": 2.6}})
    q = from_dict({"cab": {"w_e": 0.5}}, base=base)
    assert q.cab.h_e == 2.6 and q.cab.w_e == 0.5


def test_cross_field_rule_uses_the_merged_section() -> None:
    # h_sm alone would be fine, but with a lowered h_e it breaks h_e > h_sm.
    base = from_dict({"cab": {"h_e": 2.1}})
    with pytest.raises(ParamError) as info:
        from_dict({"cab": {"h_sm": 2.2}}, base=base)
    assert info.value.field == "cab.h_e"


def test_dotted_replace() -> None:
    q = replace(P, {"visibility.p_min": 0.5, "aeb.horizon_s": 3.0})
    assert q.visibility.p_min == 0.5 and q.aeb.horizon_s == 3.0
    with pytest.raises(ParamError):
        replace(P, {"p_min": 0.5})


def test_to_dict_from_dict_round_trip() -> None:
    d = to_dict(P)
    assert from_dict(copy.deepcopy(d)) == P
    # The TOML key for lambda_ is "lambda".
    assert "lambda" in d["game"] and "lambda_" not in d["game"]
    # A modified tree survives the round trip too.
    q = from_dict(
        {
            "game": {"lambda": 0.35, "table1_form": "paper"},
            "driver": {"rho_s": [0.5, 1.5]},
            "metrics": {"bins_open_ended": False},
        }
    )
    assert from_dict(to_dict(q)) == q
    assert q.driver.rho_s == (0.5, 1.5)
    # to_dict gives plain values (tuples as lists)
    assert isinstance(to_dict(q)["driver"]["rho_s"], list)


def test_fit_bounds_hold_the_defaults_of_the_free_parameters() -> None:
    bounds = fit_bounds()
    d = to_dict(P)
    assert bounds["study.run_up_m"] == (50.0, 300.0)
    assert bounds["driver.b_yield_mps2"] == (0.0, 3.0)
    assert {"driver.a_run_mps2", "driver.g_0_s", "driver.tau_detect_s", "driver.g_crit_s"} <= set(
        bounds
    )
    assert {"driver.delta_mean", "driver.delta_sd"} <= set(bounds)
    for name, (lo, hi) in bounds.items():
        sec, key = name.split(".")
        values = d[sec][key] if isinstance(d[sec][key], list) else [d[sec][key]]
        assert lo < hi and all(lo <= v <= hi for v in values), name


def test_unfitted_population_survives_the_round_trip() -> None:
    d = to_dict(P)
    assert math.isnan(d["population"]["fit_deviance"]) and d["population"]["fit_seed"] == -1
    assert from_dict(copy.deepcopy(d)) == P
    fitted = from_dict({"population": {"name": "paper", "fit_deviance": 12.5, "fit_seed": 3}})
    assert fitted != P and from_dict(to_dict(fitted)) == fitted


def test_params_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        P.cab.h_e = 3.0  # type: ignore[misc]
