"""Longitudinal anomalies: tailgating."""

from __future__ import annotations

from policies.anomalies.common import LENGTH, PartnerAnomaly
from policies.behaviour import EgoPlacement, register

GAP_GAIN = 0.6  # [1/s2] tailgating gap controller: acceleration per metre of gap error
SPEED_GAIN = 1.2  # [1/s] and per m/s of speed difference to the leader
MIN_BUMPER_GAP = 1.5  # [m] never closer than this, bumper to bumper


@register
class Tailgating(PartnerAnomaly):
    """Close up on the partner ahead and follow it at a time headway far below normal.

    The driver takes the partner's lane (the partner may have moved over to keep right)
    and a gap controller holds the bumper gap at ``time_headway * speed`` (at least 1.5 m):
    ``time_headway`` goes from 0.6 s (intensity 0) to 0.2 s (intensity 1), against the
    normal drivers' 1-2 s. It closes in accelerating at up to ``approach`` = 2 to 4 m/s2
    and brakes as hard as needed. With the partner not ahead it drives on normally.
    Closing in from a normal 1.5 s headway at highway speed takes about 4-6 s, hence the
    longer ``duration_range``.
    """

    name = "tailgating"
    layouts = ("following",)
    ego = EgoPlacement("partner")  # the ego is the leader sat on
    duration_range = (8.0, 14.0)  # [s] closing up from a normal gap takes 3-6 s, then it sits on the bumper

    @property
    def time_headway(self) -> float:
        """[s] bumper gap over speed held behind the leader."""
        return self.scaled(0.6, 0.2)

    @property
    def approach(self) -> float:
        """[m/s2] largest acceleration while closing in."""
        return self.scaled(2.0, 4.0)

    def control(self, driver) -> dict:
        lane = self.lane_of(self.partner)
        lead = self.leader(driver, lane)
        if self.ahead_of_partner(driver) >= 0 or lead is None:  # nobody to tailgate: drive on
            return self.cruise(driver, driver.target_lane_index)
        gap, closing = lead
        wanted = LENGTH + max(MIN_BUMPER_GAP, self.time_headway * driver.speed)
        acc = GAP_GAIN * (gap - wanted) - SPEED_GAIN * closing
        return self.command(driver, lane, driver.lateral_offset, min(acc, self.approach))
