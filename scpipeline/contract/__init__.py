"""The contract: the vocabulary every layer shares, defined once.

- :mod:`~scpipeline.contract.vocabulary`: algorithms, truck-driver modes, decision codes,
  speed bins, outcome classes, the "stopped" threshold, EEG bands and channels;
- :mod:`~scpipeline.contract.questionnaire`: the questionnaire items and their keying, the
  CSV columns, the Group A/B rule;
- :mod:`~scpipeline.contract.outcomes`: the outcome metrics every episode and replay carries;
- :mod:`~scpipeline.contract.tables`: the registry of store tables (columns, dtypes,
  partitioning);
- :mod:`~scpipeline.contract.logschema`: the log schema (topics, message types, fields), with
  :mod:`~scpipeline.contract.export` writing it to ``data_schema/``.

Every other package imports these names; none defines its own (docs/architecture.md).
"""
