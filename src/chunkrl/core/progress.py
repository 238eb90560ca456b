"""The progress bar every long job shows."""

import logging

from tqdm import tqdm

log = logging.getLogger("chunkrl")


class ProgressBar(tqdm):
    """tqdm without its monitor thread (it only corrects the refresh rate of bars updated
    in bursts). A process that forks workers and passes the GIL is better off with no
    thread it does not need.

    `log_tenths`: when the bar is disabled (`--run.no-progress`, a job whose output goes to a
    file), log one line at each tenth of `total` instead, with the last `set_postfix` values,
    so a run on a cluster still says how far it is."""

    monitor_interval = 0

    def __init__(self, *args, log_tenths: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self._quiet = log_tenths and self.disable and bool(self.total)
        self._label = (kwargs.get("desc") or "", kwargs.get("unit") or "it")
        self._postfix: dict = {}
        self._next_tenth = int(10 * self.n / self.total) + 1 if self._quiet else 0

    def update(self, n=1):
        if self._quiet:
            self.n += n
            if self.n >= self._next_tenth * self.total / 10:
                self._next_tenth = int(10 * self.n / self.total) + 1
                desc, unit = self._label
                extra = "".join(f", {k}={v}" for k, v in self._postfix.items())
                log.info("%s: %d / %d %ss%s", desc, self.n, self.total, unit, extra)
        return super().update(n)

    def set_postfix(self, ordered_dict=None, refresh=True, **kwargs):
        if self._quiet:
            self._postfix = {**(ordered_dict or {}), **kwargs}
        return super().set_postfix(ordered_dict, refresh, **kwargs)
