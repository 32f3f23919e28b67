"""The paper's Table 2 (§5.1), as printed: the numbers our report prints beside its own.

Kept apart from :mod:`semi_torchrl.evaluation.report` because it is data, not report logic;
``report`` re-exports every name, so imports from there keep working.
"""

from __future__ import annotations

# Paper Table 2, copied verbatim from the text (as printed, so "0.60" and "14" keep their
# form); columns PAPER_TABLE2_COLUMNS, methods keyed by short name (PAPER_METHOD_LABELS
# holds the paper's row labels).  PAPER_TABLE2 holds the same numbers as floats.
PAPER_TABLE2_COLUMNS = ("Town1", "Town2", "Town3", "Town4", "Town5", "Total")
PAPER_METHOD_LABELS = {"OREO": "OREO [5]", "CNN": "CNN [18]", "SW": "SW", "SEMI": "SEMI(Ours)"}
PAPER_TABLE2_TEXT: dict[str, dict[str, tuple[str, ...]]] = {
    "collision_rate": {
        "OREO": ("0.32", "0.74", "1.19", "0.60", "0.59", "0.64"),
        "CNN": ("1.28", "8.47", "1.21", "0.86", "3.14", "1.68"),
        "SW": ("0.92", "0.77", "0.54", "0.23", "0.87", "0.59"),
        "SEMI": ("0.19", "0.52", "0.46", "0.19", "0.44", "0.33"),
    },
    "similarity": {
        "OREO": ("92.3", "84.6", "91.0", "94.2", "74.4", "88.07"),
        "CNN": ("92.3", "61.1", "91.1", "83.1", "63.3", "83.33"),
        "SW": ("91.6", "88.7", "89.9", "95.8", "75.6", "89.21"),
        "SEMI": ("84.8", "87.6", "94.5", "93.3", "81.4", "88.41"),
    },
    "avg_speed_kmh": {
        "OREO": ("15.5", "15.2", "42.9", "22.5", "21.9", "23.34"),
        "CNN": ("15.5", "7.68", "26.7", "26.2", "21.7", "23.58"),
        "SW": ("18.0", "13.4", "18.8", "16.4", "15.5", "16.12"),
        "SEMI": ("16.5", "14.6", "19.2", "19.9", "14", "17.11"),
    },
    "timesteps": {
        "OREO": ("1216", "534", "840", "1318", "1010", "984"),
        "CNN": ("312", "118", "825", "928", "318", "500"),
        "SW": ("431", "1036", "1324", "1681", "918", "1078"),
        "SEMI": ("2047", "1148", "1303", "2009", "1352", "1572"),
    },
}
PAPER_TABLE2: dict[str, dict[str, tuple[float, ...]]] = {
    metric: {meth: tuple(float(v) for v in vals) for meth, vals in rows.items()}
    for metric, rows in PAPER_TABLE2_TEXT.items()
}
