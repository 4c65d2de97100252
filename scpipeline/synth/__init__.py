"""Synthetic study (the demo data): subjects, protocol, ratings, EEG and log writers."""
