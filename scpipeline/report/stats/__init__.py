"""The statistics of the report, one module per subject; pure functions of pandas frames
(or counts) that return a frame or a small frozen dataclass, each docstring stating its
method so that the report can quote it.

- :mod:`.descriptive`: means with t intervals, the order of factor levels
- :mod:`.multiplicity`: Holm and Benjamini-Hochberg adjustments
- :mod:`.proportions`: Table 3 and the replication: Wilson, Clopper-Pearson and Poisson
  intervals, exact two-proportion tests
- :mod:`.clustered`: Table 3's subject-clustered comparisons (GEE) beside the exact tests
- :mod:`.ratings`: the ratings frames the questionnaire models read (wide or long), keying
- :mod:`.mixed`: Figs. 12-13, the linear mixed models of the ratings
- :mod:`.ranks`: the rank tests of the ratings (robustness)
- :mod:`.bandpower`: Fig. 14, EEG band power and its agreement with the ratings

The Table 3 counts themselves are :mod:`scpipeline.common.table3`'s.
"""
