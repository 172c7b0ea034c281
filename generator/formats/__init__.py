"""On-disk formats: the shard format (writer, reader, checks; ``docs/FORMAT.md``), BOP export, PLY, asset refs."""
