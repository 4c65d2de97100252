"""The top layer: the `scpipe` command line, the demo, and the tasks the Airflow DAG calls."""

from scpipeline.app import allocators

# Before anything below imports polars or deltalake: their allocators read this at load.
allocators.configure()
