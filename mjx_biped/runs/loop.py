"""One chunked run loop for every kind of run: offline training, online training, sweep groups.

A run advances a state from step ``start`` to ``total`` (epochs, control
cycles) in compiled chunks.  Between chunks, in this order, the loop hands the
chunk's outputs to a sink, applies an ``after_chunk`` hook (the replica-exchange
swap rounds), saves a checkpoint where the rule says so and updates the
progress bar.  Chunk boundaries come from a chunk rule (``aligned_chunks``:
multiples of the chunk length and of every round period), so a resumed run
cuts its chunks where an uninterrupted one does.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from typing import Any, Callable, Iterator, NamedTuple

State = Any
Outputs = Any


class Checkpointing(NamedTuple):
    """When and how a run saves: after the chunk that reaches each multiple of ``every``, after the
    last chunk (the step reaches the total) and after the chunk where the stop predicate turns true.

    Attributes:
      every: steps between checkpoints.
      save: ``save(step, state)``.
    """

    every: int
    save: Callable[[int, State], None]


class Watchdog(NamedTuple):
    """Ends a stalled run: if one chunk (its compile included) takes longer than ``seconds``, one line
    naming ``what`` and the step goes to stderr and the process exits with ``EXIT_CODE``; the last
    checkpoint stays intact (saves happen between chunks, never while one runs).

    Attributes:
      seconds: the longest a chunk may take.
      what: what is running, for the message (``anneal``, ``online``, ``sweep group 3``).
    """

    seconds: float
    what: str


EXIT_CODE = 3  # a stalled run (the watchdog), distinct from bad input (2)


def watchdog(minutes: float, what: str) -> Watchdog | None:
    """The watchdog of a config's ``watchdog_minutes`` (None for 0: wait forever)."""
    return Watchdog(seconds=60.0 * minutes, what=what) if minutes > 0 else None


@contextlib.contextmanager
def _watching(watchdog: Watchdog | None, step: int) -> Iterator[None]:
    """Arms the watchdog for one chunk from ``step``."""
    if watchdog is None:
        yield
        return

    def stall() -> None:
        print(f"{watchdog.what}: no progress for {watchdog.seconds:g} s in the chunk from step {step} "
              "(a hang?); stopped, the last checkpoint is intact", file=sys.stderr, flush=True)
        os._exit(EXIT_CODE)

    timer = threading.Timer(watchdog.seconds, stall)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


class Finished(NamedTuple):
    """Where a run loop stopped.

    Attributes:
      state: the state after the last chunk.
      step: its step.
      outputs: the last chunk's outputs (None if no chunk ran).
    """

    state: State
    step: int
    outputs: Outputs


def aligned_chunks(length: int, total: int, *periods: int) -> Callable[[int], int]:
    """The chunk rule that ends chunks at each multiple of ``length`` and of each period, and at ``total``."""
    def chunk(step: int) -> int:
        return min(total - step, *(p - step % p for p in (length, *periods)))
    return chunk


def crossed(step: int, n: int, every: int) -> bool:
    """Whether the chunk of ``n`` steps that ended at ``step`` reached a multiple of ``every``."""
    return step // every > (step - n) // every


def run(state: State, start: int, total: int, run_chunk: Callable[[State, int], tuple[State, Outputs]],
        chunk: Callable[[int], int], *, sink: Callable[[int, Outputs], None] | None = None,
        after_chunk: Callable[[State, int], State] | None = None, checkpoint: Checkpointing | None = None,
        stop: Callable[[State], bool] | None = None,
        progress: Callable[[int, State, Outputs], None] | None = None,
        watchdog: Watchdog | None = None) -> Finished:
    """Runs chunks from step ``start`` until ``total``, until ``stop(state)``, or until the chunk rule gives 0.

    Args:
      state: the state at ``start``.
      start: its step.
      total: the step to reach.
      run_chunk: ``run_chunk(state, n) -> (state, outputs)``: n steps, compiled.
      chunk: the chunk rule: ``chunk(step)`` steps to run from ``step`` (0: stop here).
      sink: ``sink(first_step, outputs)`` receives each chunk's outputs (metrics, records).
      after_chunk: ``after_chunk(state, step) -> state`` between chunks (the exchange rounds).
      checkpoint: the checkpoint rule (``Checkpointing``); None: no checkpoints.
      stop: a predicate on the state checked before each chunk (online: every robot has a verdict).
      progress: ``progress(n, state, outputs)`` after each chunk (``progress_bar``).
      watchdog: ends the process if one chunk stalls (``Watchdog``); None: wait forever.
    """
    stopped = (lambda s: False) if stop is None else stop
    outputs = None
    step = start
    while step < total and not stopped(state):
        n = chunk(step)
        if n == 0:
            break
        with _watching(watchdog, step):
            state, outputs = run_chunk(state, n)
        if sink is not None:
            sink(step, outputs)
        step += n
        if after_chunk is not None:
            state = after_chunk(state, step)
        if checkpoint is not None and (crossed(step, n, checkpoint.every) or step >= total or stopped(state)):
            checkpoint.save(step, state)
        if progress is not None:
            progress(n, state, outputs)
    return Finished(state=state, step=step, outputs=outputs)


@contextlib.contextmanager
def progress_bar(total: int, initial: int, desc: str, unit: str, postfix: Callable[[State, Outputs], dict],
                 enabled: bool = True) -> Iterator[Callable[[int, State, Outputs], None]]:
    """A tqdm bar over the steps as ``run``'s ``progress``, its postfix ``postfix(state, outputs)``."""
    from tqdm.auto import tqdm

    with tqdm(total=total, initial=initial, disable=not enabled, unit=unit, desc=desc, dynamic_ncols=True) as bar:
        def show(n: int, state: State, outputs: Outputs) -> None:
            bar.update(n)
            if enabled:
                bar.set_postfix(**postfix(state, outputs))
        yield show
