"""Ingest: readers for recorded logs (MCAP, ROS 1 bags, ROS 2 bags), topic mapping, validation.

See ``scpipeline.ingest.readers`` for the streaming log readers.
"""
