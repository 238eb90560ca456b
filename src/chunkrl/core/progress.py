"""The progress bar every long job shows."""

from tqdm import tqdm


class ProgressBar(tqdm):
    """tqdm without its monitor thread (it only corrects the refresh rate of bars updated
    in bursts). A process that forks workers and passes the GIL is better off with no
    thread it does not need."""

    monitor_interval = 0
