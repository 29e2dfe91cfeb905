"""cellscan stages: one subpackage per stage of the DAG."""
