"""Orchestration: the dataset folder, one shard's render loop, claims and the watchdog, executors, deadlines."""
