"""The top layer: the `scpipe` command line, the demo, and the tasks the Airflow DAG calls."""
