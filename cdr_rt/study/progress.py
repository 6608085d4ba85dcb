"""Progress bars for the commands that run longer than a few seconds.

One helper, so every command's bar looks and behaves the same: tqdm on stderr when stderr is
a terminal, a widget in Jupyter (tqdm.auto), nothing in a pipe, a log file or CI. tqdm's own
environment settings apply (TQDM_DISABLE=1 turns every bar off, TQDM_MININTERVAL=5 for a slow
terminal). Text printed while a bar is shown goes through `write`, so it does not tear the bar.

    for case in progress(cases, desc="compare"):
        ...
    with progress(total=len(trials), desc="sweep", unit="trial") as bar:
        for fut in as_completed(futs):
            bar.update(len(chunks[futs[fut]]))
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import Any

from tqdm.auto import tqdm


def progress(iterable: Iterable | None = None, total: float | None = None, desc: str | None = None,
             unit: str = "it", quiet: bool = False, **kwargs: Any) -> tqdm:
    """A tqdm bar (iterate over it, or call .update(n) and use it as a context manager).

    `quiet=True` turns it off whatever the terminal (library calls that must not print).
    """
    if quiet:
        kwargs["disable"] = True
    elif "disable" not in kwargs and "TQDM_DISABLE" not in os.environ:
        kwargs["disable"] = None            # tqdm: off when the stream is not a terminal
    kwargs.setdefault("dynamic_ncols", True)
    return tqdm(iterable, total=total, desc=desc, unit=unit, **kwargs)


def write(text: str = "") -> None:
    """print() that keeps an open bar intact (stdout)."""
    tqdm.write(text)
