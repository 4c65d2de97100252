"""The truck driver's blind zone and the AV's visibility probability F(theta).

Eq. 1 (blind-zone extents), the blind-zone region (docs/model.md section 2) and
Eqs. 2-4 (F(theta), docs/model.md section 3). Bearings are in degrees, 0 straight ahead,
positive to the driver's right, in (-180, 180].

Truck frame: ``u`` forward from the front bumper plane, ``v`` to the left of the centreline.
"""

from __future__ import annotations

import functools

import numpy as np

from scpipeline.core.geometry import Crossing
from scpipeline.core.params import CabParams, VisibilityParams

__all__ = [
    "av_reference_point",
    "bearing_deg",
    "blind_zone",
    "in_blind_zone",
    "observe",
    "observe_paper",
    "observe_truck_frame",
    "on_paths",
    "paper_truck_frame",
    "probability",
    "truck_frame",
]


_RAD2DEG = 180.0 / np.pi


def blind_zone(cab: CabParams | None = None) -> tuple[float, float, float]:
    """Eq. 1: blind-zone extents ``(L_left, L_right, L_front)`` in m.

    ``L_left = h_sm w_e / (h_e - h_sm)``, ``L_right = h_sm (w - w_e) / (h_e - h_sm)``,
    ``L_front = h_fm l_e / (h_e - h_fm)``; the cab is validated when it is built.
    """
    cab = cab or CabParams()
    l_left = cab.h_sm * cab.w_e / (cab.h_e - cab.h_sm)
    l_right = cab.h_sm * (cab.w - cab.w_e) / (cab.h_e - cab.h_sm)
    l_front = cab.h_fm * cab.l_e / (cab.h_e - cab.h_fm)
    return l_left, l_right, l_front


def _same_shape(u: np.ndarray, v: np.ndarray, l_front: np.ndarray | None) -> bool:
    """Whether the points' result has the shape of ``v`` (``u``, ``v`` and ``l_front``
    broadcast to it)."""
    if not isinstance(u, np.ndarray) or not isinstance(v, np.ndarray) or u.shape != v.shape:
        return False
    return l_front is None or np.broadcast_shapes(v.shape, np.shape(l_front)) == v.shape


def in_blind_zone(
    u: np.ndarray,
    v: np.ndarray,
    cab: CabParams | None = None,
    l_front: np.ndarray | None = None,
) -> np.ndarray:
    """Whether truck-frame points ``(u, v)`` (m) lie in the blind zone (area 1, Fig. 3).

    The union of the front band ``0 <= u <= L_front`` across
    ``-(w/2 + L_right) <= v <= w/2 + L_left`` and the two side bands beside the cab
    (``-cab_length <= u < 0``) reaching ``L_left`` / ``L_right`` beyond the cab's sides.
    ``l_front``: the front extent per point (broadcast against ``u``; None: the cab's).
    """
    cab = cab or CabParams()
    l_left, l_right, cab_front = blind_zone(cab)
    front: np.ndarray | float = cab_front if l_front is None else l_front
    half = cab.w / 2
    # front | left | right with the lateral range shared: both side bands lie inside the
    # front band's lateral range (L_left, L_right > 0), and beside the cab they are the
    # part outside the cab's width (same booleans, fewer array operations).
    across = (v >= -(half + l_right)) & (v <= half + l_left)
    if not np.count_nonzero(across) and _same_shape(u, v, l_front):
        return across  # usual away from the truck: nowhere in the lateral range
    ahead = (u >= 0) & (u <= front)
    beside = (u >= -cab.cab_length) & (u < 0) & ((v >= half) | (v <= -half))
    return across & (ahead | beside)


def probability(
    theta_deg: np.ndarray | float, params: VisibilityParams | None = None
) -> np.ndarray:
    """Eqs. 2-4: F(theta) for bearings in degrees (the blind zone is NOT applied here).

    ``F = sum_i omega_i f_i``, ``f_i = xi`` within ``A_c/2`` of the head angle ``mu_i``,
    ``xi * p_min ** (((2d - A_c) / (A_max - A_c)) ** 2)`` out to ``A_max/2``, else 0,
    with ``d`` the angular distance ``|theta - mu_i|`` wrapped into [0, 180]. Any finite
    bearing is accepted (taken modulo 360); NaN gives NaN. Returns an array shaped like the
    input.
    """
    vis = params or VisibilityParams()
    theta = np.asarray(theta_deg, dtype=float)
    outside = (theta <= -180.0) | (theta > 180.0)
    if np.count_nonzero(outside):  # any real bearing into (-180, 180]; the usual range stays
        turned = np.remainder(theta, 360.0)  # exact, in [0, 360)
        turned = np.where(turned > 180.0, turned - 360.0, turned)
        theta = np.where(outside, turned, theta)
    return _probability(theta, vis)


def _probability(theta: np.ndarray, vis: VisibilityParams) -> np.ndarray:
    """:func:`probability` of bearings (float array) already in (-180, 180] (or NaN), as
    :func:`bearing_deg` gives them. The head angles of non-zero attention are evaluated
    together, along a new first axis (one operation each instead of one per head angle),
    and summed in their order, each element with the arithmetic of one head angle."""
    omega, mu = _heads(vis.omega, vis.mu_deg, theta.ndim)
    if omega is None:
        return np.zeros_like(theta)
    d = np.abs(theta - mu)
    wrap = d > 180.0
    if np.count_nonzero(wrap):  # the wrapped angular distance; the (slow) remainder only there
        r = d[wrap] % 360.0
        d[wrap] = np.minimum(r, 360.0 - r)
    # z <= 0 within A_c/2 of the head angle, where xi * p_min ** 0 is exactly xi; beyond
    # A_max/2 the factor (d <= A_max/2) is 0 (the same values as a two-way where).
    width = vis.a_max_deg - vis.a_c_deg
    z = np.maximum((2 * d - vis.a_c_deg) / width, 0.0)
    f = vis.xi * np.exp(np.log(vis.p_min) * z * z)  # xi * p_min ** z^2, Eq. 4
    f *= d <= vis.a_max_deg / 2
    terms = omega * f
    # The first term starts the sum (0 + x == x: every term is >= 0, no -0.0).
    total = terms[0]
    for term in terms[1:]:
        total = total + term
    return np.asarray(total)


@functools.lru_cache(maxsize=32)
def _heads(
    omega: tuple[float, ...], mu: tuple[float, ...], ndim: int
) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
    """The attention probabilities and head angles (deg) with ``omega != 0``, shaped
    (K, 1, ...) against bearings of ``ndim`` dimensions (read-only); None if there are none."""
    kept = [(w, m) for w, m in zip(omega, mu, strict=True) if w != 0]
    if not kept:
        return None, None
    shape = (len(kept),) + (1,) * ndim
    out = tuple(np.array(x, dtype=float).reshape(shape) for x in zip(*kept, strict=True))
    for x in out:
        x.flags.writeable = False
    return out[0], out[1]


def truck_frame(
    hv_x: np.ndarray,
    hv_y: np.ndarray,
    hv_cos: np.ndarray,
    hv_sin: np.ndarray,
    px: np.ndarray,
    py: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """World points ``(px, py)`` in the truck frame of an HV whose front-bumper centre is
    ``(hv_x, hv_y)`` with unit heading vector ``(hv_cos, hv_sin)``."""
    dx = px - hv_x
    dy = py - hv_y
    return dx * hv_cos + dy * hv_sin, -dx * hv_sin + dy * hv_cos


def bearing_deg(u: np.ndarray, v: np.ndarray, cab: CabParams | None = None) -> np.ndarray:
    """Bearing (deg, positive to the right) of truck-frame points from the driver's eye.

    The eye sits at ``u = -l_e``, ``v = w/2 - w_e`` (left-hand drive).
    """
    cab = cab or CabParams()
    du = u + cab.l_e
    dv = v - (cab.w / 2 - cab.w_e)
    # x * (180 / pi) is how numpy computes np.degrees (the same bits, several times faster).
    theta = np.arctan2(-dv, du) * _RAD2DEG
    # atan2(-0.0, negative) is -180; the bearing's range is (-180, 180].
    low = theta <= -180.0
    if np.count_nonzero(low):
        theta = np.where(low, theta + 360.0, theta)
    return theta


def paper_truck_frame(
    crossing: Crossing, av_s: np.ndarray, hv_s: np.ndarray, cab: CabParams
) -> tuple[np.ndarray, np.ndarray] | None:
    """The AV's front-bumper centre in the truck frame, ``(u, v)``, on the paper's layout
    (``Crossing.axis_starts``) for AV/HV arc lengths ``av_s``/``hv_s``; None for any other
    crossing or reference point.

    The HV heads along +x and the AV along +y, so the truck frame is a translation:
    ``u = dx``, ``v = dy``, with the operations of ``Paths.frame`` and :func:`truck_frame`
    whose factors are an exact 0 or 1 left out (the same values; only the sign of an exact
    zero can differ, which no later comparison or bearing sees)."""
    axes = crossing.axis_starts
    if axes is None or cab.reference_point != "front_center":
        return None
    x_av, y_av, x_hv, y_hv = axes
    return x_av - (x_hv + hv_s), (y_av + av_s) - y_hv


def observe_paper(
    crossing: Crossing,
    av_s: np.ndarray,
    hv_s: np.ndarray,
    cab: CabParams,
    vis: VisibilityParams,
    l_front: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`observe` at AV/HV arc lengths of any (same) shape on the paper's layout
    (:func:`paper_truck_frame`), element by element; None where that layout does not
    apply (the caller then takes the general path). The layout is every episode's: the
    arc lengths may be of any episodes of ``crossing``, or a selection of them.
    ``l_front``: the blind zone's front extent, broadcast against the arc lengths (None:
    the cab's)."""
    uv = paper_truck_frame(crossing, av_s, hv_s, cab)
    return None if uv is None else observe_truck_frame(uv[0], uv[1], cab, vis, l_front)


def av_reference_point(
    av_x: np.ndarray,
    av_y: np.ndarray,
    av_cos: np.ndarray,
    av_sin: np.ndarray,
    av_length: np.ndarray,
    av_width: np.ndarray,
    hv_x: np.ndarray,
    hv_y: np.ndarray,
    hv_cos: np.ndarray,
    hv_sin: np.ndarray,
    cab: CabParams,
) -> tuple[np.ndarray, np.ndarray]:
    """The AV point that decides visibility, in the truck frame (docs/model.md section 2).

    ``front_center``: centre of the front bumper; ``center``: the footprint centre;
    ``nearest_corner``: the footprint corner nearest to the driver's eye.
    """
    ch, sh = av_cos, av_sin
    if cab.reference_point == "front_center":
        return truck_frame(hv_x, hv_y, hv_cos, hv_sin, av_x, av_y)
    if cab.reference_point == "center":
        return truck_frame(
            hv_x, hv_y, hv_cos, hv_sin, av_x - ch * av_length / 2, av_y - sh * av_length / 2
        )
    best: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    eye_u, eye_v = -cab.l_e, cab.w / 2 - cab.w_e
    for along in (0.0, 1.0):
        for side in (-0.5, 0.5):
            px = av_x - ch * av_length * along - sh * av_width * side
            py = av_y - sh * av_length * along + ch * av_width * side
            u, v = truck_frame(hv_x, hv_y, hv_cos, hv_sin, px, py)
            d = (u - eye_u) ** 2 + (v - eye_v) ** 2
            if best is None:
                best = (u, v, d)
            else:
                closer = d < best[2]
                best = (
                    np.where(closer, u, best[0]),
                    np.where(closer, v, best[1]),
                    np.where(closer, d, best[2]),
                )
    assert best is not None
    return best[0], best[1]


def observe(
    av_x: np.ndarray,
    av_y: np.ndarray,
    av_cos: np.ndarray,
    av_sin: np.ndarray,
    av_length: np.ndarray,
    av_width: np.ndarray,
    hv_x: np.ndarray,
    hv_y: np.ndarray,
    hv_cos: np.ndarray,
    hv_sin: np.ndarray,
    cab: CabParams,
    vis: VisibilityParams,
    l_front: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Visibility of the AV to the truck driver: ``(F, theta_deg, in_blind_zone)``.

    Poses are front-bumper centres with unit heading vectors. F is 0 when the AV's
    reference point is in the blind zone (paper, Sec. 2.3). ``l_front``: the blind zone's
    front extent, broadcast against the poses (None: the cab's).
    """
    u, v = av_reference_point(
        av_x, av_y, av_cos, av_sin, av_length, av_width, hv_x, hv_y, hv_cos, hv_sin, cab
    )
    return observe_truck_frame(u, v, cab, vis, l_front)


def observe_truck_frame(
    u: np.ndarray,
    v: np.ndarray,
    cab: CabParams,
    vis: VisibilityParams,
    l_front: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`observe` for the AV's reference point given in the truck frame ``(u, v)``
    (``l_front``: the blind zone's front extent, broadcast against ``u``; None: the cab's)."""
    theta = bearing_deg(u, v, cab)
    hidden = in_blind_zone(u, v, cab, l_front)
    f = _probability(theta, vis)
    np.copyto(f, 0.0, where=hidden)  # F = 0 in the blind zone
    return f, theta, hidden


def on_paths(
    crossing: Crossing,
    av_s: np.ndarray,
    hv_s: np.ndarray,
    cab: CabParams,
    vis: VisibilityParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`observe` for AV/HV arc lengths (B,) or (B, T) on the paths of ``crossing``:
    ``(F, theta_deg, in_blind_zone)`` (on the paper's layout by :func:`observe_paper`),
    with the crossing's own blind zones (``Crossing.hv_l_front``) if it has them."""
    l_front = crossing.hv_l_front
    if l_front is not None and av_s.ndim == 2:
        l_front = l_front[:, None]
    fast = observe_paper(crossing, av_s, hv_s, cab, vis, l_front)
    if fast is not None:
        return fast
    ax, ay, ac, as_ = crossing.av_path.frame(av_s, broadcast=False)
    hx, hy, hc, hs = crossing.hv_path.frame(hv_s, broadcast=False)
    al = crossing.av_length if av_s.ndim == 1 else crossing.av_length[:, None]
    aw = crossing.av_width if av_s.ndim == 1 else crossing.av_width[:, None]
    return observe(ax, ay, ac, as_, al, aw, hx, hy, hc, hs, cab, vis, l_front)
