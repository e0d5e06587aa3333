"""The built-in anomaly behaviours (MAAD's eleven classes); importing registers them.

Modules by kind: :mod:`.lateral` (spreading, staggering), :mod:`.longitudinal`
(tailgating), :mod:`.interaction` (pushing aside, thwarting, aggressive reeving and
overtaking), :mod:`.loss_of_control` (off-road, skidding), :mod:`.wrong_way`; shared
controllers in :mod:`.common`.
"""

from __future__ import annotations

from policies.anomalies import interaction, lateral, longitudinal, loss_of_control, wrong_way  # noqa: F401
