"""Sweeps beyond the paper: a TOML grid expanded into cells and shards, an index, resume.

The paper runs one scenario (the green agent immobile from episode 5,000, VDN vs CA-VDN) and
names its follow-up in "Conclusion and Future Work": more complex environments, several agents
with different malfunctions, other algorithms. A sweep file describes such a study:

* ``[sweep]``: ``name``, ``description``, ``seeds_per_shard``;
* ``[base]``: a partial :class:`~coadapt.config.model.ExperimentConfig`, optionally on top
  of a shipped preset (``preset = "paper"``) or a config file (``file = "my.toml"``);
* ``[grid]``: dotted config keys mapped to lists of values (their cartesian product);
  ``algorithms`` lists the algorithms run in every cell;
* ``[[scenarios]]``: named bundles of overrides, each combined with every grid point.

``malfunction.agent``, ``.type``, ``.episode``, ``.count`` and ``.stagger`` are shorthands
that build the ``malfunctions`` list (``count`` consecutive agents from ``agent``, the i-th
failing at ``episode + i * stagger``).

A *cell* is one scenario-and-grid point: one output folder in the format of ``coadapt
reproduce``, holding all its algorithms. A *shard* is one algorithm of one cell with a batch of
seeds, trained by the vmapped :func:`~coadapt.runtime.worker.run_shard`. Each landed shard
is stored atomically (:mod:`.store`) as ``DIR/<cell>/shards/<algorithm>-seeds-<a>-<b>.npz``; the index
(``index.json``, ``index.csv``) is rewritten after every landing, and a cell's outputs are
written once all of its shards have landed. The shard files are the source of truth on
``--resume``: a shard whose file exists (and matches) is never rerun, every other one is.

Modules: :mod:`.spec` (the file, its cells and shards), :mod:`.keys` (dotted keys and the
``malfunction.*`` shorthands), :mod:`.store` (shard results and the index), :mod:`.runner`
(running it on an engine); its report is :mod:`coadapt.pages.sweep_report`.
"""

from coadapt.experiment.sweep.runner import (
    SweepSummary,
    check_keep_checkpoints,
    check_out,
    default_out,
    run_sweep,
    sweep_report,
)
from coadapt.experiment.sweep.spec import Cell, Shard, Sweep, load_sweep, parse_sweep
from coadapt.experiment.sweep.store import read_index

__all__ = [
    "Cell",
    "Shard",
    "Sweep",
    "SweepSummary",
    "check_keep_checkpoints",
    "check_out",
    "default_out",
    "load_sweep",
    "parse_sweep",
    "read_index",
    "run_sweep",
    "sweep_report",
]
