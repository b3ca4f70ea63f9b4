"""The report's first screen: the verdict counts, every claim row's effect and 95% interval in
one forest plot marked by verdict, and the setting the runs were made in.

Effects are drawn on the 0-100 scale a row's aggregate pools on (``tracking.inference.scales``:
a Maze2D task's goals as % of the paper's PREFORL on that maze), so that rows of different
suites share one axis; an interval reaching past the axis ends in an arrow, and a row without a
finite interval (too few seeds or tasks) is drawn as its point alone.
"""

from __future__ import annotations

import html
import math
from collections import Counter
from pathlib import Path

from matplotlib.figure import Figure

from tracking.inference.rows import ClaimRow
from tracking.inference.scales import scale_of
from tracking.inference.verdicts import NO_VERDICTS

__all__ = ["FOREST", "dashboard_html", "dashboard_markdown", "forest_plot", "row_labels",
           "verdict_counts"]

FOREST = "claims_forest.png"
COLOURS = {"reproduced": "#2e7d32", "not reproduced": "#c62828", "inconclusive": "#b8860b",
           "no verdict": "#9e9e9e"}
_LIMIT = 110.0  # the axis ends at ±_LIMIT points


def _kind(row: ClaimRow) -> str:
    return "no verdict" if row.outcome in NO_VERDICTS else row.outcome


def verdict_counts(rows: list[ClaimRow]) -> Counter:
    """Rows with runs by verdict (the no-verdict kinds together)."""
    return Counter(_kind(row) for row in rows if row.verdict is not None)


def _scaled(row: ClaimRow) -> tuple[float, float, float]:
    assert row.effect is not None
    factor = 1.0 if row.unit else scale_of(row.suite).factors.get(row.scope, 1.0)
    e = row.effect
    return factor * e.point, factor * e.low, factor * e.high


def _setting_parts(setting: str) -> dict[str, str]:
    """A setting's parts by what they set: ``suite`` for its first, the name of a
    ``name=value``, else the part's last word (``50 episodes``: ``episodes``)."""
    parts = setting.split(", ")
    named = {"suite": parts[0]}
    for part in parts[1:]:
        named[part.partition("=")[0] if "=" in part else part.rsplit(" ", 1)[-1]] = part
    return named


def row_labels(rows: list[ClaimRow]) -> tuple[list[str], str]:
    """Each row's label, and the setting's parts every row shares (the plot's title names them
    once). A label is the row's claim, comparison and scope; where rows of one claim,
    comparison and scope come from different settings, each also names the parts of its
    setting whose values differ among them (``[metaworld, steps=15000]``)."""
    parts = [_setting_parts(row.setting_without_seeds) for row in rows]
    groups: dict[tuple[str, str, str], list[int]] = {}
    for i, row in enumerate(rows):
        groups.setdefault((row.claim.id, row.comparison, row.scope), []).append(i)
    suffixes = [""] * len(rows)
    for members in groups.values():
        if len(members) < 2:
            continue
        values: dict[str, set[str]] = {}
        for i in members:
            for name, part in parts[i].items():
                values.setdefault(name, set()).add(part)
        # the parts whose values differ; if that leaves two labels alike, also those that
        # some of the settings have and others not (policy=gaussian against the default)
        differing = {name for name, seen in values.items() if len(seen) > 1}
        for extra in (set(), {name for name in values if any(name not in parts[i]
                                                              for i in members)}):
            shown = differing | extra
            for i in members:
                suffixes[i] = ", ".join(p for name, p in parts[i].items() if name in shown)
            if len({suffixes[i] for i in members}) == len(members):
                break
    labels = [f"{row.claim.id}: {row.comparison}, {row.scope}" + (f" [{suffix}]" if suffix else "")
              for row, suffix in zip(rows, suffixes, strict=True)]
    shared = [p for name, p in parts[0].items() if all(other.get(name) == p for other in parts)] \
        if parts else []
    return labels, ", ".join(shared)


def forest_plot(rows: list[ClaimRow], path: Path) -> Path | None:
    """One line per row with runs: its effect and interval, coloured by verdict."""
    shown = [row for row in rows if row.effect is not None and row.verdict is not None]
    if not shown:
        return None
    height = 1.0 + 0.19 * len(shown)
    fig = Figure(figsize=(9.5, height), layout="constrained")
    ax = fig.subplots()
    for y, row in enumerate(reversed(shown)):
        point, low, high = _scaled(row)
        colour = COLOURS[_kind(row)]
        if math.isfinite(low) and math.isfinite(high):
            left, right = max(low, -_LIMIT), min(high, _LIMIT)
            ax.plot([left, right], [y, y], color=colour, linewidth=1.6)
            for end, edge, sign in ((low, left, -1), (high, right, 1)):
                if end != edge:  # past the axis: an arrow
                    ax.annotate("", xy=(edge, y), xytext=(edge - sign * 4, y),
                                arrowprops={"arrowstyle": "->", "color": colour})
        ax.plot([max(min(point, _LIMIT), -_LIMIT)], [y], "o", color=colour, markersize=3.5)
    labels, shared = row_labels(shown)
    ax.set_yticks(range(len(shown)), labels[::-1], fontsize=6)
    ax.axvline(0.0, color="black", linewidth=0.7)
    ax.set_xlim(-_LIMIT, _LIMIT)
    ax.set_ylim(-0.7, len(shown) - 0.3)
    ax.set_xlabel("effect A - B, points on the row's 0-100 scale (95% interval)", fontsize=8)
    ax.tick_params(axis="x", labelsize=7)
    for kind, colour in COLOURS.items():
        ax.plot([], [], color=colour, linewidth=2, label=kind)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("Every claim row: effect and 95% interval, by verdict"
                 + (f"\n{shared}" if shared else ""), fontsize=9)
    fig.savefig(path, dpi=110)
    return path


def _counts_text(rows: list[ClaimRow]) -> str:
    counts = verdict_counts(rows)
    return ", ".join(f"{counts[k]} {k}" for k in COLOURS if counts[k]) or "no rows with runs"


def _settings(rows: list[ClaimRow]) -> list[str]:
    """The distinct heads of the rows' settings (suite, observations, profile: what comes
    before their seeds); the forest plot's labels name the rest where it tells rows apart."""
    seen = dict.fromkeys(row.setting.split(", seeds")[0] for row in rows if row.effect is not None)
    return list(seen)


def dashboard_markdown(rows: list[ClaimRow], forest: Path | None) -> str:
    lines = [f"**Verdicts** ({sum(verdict_counts(rows).values())} rows with runs): "
             f"{_counts_text(rows)}.", ""]
    if forest is not None:
        lines += [f"![Every claim row's effect and 95% interval]({forest.name})", ""]
    lines += ["Settings (suite, observations, profile): "
              + "; ".join(f"`{s}`" for s in _settings(rows)) + "."]
    return "\n".join(lines)


def dashboard_html(rows: list[ClaimRow], forest_img: str) -> str:
    counts = verdict_counts(rows)
    badges = "".join(
        f'<span class="badge" style="background:{colour}">{counts[kind]} {html.escape(kind)}'
        f"</span>" for kind, colour in COLOURS.items() if counts[kind])
    settings = "".join(f"<li><code>{html.escape(s)}</code></li>" for s in _settings(rows))
    return (f'<section id="dashboard"><h2>Verdicts</h2><p class="counts">{badges}</p>'
            f"{forest_img}<p>Settings of these runs:</p><ul>{settings}</ul></section>")
