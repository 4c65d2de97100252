"""Figures shared by the report and the commands: one style, one palette per algorithm, and
the interaction figure (the paper's Fig. 11) that ``sim --plot``, ``whatif --plot`` and the
report draw alike."""
