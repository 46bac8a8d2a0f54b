"""Plain-text tables of the benchmark printouts (one column width per column)."""

from __future__ import annotations


def grid(head, rows) -> list[str]:
    width = [max(len(str(r[i])) if i < len(r) else 0 for r in [head] + rows) for i in range(len(head))]
    out = ["  ".join(str(h).ljust(w) for h, w in zip(head, width, strict=True))]
    for r in rows:
        if len(r) < len(head):
            out.append("  ".join(r))
        else:
            out.append("  ".join(str(v).ljust(w) for v, w in zip(r, width, strict=True)))
    return out
