"""Progress bars that read well everywhere: widgets in a live JupyterLab, plain text when headless.

``tqdm.auto`` draws an ipywidgets bar in any kernel, and a notebook executed
headless (``LAB_HEADLESS=1``: nbconvert, nbval, the committed copies) then stores
a widget view that shows up as a stub (``HBox(children=...)``) instead of a bar.
With ``LAB_HEADLESS`` set, the text bar is used instead.
"""

from __future__ import annotations

import os


HEADLESS_MININTERVAL_S = 10.0
"""Seconds between text updates when headless: a stored notebook keeps every update, so few of them."""


def headless() -> bool:
    return os.environ.get("LAB_HEADLESS", "") not in ("", "0")


def tqdm(*args, **kwargs):
    """``tqdm.auto.tqdm`` in a live notebook, the text ``tqdm`` when ``LAB_HEADLESS`` is set (read at each call)."""
    if headless():
        from tqdm.std import tqdm as text_tqdm

        kwargs.setdefault("mininterval", HEADLESS_MININTERVAL_S)
        return text_tqdm(*args, **kwargs)
    from tqdm.auto import tqdm as auto_tqdm

    return auto_tqdm(*args, **kwargs)
