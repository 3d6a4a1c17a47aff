"""Where shards run: the job types shared by engines and workers (:mod:`.jobs`), the local
process pool (:mod:`.engines`) and Ray (:mod:`.ray_engine`), the shard worker (:mod:`.worker`),
the CA- shard's fork of its base (:mod:`.prefix`), the compile cache (:mod:`.jax_cache`), the
workers' events (:mod:`.worker_events`) and the progress display (:mod:`.progress`).

Importing this package, :mod:`.jobs`, :mod:`.engines` or :mod:`.jax_cache` imports no JAX: a
worker sets its XLA flags first."""
