"""The one progress display of `cmarl run` and `cmarl sweep`: a tqdm bar of rounds on stderr
(redrawn at most ten times a second on a terminal, every 5 s into a log)."""

from __future__ import annotations

import sys

from tqdm import tqdm


class Progress:
    """Call it with the rounds done so far (a total that only grows); ``note`` adds a word at
    the bar's end (a sweep's runs done)."""

    def __init__(self, total: int, what: str = "rounds", quiet: bool = False, stream=sys.stderr,
                 initial: int = 0):
        tty = stream.isatty()
        self.done = initial  # a resumed run's bar starts where it stands
        self.bar = tqdm(total=total, initial=initial, unit=" " + what, unit_scale=True, file=stream,
                        disable=quiet, mininterval=0.1 if tty else 5.0, dynamic_ncols=tty,
                        ascii=not tty, smoothing=0.0)

    def __call__(self, done: int) -> None:
        if done > self.done:
            self.bar.update(done - self.done)
            self.done = done

    def note(self, text: str) -> None:
        self.bar.set_postfix_str(text, refresh=False)

    def close(self) -> None:
        self.bar.close()
