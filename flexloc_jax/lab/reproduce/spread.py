"""Two rows of the reproduction against each other and the seed spread: what the report's headline, pretraining,
motivation and identity-study comparisons all use."""
from __future__ import annotations


def compare(a: dict, b: dict) -> dict:
  """A against B (view averages, mean +- std over seeds): improvement in % of B; is the gap, better or worse,
  beyond the seed spread?"""
  if not a or not b or a["average"]["mean"] is None or b["average"]["mean"] is None:
    return {"available": False}
  ma, mb = a["average"]["mean"], b["average"]["mean"]
  sa, sb = a["average"]["std"], b["average"]["std"]
  spread = None if sa is None or sb is None else sa + sb
  return {"available": True, "a_cm": ma, "b_cm": mb, "improvement_pct": 100.0 * (mb - ma) / mb,
          "gap_cm": mb - ma, "spread_cm": spread,
          "beyond_spread": None if spread is None else bool(abs(mb - ma) > spread)}  # either direction
