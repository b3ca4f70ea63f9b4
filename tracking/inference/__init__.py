"""Statistics and the paper's claims: what the runs say, and how sure that is.

Descriptive (the report's tables, comparisons and figures, by the practice of Agarwal et al.
2021): ``aggregates`` (IQM, stratified bootstrap, probability of improvement), ``profiles``
(performance profiles, IQM over training), ``comparisons`` (PREFORL against each baseline of
a main table).

Verdicts (the report's Claims): ``claims`` (the paper's claims, as data), ``contrasts`` (the
runs a claim compares, and whether they are paired by seed), ``scales`` (one 0-100 scale to
pool tasks on, and the score's bounds), ``effects`` (paired t, Welch t, t over tasks),
``power`` (seeds for 80% power), ``verdicts`` (the rule), ``multiplicity`` (Holm), ``rows``
(a claim's rows), ``render`` (markdown, HTML, CSV), ``figures`` (a claim's profiles and
curves), and ``calibration`` (each interval method's coverage on simulated campaigns:
``python -m tracking.calibrate``).
"""
