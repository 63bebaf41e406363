"""The ReAPER paper's reported numbers (its Tables 1 and 2), for context beside ours.

Table 1 is on PartNet-Mobility, Table 2 on ArtImage (rotation and translation only); both on real
dataset objects with the authors' own protocol, so they are not comparable one-to-one with the
procedural benchmark here. Per-part lists are root first, as in the paper; translation errors are
as printed there; joint errors degrees (revolute) or metres (drawer, prismatic).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["PAPER_TABLE1", "PAPER_TABLE2", "paper_row", "format_comparison"]

PAPER_TABLE1: dict[str, dict[str, dict[str, Any]]] = {
    "eyeglasses": {
        "ReAPER": {"rot": "3.3°, 4.6°, 4.8°", "trans": "0.028, 0.031, 0.033", "joint": "3.6°, 4.2°", "time": "1.5s"},
        "OMAD": {"rot": "5.5°, 4.5°, 4.5°", "trans": "0.062, 0.033, 0.034", "joint": "3.9°, 4.2°", "time": "2.5s"},
    },
    "oven": {
        "ReAPER": {"rot": "1.6°, 2.2°", "trans": "0.046, 0.041", "joint": "2.1°", "time": "0.9s"},
        "OMAD": {"rot": "3.6°, 3.9°", "trans": "0.056, 0.055", "joint": "3.1°", "time": "1.6s"},
    },
    "washing_machine": {
        "ReAPER": {"rot": "0.9°, 1.1°", "trans": "0.032, 0.034", "joint": "1.4°", "time": "0.9s"},
        "OMAD": {"rot": "2.8°, 3.6°", "trans": "0.068, 0.064", "joint": "3.2°", "time": "1.8s"},
    },
    "laptop": {
        "ReAPER": {"rot": "4.5°, 6.0°", "trans": "0.031, 0.042", "joint": "9.9°", "time": "0.8s"},
        "OMAD": {"rot": "9.6°, 9.8°", "trans": "0.061, 0.064", "joint": "11.2°", "time": "1.6s"},
    },
    "drawer": {
        "ReAPER": {"rot": "1.1°, 1.5°, 1.4°, 1.3°", "trans": "0.016, 0.023, 0.023, 0.025",
                   "joint": "0.010, 0.011, 0.015", "time": "2.2s"},
        "OMAD": {"rot": "4.0°, 4.0°, 4.0°, 4.0°", "trans": "0.020, 0.027, 0.029, 0.026",
                 "joint": "0.009, 0.015, 0.016", "time": "1.9s"},
    },
}

PAPER_TABLE2: dict[str, dict[str, dict[str, Any]]] = {
    "dishwasher": {"ReAPER": {"rot": "2.8°, 2.9°", "trans": "0.054, 0.067"}},
    "scissors": {"ReAPER": {"rot": "2.5°, 3.1°", "trans": "0.034, 0.036"}},
}


def paper_row(category: str, method: str = "ReAPER") -> tuple[dict[str, Any] | None, str]:
    """The paper's row for a category and which table it comes from ('' when none)."""
    if method in PAPER_TABLE1.get(category, {}):
        return PAPER_TABLE1[category][method], "Table 1"
    if method in PAPER_TABLE2.get(category, {}):
        return PAPER_TABLE2[category][method], "Table 2 (ArtImage)"
    return None, ""


def format_comparison(summary: Mapping[str, Any], protocol: str, methods: Sequence[str]) -> str:
    """Markdown: per category our rows for ``methods`` and the paper's ReAPER row beside them."""
    from evaluation.report import _cell_strings, category_order

    cats = summary.get(protocol, {})
    lines = ["| Category | Method | rotation error ↓ | translation error (m) ↓ | joint state error ↓ | time ↓ | "
             "paper's ReAPER: rotation / translation / joint / time |", "|---|---|---|---|---|---|---|"]
    for category in category_order(list(cats)):
        if category == "all":
            continue
        paper, source = paper_row(category)
        paper_text = "—" if paper is None else (
            f"{paper['rot']} / {paper['trans']} / {paper.get('joint', '—')} / {paper.get('time', '—')}"
            + ("" if source == "Table 1" else f" ({source})"))
        shown = [m for m in methods if m in cats[category]]
        for i, method in enumerate(shown):
            s = _cell_strings(cats[category][method])
            lines.append(f"| {category.replace('_', ' ') if i == 0 else ''} | {method} | {s['rot']} | {s['trans']} | "
                         f"{s['joints']} | {s['time']} | {paper_text if i == 0 else ''} |")
    return "\n".join(lines) + "\n"
