"""The report's Claims section: markdown, HTML and ``claims.csv`` from
``tracking.inference.rows``, with the rule and its measured coverage."""

from __future__ import annotations

import csv
import html
import math
import re
from collections import Counter
from pathlib import Path

from tracking.inference.claims import Claim
from tracking.inference.rows import ClaimRow
from tracking.inference.verdicts import DECIDED, INCONCLUSIVE, NO_VERDICTS, RULE

__all__ = ["CLAIMS_NOTE", "CLAIMS_STYLE", "Coverage", "claims_html", "claims_markdown",
           "coverage_text", "verdict_text", "write_claims_csv"]

# row kind (task | aggregate) -> (coverage over the rows counted, the lowest pair's, rows)
Coverage = dict[str, tuple[float, float, int]]

CLAIMS_NOTE = (
    "Each claim the paper makes, the effect we measured and a verdict. The setting of every "
    "verdict is printed with it (suite, observation type, profile, seeds of A/B, evaluation "
    "episodes): a row not in the paper's setting says how it differs, and its verdict is about "
    "that setting, not the paper's. Runs are compared only within one setting (the same "
    "hyperparameters but the compared one); \"Paper\" is the paper's own A - B on that task, "
    "where its table has both numbers.")

HEADERS = ("Claim", "Where in the paper", "Comparison (effect: A - B)", "Scope", "Statistic",
           "Method", "Setting", "Claimed", "Effect [95% CI]", "Paper", "Holm", "Verdict")

CLAIMS_STYLE = """
td.verdict-reproduced { background: #e6f4e6; } td.verdict-not { background: #fbe3e3; }
td.verdict-inconclusive { background: #fdf5dc; } td.verdict-none { color: #888; }
td.verdict-blocked { color: #666; background: #eee; }
table.claims td, table.claims th { text-align: left; } table.claims td.effect { white-space: nowrap; }
"""


def _decimals(row: ClaimRow) -> int:
    return 2 if row.claim.suite == "maze2d" and row.unit == "" else 1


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
    parts = [row.setting, row.data] + ([f"0-100: {row.unit}"] if row.unit else [])
    if row.differs:
        parts.append(f"not the paper's setting: {'; '.join(row.differs)}")
    else:
        parts.append("the paper's setting")
    return "; ".join(p for p in parts if p)


def verdict_text(row: ClaimRow) -> str:
    if row.verdict is None:
        return "no runs"
    return row.verdict.outcome + (f": {row.verdict.why}" if row.verdict.why else "")


def cells(row: ClaimRow) -> list[str]:
    paper = "" if row.paper_effect is None else f"{row.paper_effect:.{_decimals(row)}f}"
    return [row.claim.id, row.claim.where, row.comparison, row.scope, row.statistic or "—",
            row.method or "—", setting_text(row), claimed_text(row), effect_text(row),
            paper or "—", row.holm or "—", verdict_text(row)]


TALLY = (*DECIDED, INCONCLUSIVE, "no verdict")


def _tally_key(outcome: str) -> str:
    return "no verdict" if outcome in NO_VERDICTS else outcome


def _claims(rows: list[ClaimRow]) -> list[tuple[Claim, Counter]]:
    tally: dict[str, tuple[Claim, Counter]] = {}
    for row in rows:
        tally.setdefault(row.claim.id, (row.claim, Counter()))[1][_tally_key(row.outcome)] += 1
    return list(tally.values())


def _tally_text(counts: Counter) -> str:
    known = [f"{counts[k]} {k}" for k in TALLY if counts[k]]
    return ", ".join(known + [f"{n} {k}" for k, n in sorted(counts.items()) if k not in TALLY])


def _claim_line(claim: Claim, counts: Counter) -> tuple[str, str, str]:
    """(id, the claim with where it is made and the paper's setting, the verdict tally)."""
    text = f"{claim.text} ({claim.where}; paper's setting: {claim.paper_setting})"
    return claim.id, text, _tally_text(counts)


def _overall(rows: list[ClaimRow]) -> str:
    """The tally of every row with runs: each row's own decision, and Holm's."""
    measured = [row for row in rows if row.verdict is not None]
    own = Counter(_tally_key(row.outcome) for row in measured)
    adjusted = Counter(row.holm for row in measured if row.holm)
    return (f"All {len(measured)} rows with runs: {_tally_text(own)}. Under Holm's adjustment "
            f"(family: these {sum(adjusted.values())} rows with a verdict): "
            f"{_tally_text(adjusted) or 'none'}.")


def coverage_text(found: Coverage) -> str:
    """The rule's coverage measured on the report's own runs (``calibration.rule_coverage``)."""
    if not found:
        return ""
    parts = [f"{'per-task' if kind == 'task' else 'over-task'} rows {total:.3f} (lowest pair "
             f"{lowest:.3f}; {rows} simulated rows)"
             for kind, (total, lowest, rows) in found.items()]
    return ("Measured coverage of these 95% intervals on this report's runs, by simulating "
            "1000 campaigns of each compared pair from a normal model fitted to its per-task "
            "means, SDs and paired correlation, at its own seeds (clipped to the score's bounds "
            "and rounded to its resolution; rows without a verdict left out; "
            "`python -m tracking.calibrate` for every method): " + "; ".join(parts) + ".")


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


def claims_markdown(rows: list[ClaimRow], found: Coverage) -> str:
    measured, claims, idle = _measured(rows)
    lines = [CLAIMS_NOTE, "", RULE, "", coverage_text(found), "", _overall(rows), ""]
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
    if not row.verdict.has_verdict:
        return "verdict-blocked"
    return {"reproduced": "verdict-reproduced", "not reproduced": "verdict-not"}.get(
        row.verdict.outcome, "verdict-inconclusive")


_EFFECT = ' class="effect"'


def claims_html(rows: list[ClaimRow], found: Coverage) -> str:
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
            f'<p class="legend">{rule}</p>'
            f'<p class="legend">{html.escape(coverage_text(found))}</p>'
            f"<p>{html.escape(_overall(rows))}</p><ul>{items}</ul>"
            + (f'<table class="claims"><thead><tr>{head}</tr></thead>'
               f"<tbody>{''.join(body)}</tbody></table>" if body else "")
            + (f"<p>{html.escape(idle)}</p>" if idle else ""))


def write_claims_csv(rows: list[ClaimRow], path: Path) -> Path:
    with path.open("w", newline="") as file:
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow(["claim", "where", "kind", "comparison", "scope", "statistic", "method",
                         "setting", "data", "unit", "not_paper_setting", "claimed", "effect",
                         "low", "high", "seeds", "paper_effect", "verdict", "p_value", "holm",
                         "seeds_needed", "more_seeds", "why"])
        for row in rows:
            e, v = row.effect, row.verdict
            writer.writerow([
                row.claim.id, row.claim.where, row.claim.kind, row.comparison, row.scope,
                row.statistic, row.method, row.setting, row.data, row.unit,
                "; ".join(row.differs), claimed_text(row),
                *(("", "", "", "") if e is None else (repr(e.point), repr(e.low), repr(e.high),
                                                      e.seeds)),
                "" if row.paper_effect is None else repr(row.paper_effect), row.outcome,
                "" if v is None or not v.has_verdict else repr(v.p_value), row.holm,
                "" if v is None or v.seeds_needed is None else v.seeds_needed,
                "" if v is None or v.more_seeds is None else v.more_seeds,
                "" if v is None else v.why])
    return path
