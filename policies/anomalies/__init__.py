"""The built-in anomaly behaviours (MAAD's eleven classes); importing registers them."""
from __future__ import annotations

from policies.anomalies import lateral  # noqa: F401
