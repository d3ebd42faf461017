"""Markdown helpers shared by every report section: table cells, tables, the bench's growth sentence."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd


def fmt(value: Any) -> str:
    """A table cell: ``yes``/``no`` for booleans, three significant digits for floats, ``–`` for NaN.
    A share below 1 never prints as ``1`` (a success rate of 0.9996 beside an error past its
    tolerance): it gets the digits that tell it from 1."""
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (float, np.floating)):
        if math.isnan(value):
            return "–"
        text = f"{value:.3g}"
        digits = 3
        while text == "1" and 0 < value < 1:  # (0.9996 -> "0.9996", never "1")
            digits += 1
            text = f"{value:.{digits}g}"
        return text
    return str(value)


def growth_sentence(fit_from: int, exponents: dict[str, float | None], what: str = "") -> str:
    """The bench's sentence under a scaling table: the per-step time's fitted growth exponents
    (``time ~ arms^p``) from ``fit_from`` arms up, one per contender (– where none was fitted)."""
    fitted = ", ".join((f"{k} " if k else "") + ("–" if v is None else f"{v:.2f}") for k, v in exponents.items())
    return f"Fitted growth exponent{'s' if len(exponents) > 1 else ''}{what} from {fit_from} arms up: {fitted}"


def markdown_table(frame: pd.DataFrame, columns: list[str]) -> str:
    """A GitHub-flavoured Markdown table of ``frame[columns]``."""
    columns = [c for c in columns if c in frame.columns]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for _, row in frame[columns].iterrows():
        lines.append("| " + " | ".join(fmt(row[c]).replace("|", "/") for c in columns) + " |")
    return "\n".join(lines)
