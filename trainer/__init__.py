"""FS6D-DPM trainer: ``python -m trainer fit|eval|predict`` on shards or BOP folders (torch)."""
