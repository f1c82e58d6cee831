"""labcore.core.progress: a text bar when headless (stored notebooks stay readable), widgets otherwise."""

import tqdm.std

from labcore.core import progress


def test_headless_bars_are_text_with_few_updates(monkeypatch):
    monkeypatch.setenv("LAB_HEADLESS", "1")
    import io

    out = io.StringIO()
    bar = progress.tqdm(range(3), file=out)
    assert type(bar) is tqdm.std.tqdm and bar.mininterval == progress.HEADLESS_MININTERVAL_S
    list(bar)
    assert "3/3" in out.getvalue()


def test_live_bars_are_tqdm_auto(monkeypatch):
    import tqdm.auto

    monkeypatch.delenv("LAB_HEADLESS", raising=False)
    assert type(progress.tqdm(range(3), disable=True)) is tqdm.auto.tqdm
