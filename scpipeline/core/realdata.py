"""Model settings for real recorded traffic (CommonRoad, INTERACTION-style tracks).

A real crossing pair is replayed with the recorded vehicles' own paths and dimensions, the
HV's cab chosen by its vehicle type (a passenger car has a car's blind zones, not a
truck's), and a longer post-end time than the study's protocol. Ingest derives the stored
episode with these settings and replay rebuilds the crossing from the stored rows with them,
so both read them here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, Final

import numpy as np

from scpipeline.core.geometry import Crossing, Paths
from scpipeline.core.params import CabParams, Params

__all__ = [
    "CAR_CAB",
    "EXTEND_S",
    "REAL_POST_END_S",
    "cab_for",
    "cab_preset_name",
    "crossing_of",
    "real_params",
    "swap_roles",
]

#: Time simulated after the interaction ends, for real data (replaces the protocol's 6 s).
REAL_POST_END_S: Final = 16.0
#: A recorded vehicle continues at its last speed this long beyond its last sample, s.
EXTEND_S: Final = 2 * REAL_POST_END_S

#: A passenger car's "cab" for the blind-zone model (Eq. 1). Eye 1.2 m above the ground,
#: 0.5 m from the left side of a 1.8 m wide car, 2.1 m behind the front bumper; side-window
#: sill 0.9 m; the forward occluder that the model places at the vehicle front (``l_e``
#: ahead of the eye) is the bonnet's front edge, 0.85 m high (the windshield's lower edge,
#: ~1.0 m, sits only ~1 m ahead of the eye and hides about the same ground). Blind-zone
#: extents: 1.5 m left, 3.9 m right, 5.1 m ahead of the bumper; side bands over 2.5 m.
CAR_CAB: Final = CabParams(w=1.8, w_e=0.5, l_e=2.1, h_e=1.2, h_sm=0.9, h_fm=0.85, cab_length=2.5)


def cab_preset_name(vehicle_type: str) -> str:
    """The cab preset of a recorded vehicle type: ``car`` or ``truck``."""
    return "car" if vehicle_type in ("car", "priorityVehicle") else "truck"


def cab_for(preset: str) -> CabParams:
    """The cab of a preset name (``car``: :data:`CAR_CAB`; ``truck``: the defaults)."""
    return CAR_CAB if preset == "car" else CabParams()


def real_params(params: Params, cab_preset: str) -> Params:
    """``params`` for a real-data rollout: the HV's cab and :data:`REAL_POST_END_S`."""
    scen = dataclasses.replace(params.scenario, post_end_s=REAL_POST_END_S)
    return dataclasses.replace(params, scenario=scen, cab=cab_for(cab_preset))


def swap_roles(c: Crossing) -> Crossing:
    """The same crossing with the AV and HV exchanged."""
    return Crossing(
        av_path=c.hv_path,
        hv_path=c.av_path,
        av_entry_s=c.hv_entry_s,
        av_exit_s=c.hv_exit_s,
        hv_entry_s=c.av_entry_s,
        hv_exit_s=c.av_exit_s,
        av_length=c.hv_length,
        av_width=c.hv_width,
        hv_length=c.av_length,
        hv_width=c.av_width,
    )


def crossing_of(
    paths_av: np.ndarray, paths_hv: np.ndarray, row: Mapping[str, Any], swap: bool = False
) -> Crossing:
    """Rebuild the stored Crossing of an episode from its ``paths`` and ``crossings`` rows
    (``swap``: the AV takes the leader's place)."""
    one = np.ones(1)
    c = Crossing(
        av_path=Paths.from_points(paths_av),
        hv_path=Paths.from_points(paths_hv),
        av_entry_s=one * row["av_entry_s"],
        av_exit_s=one * row["av_exit_s"],
        hv_entry_s=one * row["hv_entry_s"],
        hv_exit_s=one * row["hv_exit_s"],
        av_length=one * row["av_length"],
        av_width=one * row["av_width"],
        hv_length=one * row["hv_length"],
        hv_width=one * row["hv_width"],
    )
    return swap_roles(c) if swap else c
