"""Execute a sweep: local worker processes (spawn) or a Dask cluster; write each trial at once.

Every (trial, controller) pair is one task. The parent draws the trials
(:func:`~geoservo.sweep.sampling.draw_trials`), sends the pairs not yet done, and writes
each finished row atomically to ``DIR/trials/NNNNN_controller.json`` the moment it
arrives, so a killed sweep loses only the trials in flight and ``resume`` skips the rest.
A worker keeps its simulators (and their EGL contexts) for the trials it runs.

Results do not depend on the number of workers or on the engine: each trial draws from
its own seeded generator and runs in a fresh pipeline on a reset simulator.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geoservo.files import atomic_write_text
from geoservo.sweep.config import SweepConfig, SweepError
from geoservo.sweep.sampling import Trial, draw_trials

log = logging.getLogger(__name__)

#: what a worker keeps between tasks (one per thread: a Dask worker may run several)
_LOCAL = threading.local()


def _task(config: SweepConfig, trial: Trial, controller: str) -> dict[str, Any]:
    """Run one pair in this worker, with this worker's simulators."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from geoservo.sweep.trial import WorldCache, run_trial

    cache = getattr(_LOCAL, "cache", None)
    if cache is None:
        cache = _LOCAL.cache = WorldCache()
    return run_trial(config, trial, controller, cache)


def _init_worker() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    logging.getLogger("geoservo").setLevel(logging.ERROR)


def row_path(out: Path, trial: int, controller: str) -> Path:
    return out / "trials" / f"{trial:05d}_{controller}.json"


def fingerprint(config: SweepConfig) -> str:
    """What makes two sweeps the same: their file's text, or the parsed config."""
    source = Path(config.source)
    text = source.read_text() if source.is_file() else repr(config)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class Progress:
    """Counts of finished pairs and successes (the progress bar's running success rate)."""

    done: int = 0
    succeeded: int = 0


def _check_out(config: SweepConfig, out: Path, resume: bool) -> None:
    stamp = out / "sweep.json"
    fp = fingerprint(config)
    if stamp.is_file():
        stored = json.loads(stamp.read_text())
        if not resume:
            raise SweepError(
                f"--out {out}: holds a sweep already; pass --resume to finish it, or another --out"
            )
        if stored.get("fingerprint") != fp:
            raise SweepError(
                f"--resume: {out} holds another sweep ({stored.get('name')!r}); use another --out"
            )
    elif resume and any((out / "trials").glob("*.json")):
        raise SweepError(f"--resume: {out} has trial files but no sweep.json; use another --out")
    atomic_write_text(
        stamp, json.dumps({"name": config.name, "fingerprint": fp, "source": config.source}) + "\n"
    )


def _pairs(config: SweepConfig, trials: list[Trial], out: Path) -> Iterator[tuple[Trial, str]]:
    for trial in trials:
        for controller in config.controllers:
            if not row_path(out, trial.index, controller).is_file():
                yield trial, controller


def run_sweep(
    config: SweepConfig,
    out: Path,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    resume: bool = False,
    on_row: Callable[[dict[str, Any], Progress, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every pair not yet in ``out``; returns all rows (finished before and now).

    Args:
        config: the sweep.
        out: the output folder.
        workers: local worker processes (ignored with ``scheduler``).
        scheduler: a Dask scheduler address (``tcp://host:port``), or a
            ``distributed.Client``-compatible object's address; ``None``: local processes.
        resume: finish a sweep begun in ``out`` (its finished pairs are skipped).
        on_row: called with each new row, the counts and the number of pairs to run.

    Raises:
        SweepError: ``out`` holds another sweep, or a finished one without ``resume``.
    """
    if workers < 1:
        raise SweepError(f"--workers: expected at least 1, got {workers}")
    out.mkdir(parents=True, exist_ok=True)
    _check_out(config, out, resume)
    trials = draw_trials(config)
    atomic_write_text(
        out / "draws.json", json.dumps([t.factors() | {"trial": t.index} for t in trials]) + "\n"
    )
    todo = list(_pairs(config, trials, out))
    progress = Progress()
    log.info(
        "sweep %s: %d pairs to run (%d done before)",
        config.name,
        len(todo),
        len(trials) * len(config.controllers) - len(todo),
    )

    def finished(row: dict[str, Any]) -> None:
        atomic_write_text(row_path(out, row["trial"], row["controller"]), json.dumps(row) + "\n")
        progress.done += 1
        progress.succeeded += int(bool(row["converged"]))
        if on_row is not None:
            on_row(row, progress, len(todo))

    if scheduler is not None:
        _run_dask(config, todo, scheduler, finished)
    elif workers == 1:
        for trial, controller in todo:
            finished(_task(config, trial, controller))
    else:
        _run_processes(config, todo, workers, finished)
    return load_rows(out)


def _run_processes(
    config: SweepConfig,
    todo: list[tuple[Trial, str]],
    workers: int,
    finished: Callable[[dict[str, Any]], None],
) -> None:
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker) as pool:
        pending: set[Future[dict[str, Any]]] = set()
        queue = iter(todo)
        try:
            for _ in range(2 * workers):  # keep every worker busy, no more in flight than that
                pair = next(queue, None)
                if pair is None:
                    break
                pending.add(pool.submit(_task, config, *pair))
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    finished(fut.result())
                    pair = next(queue, None)
                    if pair is not None:
                        pending.add(pool.submit(_task, config, *pair))
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise


def _run_dask(
    config: SweepConfig,
    todo: list[tuple[Trial, str]],
    scheduler: str,
    finished: Callable[[dict[str, Any]], None],
) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError as exc:  # the optional extra
        raise SweepError("--scheduler needs the 'cluster' extra: pip install 'geoservo[cluster]'") from exc
    with Client(scheduler) as client:
        futures = [client.submit(_task, config, t, c, pure=False) for t, c in todo]
        try:
            for fut in as_completed(futures):
                finished(fut.result())
        except BaseException:
            client.cancel(futures)
            raise


def load_rows(out: Path) -> list[dict[str, Any]]:
    """Every finished row in ``out``, ordered by trial and then controller name."""
    rows = [json.loads(p.read_text()) for p in sorted((out / "trials").glob("*.json"))]
    return sorted(rows, key=lambda r: (r["trial"], r["controller"]))


__all__ = ["Progress", "fingerprint", "load_rows", "row_path", "run_sweep"]
