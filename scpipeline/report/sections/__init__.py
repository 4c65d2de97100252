"""The sections of the study report, one module each, in the order the page shows them.

Each module has ``render(ctx)``: it reads the store's tables from the
:class:`~scpipeline.report.context.Context`, registers the tables and figures it shows and
returns its HTML (appending its lines of ``summary.md`` to ``ctx.md``). The numbers come from
:mod:`scpipeline.report.tables3` and :mod:`scpipeline.report.stats`, the drawings from
:mod:`scpipeline.report.figures` and :mod:`scpipeline.viz`: a section only composes them.

- :mod:`.data`: which tables were read, interactions per subject
- :mod:`.table3`: Table 3 (safety and efficiency) and its exact tests
- :mod:`.fig10`: Fig. 10, the lagging vehicle at the end
- :mod:`.case_study`: Fig. 11, one interaction per algorithm
- :mod:`.questionnaires`: Figs. 12-13, the mixed models of the ratings
- :mod:`.eeg`: Fig. 14, EEG band power and its agreement with the ratings
- :mod:`.counterfactuals`: replays of the logged interactions under each algorithm
- :mod:`.realdata`: replays of real recorded crossing pairs
- :mod:`.provenance`: manifest, parameters and quarantine
"""
