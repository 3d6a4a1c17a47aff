"""A run's files: shard checkpoints and their fingerprint check (:mod:`.checkpoints`), the
run-folder manifest and lock (:mod:`.manifest`), provenance and ``config.toml``
(:mod:`.provenance`), and a run's metrics in memory and as ``metrics.parquet``
(:mod:`.metrics`)."""
