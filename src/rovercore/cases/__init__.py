"""Case studies: each a package with a typed config (the paper's values as defaults), a
``quick`` variant, and a ``run(config, out=None)`` returning a frozen result whose
``to_json()`` is the run's summary and ``report_lines()`` its text report.

- ``taxinet``: aircraft taxiing with TaxiNet perception (paper section 6.1).
- ``rover``: a Dubins rover in the dark with an MPC expert and its NN imitation (section 6.2).
- ``set_comparison``: HJ verification against set-based verification (Appendix A).
- ``cache``: content-keyed caches of the cases' expensive artefacts.
"""
