"""TensorBoard event files of a training run, written beside its metrics.parquet (<run>/tensorboard/), so that a
long run can be watched while it trains (`make tensorboard` serves runs/). Every metric of each batch goes in
under its namespaced name (`episodes/return`, `predictor/loss`, ...) at the batch's training steps, the x axis
of the paper's figures; a method's per-environment values (ULEE's goal difficulty) as histograms.
metrics.parquet stays the record: results and figures read it, never these files; a
run killed between its checkpoint and its events misses that chunk's points here, not there."""

from __future__ import annotations

import numbers
from pathlib import Path

EVENTS_DIR = "tensorboard"
INDEX = ("batch", "train_steps", "env_steps")  # a row's position, not a metric
HISTOGRAM_BINS = 20  # difficulties live in [0, 1]: fixed edges, so that batches' histograms compare bin by bin
HISTOGRAM_EDGES = [i / HISTOGRAM_BINS for i in range(HISTOGRAM_BINS + 1)]


class EventLog:
    """One run's event writer (the primary process only)."""

    def __init__(self, run_dir):
        self.path = Path(run_dir) / EVENTS_DIR
        self._writer = None  # opened by the first rows: a finished or refused run leaves no empty file

    def add(self, rows: list[dict], distributions: list[dict] = ()) -> None:
        """Batches' metrics rows (driver._chunk_rows), each scalar at its row's train_steps, and their
        distributions ({"train_steps": s, name: values}: registry.Method.distributions, e.g. ULEE's goal
        difficulty) as histograms over [0, 1] in HISTOGRAM_BINS bins; flushed at once."""
        if self._writer is None and rows:
            import logging

            from tensorboardX import SummaryWriter  # imported here: runs without event files need no writer

            # a metric undefined for a batch is NaN in metrics.parquet and here; tensorboardX warns for each one
            logging.getLogger("tensorboardX.x2num").setLevel(logging.ERROR)

            # one file per session, named by its first batch: two sessions never share a name
            suffix = f".from-batch{int(rows[0]['batch'])}"
            self._writer = SummaryWriter(logdir=str(self.path), flush_secs=60, filename_suffix=suffix)
        for row in rows:
            step = int(row["train_steps"])
            for name, value in row.items():
                if name not in INDEX and isinstance(value, numbers.Real):
                    self._writer.add_scalar(name, float(value), global_step=step)
        for d in distributions:
            for name, values in d.items():
                if name != "train_steps":
                    self._writer.add_histogram(name, values, global_step=int(d["train_steps"]), bins=HISTOGRAM_EDGES)
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
