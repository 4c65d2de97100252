"""AV dynamics with the lower-level lag (docs/model.md section 5) and AEB (section 7.2)."""

from __future__ import annotations

import numpy as np

from scpipeline.contract.vocabulary import STOPPED_SPEED_MPS
from scpipeline.core.params import AEBParams, AVParams

__all__ = [
    "aeb_command",
    "aeb_trigger",
    "aeb_trigger_gap",
    "av_step",
    "constant_speed_arrival",
    "integrate",
    "tta_at_end",
]


def av_step(
    v: np.ndarray, a: np.ndarray, a_cmd: np.ndarray, dt: float, av: AVParams
) -> tuple[np.ndarray, np.ndarray]:
    """Actual acceleration follows the command through a first-order lag ``tau``.

    Returns ``(a_new, v_new)``: ``a_new`` is the lag state after one step (exact
    discretisation), bounded to ``[accel_min, accel_max]``; ``v_new = max(v + a_new dt, 0)``.
    A stopped vehicle does not reverse: its acceleration is held at >= 0.
    """
    gain = 1.0 - np.exp(-dt / av.tau_s)
    # The method: np.clip's own ufunc, without its dispatch (a step's dearest operation).
    a_new = (a + (a_cmd - a) * gain).clip(av.accel_min, av.accel_max)
    v_new = np.maximum(v + a_new * dt, 0.0)
    a_new = np.where(v_new <= 0.0, np.maximum(a_new, 0.0), a_new)
    return a_new, v_new


def integrate(
    s: np.ndarray, v: np.ndarray, a: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Explicit update of a point mass: ``v += a dt`` (clamped at 0), then ``s += v dt``."""
    v_new = np.maximum(v + a * dt, 0.0)
    return s + v_new * dt, v_new


def constant_speed_arrival(dist: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``L / v``: 0 once inside, ``inf`` when stopped short of the area."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return _arrival(dist, v)


def _arrival(dist: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`constant_speed_arrival` with the caller's error state (a zero speed divides
    by zero in a discarded branch)."""
    t = np.where(v > STOPPED_SPEED_MPS, np.maximum(dist, 0.0) / v, np.inf)  # fresh, full shape
    np.copyto(t, 0.0, where=dist <= 0)
    return t


def aeb_trigger(
    av_dist: np.ndarray,
    av_speed: np.ndarray,
    hv_dist: np.ndarray,
    hv_speed: np.ndarray,
    aeb: AEBParams,
) -> np.ndarray:
    """AEB engages when ``min(t_AV, t_HV) <= horizon`` and ``|t_AV - t_HV| < threshold``."""
    return aeb_trigger_gap(av_dist, av_speed, hv_dist, hv_speed, aeb)[0]


def aeb_trigger_gap(
    av_dist: np.ndarray,
    av_speed: np.ndarray,
    hv_dist: np.ndarray,
    hv_speed: np.ndarray,
    aeb: AEBParams,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`aeb_trigger` and the gap ``|t_AV - t_HV|`` of the constant-speed arrival
    times it compares (nan where both are infinite)."""
    with np.errstate(divide="ignore", invalid="ignore"):  # once: it runs at every step
        t_av = _arrival(av_dist, av_speed)
        t_hv = _arrival(hv_dist, hv_speed)
        gap = np.abs(t_av - t_hv)  # inf - inf: nan
        close = gap < aeb.tta_threshold_s
    return (np.minimum(t_av, t_hv) <= aeb.horizon_s) & close, gap


def tta_at_end(
    av_dist: np.ndarray,
    av_v: np.ndarray,
    hv_dist: np.ndarray,
    hv_v: np.ndarray,
    full_stop_speed: float,
) -> np.ndarray:
    """The TTA of an interaction at its end step (docs/model.md section 9), s: the lagging
    vehicle's ``max(L, 0) / v``, 0 when both have reached the conflict area, -1 when the
    lagging vehicle is below ``full_stop_speed`` (a full stop). The arithmetic of the
    ``tta_s`` metric, so that ``aeb.trigger = "at_end"`` engages exactly on the cases that
    metric counts as danger."""
    av_reached = av_dist <= 0
    lag_d = np.where(av_reached, hv_dist, av_dist)
    lag_v = np.where(av_reached, hv_v, av_v)
    both = av_reached & (hv_dist <= 0)
    stopped = (lag_v < full_stop_speed) & ~both
    with np.errstate(divide="ignore", invalid="ignore"):
        tta = np.where(both, 0.0, np.maximum(lag_d, 0.0) / lag_v)
    return np.where(stopped, -1.0, tta)


def aeb_command(av_speed: np.ndarray, aeb: AEBParams) -> np.ndarray:
    """The AEB command: full braking, 0 once stopped."""
    return np.where(av_speed > 0.0, aeb.decel, 0.0)
