"""Experiment configs: the pydantic model and its checks (:mod:`.model`), presets, files and
``--set`` overrides (:mod:`.load`), what the paper states and leaves open (:mod:`.paper`), and
the one bridge from a config to the trainer (:mod:`.bridge`)."""
