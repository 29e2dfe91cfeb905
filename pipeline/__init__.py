"""cellscan pipeline: DAG, artefact store, configuration and the CLI."""
