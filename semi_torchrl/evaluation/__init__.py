"""Closed-loop evaluation (paper §5.1): rollouts, metrics and statistics (paired bootstrap,
seed-level tests, the confusion recovery fraction), the Table 2 report, figures (Fig. 3,
Fig. 5) and GIFs."""
