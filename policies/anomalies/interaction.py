"""Anomalies that act on the partner: pushing aside, thwarting, aggressive reeving and overtaking.

Longitudinal positions are compared on the onset lane (the carriageway's lanes are
parallel), centre to centre; a *bumper gap* subtracts one car length.
"""

from __future__ import annotations

from highway_env.road.road import LaneIndex

from policies.anomalies.common import LENGTH, PartnerAnomaly, gap_along
from policies.behaviour import EgoPlacement, register

ALIGN_GAIN = 1.0  # [1/s2] pushing aside: acceleration per metre behind the partner
ALIGN_SPEED_GAIN = 1.5  # [1/s] and per m/s slower than the partner
OVERLAP = 1.5 * LENGTH  # [m] pushing aside squeezes while the centres are less than this apart lengthwise
THREAT_RANGE = 80.0  # [m] thwarting reacts to a partner this close behind
SWERVE_TIME = 0.8  # [s] from the start of a cut-in until the car's centre crosses the lane line
CLEARANCE = 0.5  # [m] bumper gap ahead of the partner needed before swerving in front of it


@register
class PushingAside(PartnerAnomaly):
    """Drive alongside the partner in the next lane and squeeze over into it.

    A gap controller brings the car level with the partner; while their centres are less
    than 1.5 car lengths apart lengthwise, the car's lateral offset from its onset lane
    centre towards the partner grows at ``push_rate`` = 0.8 m/s (intensity 0) to 2 m/s
    (intensity 1) up to ``push_offset`` = 1.2 m to 2.0 m. With a 4 m lane and 2 m wide
    cars a mild push leaves 0.8 m between the bodies and a severe one closes the gap: the
    cars touch (a crash) unless the partner gives way.
    """

    name = "pushing_aside"
    layouts = ("side_by_side",)
    ego = EgoPlacement("partner")  # the ego is the car pushed aside
    duration_range = (3.0, 5.0)  # [s] level with the partner, then about 1-2 s of squeezing

    @property
    def push_offset(self) -> float:
        """[m] largest lateral offset towards the partner."""
        return self.scaled(1.2, 2.0)

    @property
    def push_rate(self) -> float:
        """[m/s] how fast the offset grows."""
        return self.scaled(0.8, 2.0)

    def start(self, driver) -> None:
        super().start(driver)
        self._side = 1.0 if self.along(self.partner)[1] > 0 else -1.0
        self._offset = 0.0

    def control(self, driver) -> dict:
        behind = -self.ahead_of_partner(driver)
        dt = self.tick(driver)
        if abs(behind) < OVERLAP:
            self._offset = min(self.push_offset, self._offset + self.push_rate * dt)
        acc = ALIGN_GAIN * behind + ALIGN_SPEED_GAIN * (self.partner.speed - driver.speed)
        acc += self.braking(driver, [self.lane_index])
        return self.command(driver, self.lane_index, self._side * self._offset, acc)


@register
class Thwarting(PartnerAnomaly):
    """The slower leader keeps a faster partner from overtaking it.

    While the partner is behind within 80 m or level with it (less than two car lengths
    ahead), the driver speeds up to the partner's speed plus ``margin`` = 0.5 m/s
    (intensity 0) to 2 m/s (intensity 1), accelerating at up to ``acceleration`` = 2 to 4
    m/s2; and whenever the partner heads for another lane (its target lane) the driver
    moves into that lane in front of it, as long as its rear is at least
    ``block_headway`` = 0.8 s to 0.3 s of the partner's speed ahead of the partner's
    front. Once the partner is past, it gives up and drives normally.
    """

    name = "thwarting"
    layouts = ("overtaken",)
    ego = EgoPlacement("partner")  # the ego is the faster car kept from overtaking
    duration_range = (3.0, 6.0)  # [s]
    latest_onset = 4.0  # [s] earliest the partner can be close behind
    reach = 20.0  # [m] the behaviour starts once the partner is this close behind (centre distance)

    @classmethod
    def ready(cls, driver, partner) -> bool:
        return 0.0 < gap_along(partner, driver) <= cls.reach

    @property
    def margin(self) -> float:
        """[m/s] speed kept above the partner's."""
        return self.scaled(0.5, 2.0)

    @property
    def acceleration(self) -> float:
        """[m/s2] largest acceleration to keep ahead."""
        return self.scaled(2.0, 4.0)

    @property
    def block_headway(self) -> float:
        """[s] smallest partner time headway at which the driver cuts over in front of it."""
        return self.scaled(0.8, 0.3)

    def control(self, driver) -> dict:
        ahead = self.ahead_of_partner(driver)
        lane = driver.target_lane_index
        if ahead <= -2 * LENGTH or ahead > THREAT_RANGE:  # the partner is past, or no threat yet
            return self.cruise(driver, lane)
        wanted = self.partner.target_lane_index
        if wanted[:2] == lane[:2] and ahead - LENGTH >= self.block_headway * self.partner.speed:
            lane = wanted
        return self.push(
            driver, lane, self.partner.speed + self.margin, self.acceleration, lateral=driver.lateral_offset
        )


class _CutIn(PartnerAnomaly):
    """Get ahead of the partner in a lane beside it, then cut into the partner's lane in front of it.

    In its :meth:`side_lane` the driver accelerates at up to ``acceleration`` to
    ``pass_margin`` above the faster of its onset speed and the partner's speed. It
    swerves into the partner's lane as soon as it is clear of the partner's front and the
    bumper gap it will have when its centre crosses the line (0.8 s later, at the current
    speed difference) reaches ``cut_headway`` times the partner's speed; then it drives on
    at :meth:`speed_after_cut`.
    """

    cut_headway: float  # [s] partner time headway at which the driver starts cutting in
    pass_margin: float  # [m/s] speed above the partner's while getting ahead
    acceleration: float  # [m/s2] largest acceleration while getting ahead

    def side_lane(self, driver) -> LaneIndex:
        """The lane the driver gets ahead in."""
        raise NotImplementedError

    def beside_partner(self) -> LaneIndex:
        """The lane left of the partner's, or right of it where there is none."""
        partner_lane = self.lane_of(self.partner)
        return self.lane_beside(partner_lane, -1 if partner_lane[2] > 0 else +1)

    def speed_after_cut(self, driver) -> tuple[float, float]:
        """(target speed [m/s], acceleration limit [m/s2]) once the driver has cut in."""
        raise NotImplementedError

    def start(self, driver) -> None:
        super().start(driver)
        self._pass_lane = self.side_lane(driver)
        self._pass_speed = max(driver.speed, self.partner.speed) + self.pass_margin
        self.cut_at: float | None = None  # [s] driver clock when it started cutting in

    def control(self, driver) -> dict:
        partner_lane = self.lane_of(self.partner)
        bumper_gap = self.ahead_of_partner(driver) - LENGTH
        gap_at_entry = bumper_gap + SWERVE_TIME * (driver.speed - self.partner.speed)
        if self.cut_at is None and bumper_gap >= CLEARANCE and gap_at_entry >= self.cut_headway * self.partner.speed:
            self.cut_at = driver.clock
            self._cut_speed = driver.speed
        if self.cut_at is None:
            return self.push(driver, self._pass_lane, self._pass_speed, self.acceleration)
        return self.push(driver, partner_lane, *self.speed_after_cut(driver))


@register
class AggressiveOvertaking(_CutIn):
    """Overtake the slower partner ahead with hard acceleration and cut back in close in front of it.

    The pass lane is the one left of the partner's (right of it if there is none). The
    driver accelerates at up to ``acceleration`` = 2.5 m/s2 (intensity 0) to 5 m/s2
    (intensity 1) by ``pass_margin`` = 5 to 10 m/s, and cuts back so that the partner's
    time headway to it is ``cut_headway`` = 0.5 s to 0.1 s when it enters the lane; it
    keeps the speed it had when cutting in.
    """

    name = "aggressive_overtaking"
    layouts = ("overtake",)
    ego = EgoPlacement("partner")  # the ego is the slower car overtaken and cut in on
    duration_range = (4.0, 7.0)  # [s] passing from 25-50 m behind takes 3-6 s
    latest_onset = 4.0  # [s] before a normal overtake of the slower partner would be over
    reach = 25.0  # [m] the behaviour starts once the partner is this close ahead (centre distance)

    @classmethod
    def ready(cls, driver, partner) -> bool:
        return 0.0 < gap_along(driver, partner) <= cls.reach

    @property
    def cut_headway(self) -> float:
        return self.scaled(0.5, 0.1)

    @property
    def pass_margin(self) -> float:
        return self.scaled(5.0, 10.0)

    @property
    def acceleration(self) -> float:
        return self.scaled(2.5, 5.0)

    def side_lane(self, driver) -> LaneIndex:
        return self.beside_partner()

    def speed_after_cut(self, driver) -> tuple[float, float]:
        return self._cut_speed, self.acceleration


@register
class AggressiveReeving(_CutIn):
    """Cut in from the next lane right in front of the partner, then brake.

    Starting beside the partner, the driver accelerates at up to ``acceleration`` = 3
    m/s2 (intensity 0) to 5 m/s2 (intensity 1) by ``pass_margin`` = 4 to 8 m/s, and
    swerves into the partner's lane so that the partner's time headway is ``cut_headway``
    = 0.35 s to 0.1 s when the car's centre crosses the line. In the lane it goes to the
    partner's speed minus ``brake_margin`` = -1 to 4 m/s at up to ``brake`` = 1.5 to 4
    m/s2: a mild reever stays a little faster than the partner, a severe one brakes in
    front of it.
    """

    name = "aggressive_reeving"
    layouts = ("side_by_side",)
    ego = EgoPlacement("partner")  # the ego is the car cut in on and braked in front of
    duration_range = (3.0, 6.0)  # [s] getting ahead takes 1-4 s

    @property
    def cut_headway(self) -> float:
        return self.scaled(0.35, 0.1)

    @property
    def pass_margin(self) -> float:
        return self.scaled(4.0, 8.0)

    @property
    def acceleration(self) -> float:
        return self.scaled(3.0, 5.0)

    @property
    def brake_margin(self) -> float:
        """[m/s] how much slower than the partner the driver wants to be after cutting in."""
        return self.scaled(-1.0, 4.0)

    @property
    def brake(self) -> float:
        """[m/s2] largest deceleration after cutting in."""
        return self.scaled(1.5, 4.0)

    def side_lane(self, driver) -> LaneIndex:
        return self.lane_index if self.lane_index != self.lane_of(self.partner) else self.beside_partner()

    def speed_after_cut(self, driver) -> tuple[float, float]:
        return self.partner.speed - self.brake_margin, self.brake
