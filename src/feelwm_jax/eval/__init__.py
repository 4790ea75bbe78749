"""Closed-loop navigation: the Table 2 metrics and goal-advance rule (``metrics``), the compiled loop
(``closed_loop``), goal images from a reference traversal (``goals``), paired episodes on a route
(``episodes``), trained models with their encoder and stats (``models``), the experiment steps
(``pipeline``), the report (``report``), its benchmark (``bench``) and CLI (``cli``)."""


def say(msg: str) -> None:
    """Progress lines, flushed at once (they go to log files as often as to terminals)."""
    print(msg, flush=True)
