"""The report's Claims section: markdown, HTML and ``claims.csv`` from ``tracking.claims``."""

from __future__ import annotations

import csv
import html
import math
import re
from collections import Counter
from pathlib import Path

from tracking.claims import Claim, ClaimRow
from tracking.verdicts import RULE

__all__ = ["CLAIMS_NOTE", "CLAIMS_STYLE", "claims_html", "claims_markdown", "write_claims_csv"]

CLAIMS_NOTE = (
    "Each claim the paper makes, the effect we measured and a verdict. The setting of every "
    "verdict is printed with it (suite, observation type, profile, seeds of A/B, evaluation "
    "episodes): a row not in the paper's setting says how it differs, and its verdict is about "
    "that setting, not the paper's. Runs are compared only within one setting (the same "
    "hyperparameters but the compared one); \"Paper\" is the paper's own A - B on that task, "
    "where its table has both numbers.")

HEADERS = ("Claim", "Where in the paper", "Comparison (effect: A - B)", "Scope", "Statistic",
           "Setting", "Claimed", "Effect [95% CI]", "Paper", "Verdict")

CLAIMS_STYLE = """
td.verdict-reproduced { background: #e6f4e6; } td.verdict-not { background: #fbe3e3; }
td.verdict-inconclusive { background: #fdf5dc; } td.verdict-none { color: #888; }
table.claims td, table.claims th { text-align: left; } table.claims td.effect { white-space: nowrap; }
"""


def _decimals(row: ClaimRow) -> int:
    return 2 if row.statistic == "P(A > B)" or row.claim.suite == "maze2d" else 1


def _number(value: float, decimals: int) -> str:
    return ("∞" if value > 0 else "-∞") if math.isinf(value) else f"{value:.{decimals}f}"


def effect_text(row: ClaimRow) -> str:
    if row.effect is None:
        return "—"
    d = _decimals(row)
    e = row.effect
    return f"{_number(e.point, d)} [{_number(e.low, d)}, {_number(e.high, d)}]"


def claimed_text(row: ClaimRow) -> str:
    if row.claim.kind == "equivalence":
        return f"within ±{row.threshold:g}"
    return f"> {row.threshold:g}"


def setting_text(row: ClaimRow) -> str:
    if row.effect is None:
        return row.setting
    if row.differs:
        return f"{row.setting}; not the paper's setting: {'; '.join(row.differs)}"
    return f"{row.setting}; the paper's setting"


def verdict_text(row: ClaimRow) -> str:
    if row.verdict is None:
        return "no runs"
    text = row.verdict.outcome + (f": {row.verdict.why}" if row.verdict.why else "")
    return text + (f" ({row.vacuous})" if row.vacuous else "")


def cells(row: ClaimRow) -> list[str]:
    paper = "" if row.paper_effect is None else f"{row.paper_effect:.{_decimals(row)}f}"
    return [row.claim.id, row.claim.where, row.comparison, row.scope, row.statistic or "—",
            setting_text(row), claimed_text(row), effect_text(row), paper or "—",
            verdict_text(row)]


def _claims(rows: list[ClaimRow]) -> list[tuple[Claim, Counter]]:
    tally: dict[str, tuple[Claim, Counter]] = {}
    for row in rows:
        tally.setdefault(row.claim.id, (row.claim, Counter()))[1][row.outcome] += 1
    return list(tally.values())


def _claim_line(claim: Claim, counts: Counter) -> tuple[str, str, str]:
    """(id, the claim with where it is made and the paper's setting, the verdict tally)."""
    text = f"{claim.text} ({claim.where}; paper's setting: {claim.paper_setting})"
    return claim.id, text, ", ".join(f"{n} {outcome}" for outcome, n in sorted(counts.items()))


def _measured(rows: list[ClaimRow]) -> tuple[list[ClaimRow], list[tuple[Claim, Counter]], str]:
    """The rows with runs, their claims with tallies, and one line naming the claims that no
    run of these experiments bears on (their rows stay in claims.csv), or ""."""
    measured = [row for row in rows if row.verdict is not None]
    claims = _claims(rows)
    idle = [claim for claim, counts in claims if set(counts) == {"no runs"}]
    line = ("No run of these experiments bears on " + ", ".join(
        f"{claim.id} ({claim.where.split(';')[0]})" for claim in idle)
        + ": their rows (no runs) are in claims.csv.") if idle else ""
    return measured, [(c, n) for c, n in claims if c not in idle], line


def claims_markdown(rows: list[ClaimRow]) -> str:
    measured, claims, idle = _measured(rows)
    lines = [CLAIMS_NOTE, "", RULE, ""]
    lines += [f"- **{cid}**: {text}. Rows: {tally}." for cid, text, tally in
              (_claim_line(c, n) for c, n in claims)]
    if measured:
        lines += ["", "| " + " | ".join(HEADERS) + " |", "|---" * len(HEADERS) + "|"]
        lines += ["| " + " | ".join(c.replace("|", "\\|") for c in cells(row)) + " |"
                  for row in measured]
    if idle:
        lines += ["", idle]
    return "\n".join(lines)


def _verdict_class(row: ClaimRow) -> str:
    if row.verdict is None:
        return "verdict-none"
    return {"reproduced": "verdict-reproduced", "not reproduced": "verdict-not"}.get(
        row.verdict.outcome, "verdict-inconclusive")


_EFFECT = ' class="effect"'


def claims_html(rows: list[ClaimRow]) -> str:
    measured, claims, idle = _measured(rows)
    items = "".join(f"<li><b>{html.escape(cid)}</b>: {html.escape(text)}. Rows: "
                    f"{html.escape(tally)}.</li>"
                    for cid, text, tally in (_claim_line(c, n) for c, n in claims))
    head = "".join(f"<th>{html.escape(h)}</th>" for h in HEADERS)
    body = []
    for row in measured:
        values = cells(row)
        tds = [f"<td{_EFFECT if h.startswith('Effect') else ''}>{html.escape(v)}</td>"
               for h, v in zip(HEADERS, values[:-1], strict=False)]
        tds.append(f'<td class="{_verdict_class(row)}">{html.escape(values[-1])}</td>')
        body.append(f"<tr>{''.join(tds)}</tr>")
    rule = re.sub(r"\*([^*]+)\*", r"<em>\1</em>", html.escape(RULE))
    return (f'<p class="legend">{html.escape(CLAIMS_NOTE)}</p>'
            f'<p class="legend">{rule}</p><ul>{items}</ul>'
            + (f'<table class="claims"><thead><tr>{head}</tr></thead>'
               f"<tbody>{''.join(body)}</tbody></table>" if body else "")
            + (f"<p>{html.escape(idle)}</p>" if idle else ""))


def write_claims_csv(rows: list[ClaimRow], path: Path) -> Path:
    with path.open("w", newline="") as file:
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow(["claim", "where", "kind", "comparison", "scope", "statistic", "setting",
                         "not_paper_setting", "claimed", "effect", "low", "high", "seeds",
                         "paper_effect", "verdict", "seeds_needed", "more_seeds", "why",
                         "vacuous"])
        for row in rows:
            e, v = row.effect, row.verdict
            writer.writerow([
                row.claim.id, row.claim.where, row.claim.kind, row.comparison, row.scope,
                row.statistic, row.setting, "; ".join(row.differs), claimed_text(row),
                *(("", "", "", "") if e is None else (repr(e.point), repr(e.low), repr(e.high),
                                                      e.seeds)),
                "" if row.paper_effect is None else repr(row.paper_effect), row.outcome,
                "" if v is None or v.seeds_needed is None else v.seeds_needed,
                "" if v is None or v.more_seeds is None else v.more_seeds,
                "" if v is None else v.why, row.vacuous])
    return path
