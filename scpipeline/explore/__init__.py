"""Experiments on the model itself: one interaction (``scpipe sim``), the SC weights'
calibration and the one-at-a-time sensitivity (``scpipe calibrate``, ``scpipe sensitivity``)."""
