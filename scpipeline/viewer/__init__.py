"""Counterfactuals for Foxglove / Lichtblick: an episode's logged run and its replays as an
MCAP file of well-known schemas (``scpipe whatif --mcap``).

``runs`` gathers the runs of an episode on one time axis, ``scene`` turns their geometry
into Foxglove entities, ``mcapfile`` writes the file, ``layout`` builds the layout that
opens it (``data_schema/foxglove/whatif-layout.json``) and ``preview`` draws the same
scene with matplotlib.
"""

from __future__ import annotations

from scpipeline.viewer.mcapfile import mcap_name, write_episode_mcap, write_set_mcaps

__all__ = ["mcap_name", "write_episode_mcap", "write_set_mcaps"]
