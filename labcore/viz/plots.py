"""The lab's recurring pictures, drawn one way everywhere: method names and colours, success bars, online learning
curves, still frames.

Notebooks 03-06 all show success rates with Wilson intervals and rows of
still frames; the helpers live here so that a method has one name and one
colour across the whole lab. Matplotlib only; nothing here knows how a
policy was trained.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

METHOD_NAMES: dict[str, str] = {
    "bc": "BC", "dpo": "DPO", "dpop_outside": "DPOP, outside", "dpop_inside": "DPOP, inside",
    "rlhf_rwr": "RLHF + RWR", "rlhf_ppo": "RLHF + PPO",
    "cpl": "CPL", "cpl_bc": "CPL+BC", "ppl": "PPL", "ppl_bc": "PPL+BC", "ppl_deterministic": "PPL-det.", "piql": "P-IQL",
    "ppl_offset_only": "PPL offset-only", "ppl_one_sample": "PPL one-sample",
    "cpl_return": "CPL (return labels)", "ppl_return": "PPL (return labels)", "pebble": "PEBBLE",
}
"""Display name of every method key the lab uses."""

METHOD_COLOURS: dict[str, str] = {
    "bc": "#3d405b", "dpo": "#9c6644", "dpop_outside": "#81b29a", "dpop_inside": "#52796f",
    "rlhf_rwr": "#f2cc8f", "rlhf_ppo": "#f4a261",
    "cpl": "#e07a5f", "cpl_bc": "#f2cc8f", "ppl": "#81b29a", "ppl_bc": "#2a9d8f", "ppl_deterministic": "#a8dadc",
    "ppl_offset_only": "#588157", "ppl_one_sample": "#b5c99a",
    "piql": "#6d597a", "cpl_return": "#f4a9a0", "ppl_return": "#cfe8d5", "pebble": "#6c757d",
}
"""Colour of every method key (CPL's family warm, PPL's green, BC dark)."""


def method_name(key: str) -> str:
    """Display name of a method key (the key itself if the lab has none)."""
    return METHOD_NAMES.get(key, key)


def method_colour(key: str) -> str:
    return METHOD_COLOURS.get(key, "0.5")


def success_bars(ax, methods: Mapping[str, Mapping], title: str = "", order: Sequence[str] | None = None) -> None:
    """Bars of ``methods[key]["success_rate"]`` with their ``ci95`` as error bars, named and coloured by method."""
    names = list(order or methods)
    missing = [n for n in names if n not in methods]
    if missing:
        raise KeyError(f"no result for {missing}; have {sorted(methods)}")
    rates = np.array([methods[n]["success_rate"] for n in names], dtype=float)
    err = np.array([[r - methods[n]["ci95"][0], methods[n]["ci95"][1] - r] for n, r in zip(names, rates)]).T
    ax.bar(range(len(names)), rates, yerr=err, capsize=3, color=[method_colour(n) for n in names])
    ax.set_xticks(range(len(names)), [method_name(n) for n in names], rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success (Wilson 95%)")
    if title:
        ax.set_title(title, fontsize=10)


def seed_points(ax, methods: Mapping[str, Mapping], shown: Sequence[str], x: float = 0.0, width: float = 0.11) -> list[str]:
    """One study cell's methods at ``x``, side by side ``width`` apart: each training seed's success as a dot
    (``methods[key]["per_seed"][i]["success_rate"]``) and the mean over seeds with its t interval over seeds as a bar
    (``seed_mean``, ``seed_ci95``; a single seed has no interval). Methods of ``shown`` without an entry leave their
    place empty; the keys drawn are returned."""
    drawn = []
    for i, key in enumerate(shown):
        entry = methods.get(key)
        if entry is None:
            continue
        at = x + (i - (len(shown) - 1) / 2) * width
        rates = [r["success_rate"] for r in entry["per_seed"]]
        mean = entry["seed_mean"]
        lo, hi = entry["seed_ci95"] or (mean, mean)
        ax.plot(np.full(len(rates), at), rates, ".", color=method_colour(key), ms=4, alpha=0.6)
        ax.errorbar(at, mean, yerr=[[mean - lo], [hi - mean]], fmt="o", color=method_colour(key), ms=5, capsize=2)
        drawn.append(key)
    return drawn


def method_legend(ax, keys: Sequence[str], **kwargs) -> None:
    """A legend of method markers (name and colour of each key), for pictures drawn with :func:`seed_points`."""
    import matplotlib.pyplot as plt

    handles = [plt.Line2D([], [], marker="o", ls="", color=method_colour(k), label=method_name(k)) for k in keys]
    ax.legend(handles=handles, **kwargs)


def learning_curves(axes, methods: Mapping[str, Mapping], names: Mapping[str, str] | None = None,
                    colours: Mapping[str, str] | None = None) -> None:
    """Online learning curves on three axes: success against environment steps, success against teacher queries, true
    return against environment steps; for each method the mean over seeds with the range (min to max) shaded.

    ``methods[key]["curves"]``: one dict per seed with ``env_steps``, ``queries``, ``success``, ``mean_return`` (the
    study summaries of :func:`labcore.studies.equal_feedback.summarise`); the seeds of a method share their evaluation steps.
    """
    if len(axes) != 3:
        raise ValueError(f"learning_curves draws on 3 axes; got {len(axes)}.")
    for key, entry in methods.items():
        curves = entry["curves"]
        steps = np.array(curves[0]["env_steps"])
        if any(list(c["env_steps"]) != list(steps) for c in curves):
            raise ValueError(f"{key}: the seeds were evaluated at different steps; curves cannot be averaged.")
        queries = np.array(curves[0]["queries"])
        success = np.array([c["success"] for c in curves], dtype=float)
        returns = np.array([c["mean_return"] for c in curves], dtype=float)
        colour = (colours or {}).get(key, method_colour(key))
        label = (names or {}).get(key, method_name(key))
        for ax, x, y in ((axes[0], steps, success), (axes[1], queries, success), (axes[2], steps, returns)):
            ax.plot(x, y.mean(0), color=colour, label=label)
            ax.fill_between(x, y.min(0), y.max(0), color=colour, alpha=0.15)
    axes[0].set(xlabel="environment steps", ylabel="success (mean, range over seeds)", ylim=(-0.03, 1.03))
    axes[1].set(xlabel="teacher queries", ylim=(-0.03, 1.03))
    axes[2].set(xlabel="environment steps", ylabel="true return")
    axes[0].legend(fontsize=8)


def still_frame_grid(rows: Mapping[str, Sequence[np.ndarray]], steps: Sequence[int], title: str,
                     save_as: str | Path | None = None, display: bool = True) -> bytes:
    """Rows of still frames (``{row name: [image per step]}``) as one JPEG; shown inline, optionally saved.

    JPEG, because these are renders: about a fifth of a PNG's size, which keeps notebooks small.
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), len(steps), figsize=(2.6 * len(steps), 2.0 * len(rows)), squeeze=False)
    for r, (name, images) in enumerate(rows.items()):
        if len(images) != len(steps):
            raise ValueError(f"row {name!r} has {len(images)} frames for {len(steps)} steps")
        for c, (image, step) in enumerate(zip(images, steps)):
            ax = axes[r, c]
            ax.imshow(image)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"step {step}", fontsize=9)
            if c == 0:
                ax.set_ylabel(name, fontsize=9)
    fig.suptitle(title, y=1.0)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="jpeg", dpi=80, bbox_inches="tight", pil_kwargs={"quality": 80})
    plt.close(fig)
    data = buffer.getvalue()
    if save_as is not None:
        from labcore.core.atomic import atomic_path

        with atomic_path(save_as) as tmp:
            tmp.write_bytes(data)
    if display:
        from IPython.display import Image, display as show

        show(Image(data, format="jpeg"))
    return data


def show_still_frames(rows: Mapping[str, Sequence[np.ndarray]], steps: Sequence[int], title: str, figure_name: str | None = None) -> None:
    """:func:`still_frame_grid` shown inline, and saved as ``assets/figures/<figure_name>`` in the ``lab`` profile only.

    The stills committed under ``assets/figures/`` come from the lab run (the README shows them), so a smoke or
    paper run never overwrites them. Returns nothing, so that a cell ending in it shows the picture and no bytes.
    """
    from labcore.core.paths import ASSETS_DIR
    from labcore.core.profiles import current_profile

    save_as = ASSETS_DIR / "figures" / figure_name if figure_name is not None and current_profile() == "lab" else None
    still_frame_grid(rows, steps, title, save_as)
