"""Three anomaly types beyond MAAD's eleven, written as examples of the behaviour plug-in API.

A plug-in is a :class:`~policies.behaviour.Behaviour` subclass in any importable module
(here built on :class:`~policies.anomalies.common.Anomaly` for its intensity scale and
lane-following commands): a snake_case ``name``, the scene ``layouts`` it acts in
(:data:`envs.layouts.LAYOUTS`), a ``duration_range`` [s], and ``control(driver)`` returning
``{"steering": [rad], "acceleration": [m/s2]}`` every simulation frame while it acts;
``start``/``stop``/``dynamics``/``label`` are optional hooks, ``ego`` (a
:class:`~policies.behaviour.EgoPlacement`) where a closed-loop ego starts to be endangered.
Labels are the default ones: ignore from 0.4 s before to 0.6 s after onset, abnormal until
the behaviour ends.

Importing this module registers nothing, so ``import policies.anomalies`` and the MAAD
presets are unchanged. Load one by its spec, which validates and registers it::

    from saber_sim.offline.stress import load_behaviour
    load_behaviour("policies.extra_anomalies:SuddenBraking")

or stress-test a trained detector on it:
``saber-sim stress --checkpoint runs/X --anomaly policies.extra_anomalies:SuddenBraking``.
Every parameter goes linearly with the episode's intensity from its mild value (0) to its
severe value (1); randomness comes only from the behaviour's own generator ``self.rng``.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from policies.anomalies.common import Anomaly
from policies.behaviour import EgoPlacement
from policies.control import speed_toward, steering_for_heading

#: single-driver layouts where no vehicle follows the acting one in its lane at the start
NOBODY_BEHIND = ("following", "overtake", "opposite")
#: those where it also keeps its lane until onset (in "overtake" it pulls out to pass its partner)
KEEPS_LANE = ("following", "opposite")


class SuddenBraking(Anomaly):
    """Plug-in example: brake hard in free flow, for no reason ahead, then drive on normally.

    From onset the driver keeps its lane and brakes at ``deceleration`` = 5 m/s2
    (intensity 0) to 9 m/s2 (intensity 1, an emergency stop on dry asphalt), where settled
    normal drivers brake at under 2 m/s2, down to ``speed_factor`` = 0.5 to 0 times its
    onset speed, and holds that speed until the behaviour ends; then the IDM takes over
    again and accelerates back to its desired speed. The braking bypasses the +-6 m/s2
    bound of the built-in commands.
    """

    name = "sudden_braking"
    layouts = NOBODY_BEHIND
    #: closed loop: following it in its lane about a second behind, in layouts where it keeps its lane
    ego = EgoPlacement(ahead=(-30.0, -20.0), layouts=KEEPS_LANE)
    duration_range = (3.0, 5.0)  # [s] the braking itself takes 2-3 s

    @property
    def deceleration(self) -> float:
        """[m/s2] braking until the final speed."""
        return self.scaled(5.0, 9.0)

    @property
    def speed_factor(self) -> float:
        """[] final speed over the onset speed."""
        return self.scaled(0.5, 0.0)

    def start(self, driver) -> None:
        super().start(driver)
        self.final_speed = self.speed_factor * driver.speed

    def control(self, driver) -> dict:
        return {
            "steering": self.steer(driver, self.lane_index, driver.lateral_offset),
            "acceleration": speed_toward(driver, self.final_speed, limit=self.deceleration),
        }


def mirrored(driver) -> SimpleNamespace:
    """The driver seen as a car driving forwards: heading turned by pi, speed negated.

    The mirror has the driver's position, velocity and parameters, so the IDM leader search
    and interaction term of :class:`~policies.anomalies.common.Anomaly` see a reversing car
    brake for the vehicles behind it, which it drives towards.
    """
    return SimpleNamespace(
        position=driver.position,
        velocity=driver.velocity,
        heading=driver.heading + np.pi,
        speed=-driver.speed,
        road=driver.road,
        params=driver.params,
    )


class Reversing(Anomaly):
    """Plug-in example: stop in the lane and reverse along the carriageway until the episode ends.

    The driver brakes at ``deceleration`` = 4 m/s2 (intensity 0) to 7 m/s2 (intensity 1)
    to a standstill, then reverses in its onset lane, still facing along it: its speed goes
    negative, to ``-reverse_speed`` = -3 to -8 m/s at ``reverse_acceleration`` = 1 to
    2.5 m/s2, so it moves against the lane direction with its heading along it (unlike
    wrong-way driving, which turns the heading round). It brakes for vehicles behind it
    (through :func:`mirrored`) and never resumes normal driving (``until_end``).

    Lane keeping in reverse: the heading reference is the lane's plus
    ``REVERSE_GAIN`` times the lateral error, and the heading controller's steering is
    negated. In highway-env's kinematic bicycle model this is stable for any backward
    speed when the gain is below ``1 / (LENGTH / 2)`` = 0.4 rad/m; a speed-scaled lateral
    controller like the forward one's is not, at low speed.
    """

    name = "reversing"
    layouts = NOBODY_BEHIND
    ego = EgoPlacement(ahead=(-30.0, -20.0), layouts=KEEPS_LANE)  # as sudden braking
    duration_range = (8.0, 14.0)  # [s] stopped after 3-6 s, then reversing
    until_end = True
    reverses = True
    REVERSE_GAIN = 0.1  # [rad/m] heading correction per metre of lateral error
    MAX_CORRECTION = 0.1  # [rad] bound of that correction

    @property
    def deceleration(self) -> float:
        """[m/s2] braking to a standstill."""
        return self.scaled(4.0, 7.0)

    @property
    def reverse_speed(self) -> float:
        """[m/s] backward speed reached."""
        return self.scaled(3.0, 8.0)

    @property
    def reverse_acceleration(self) -> float:
        """[m/s2] acceleration backwards."""
        return self.scaled(1.0, 2.5)

    def control(self, driver) -> dict:
        if driver.speed > 0.0:  # still rolling forwards
            return {
                "steering": self.steer(driver, self.lane_index, driver.lateral_offset),
                "acceleration": -self.deceleration,
            }
        s, r = self.lane.local_coordinates(driver.position)
        correction = np.clip(self.REVERSE_GAIN * (r - driver.lateral_offset), -self.MAX_CORRECTION, self.MAX_CORRECTION)
        mirror = mirrored(driver)
        backwards = speed_toward(mirror, self.reverse_speed, limit=self.reverse_acceleration)
        backwards += self.braking(mirror, [self.lane_index])
        return {
            "steering": -steering_for_heading(driver, self.lane.heading_at(s) + correction),
            "acceleration": -backwards,
        }


class ErraticSpeeding(Anomaly):
    """Plug-in example: speed far above the driver's desired speed, surging and braking at random.

    The driver keeps its onset lane and chases a target speed redrawn every 0.8-1.6 s
    (uniform): alternately above and below ``excess`` = 10 m/s (intensity 0) to 16 m/s
    (intensity 1) over its desired speed, by ``swing`` = 5 to 8 m/s times a U(0.5, 1)
    draw, reached at up to ``limit`` = 5 to 6 m/s2 either way (highway-env caps speed at
    40 m/s), against the normal drivers' speeds within about 1 m/s of their desired one.
    The built-in aggressive IDM term (0.3 s headway) still brakes it for vehicles ahead.
    It keeps at it until the episode ends (``until_end``): handed back at up to 20 m/s
    over its desired speed, the normal IDM would brake at 6 m/s2 in a normal-labelled tail.
    """

    name = "erratic_speeding"
    layouts = ("side_by_side", "overtaken", "opposite")
    #: closed loop: the ego follows it (the default placement), in layouts where no partner drives behind it
    ego = EgoPlacement(layouts=("side_by_side", "opposite"))
    duration_range = (5.0, 10.0)  # [s] three to ten surges and brakings
    until_end = True
    HOLD = (0.8, 1.6)  # [s] range of the time each target speed is held

    @property
    def excess(self) -> float:
        """[m/s] mean target speed above the desired speed."""
        return self.scaled(10.0, 16.0)

    @property
    def swing(self) -> float:
        """[m/s] largest deviation of a target from that mean."""
        return self.scaled(5.0, 8.0)

    @property
    def limit(self) -> float:
        """[m/s2] bound of the acceleration and braking."""
        return self.scaled(5.0, 6.0)

    def start(self, driver) -> None:
        super().start(driver)
        self._side = -1.0  # the first target lies above the mean: a surge
        self._next_draw = driver.clock

    def control(self, driver) -> dict:
        if driver.clock >= self._next_draw:
            self._side = -self._side
            deviation = self._side * self.swing * float(self.rng.uniform(0.5, 1.0))
            self.target_speed = driver.params.desired_speed + self.excess + deviation
            self._next_draw = driver.clock + float(self.rng.uniform(*self.HOLD))
        return self.push(driver, self.lane_index, self.target_speed, self.limit, lateral=driver.lateral_offset)
