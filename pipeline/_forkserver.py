"""Imported only by the DataLoader's fork server, as its first preload (pipeline/loader.py worker_context):
the fork server dies with the process that started it (pipeline/processes.py). Never import it elsewhere."""

from pipeline.processes import die_with_parent

die_with_parent()
