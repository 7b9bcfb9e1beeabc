"""Procedural synthetic long-tail driving corpus, Argoverse-2 style (the embedded default dataset).

Every scene is a deterministic function of ``(seed, index)`` only, so shards can be generated in
parallel and any scene regenerated on its own::

    scn = generate_scenario(17, seed=0)                     # one scene
    for scn in generate_scenarios(1000, seed=0, start=0):   # a stream
        ...

What a scene holds
------------------
* **Map** (:class:`~storage.scenario.VectorMap`): one of four procedurally generated layouts
  (``MAP_KINDS``): a straight multi-lane road, a curved road (arc of radius 70-220 m), a 3-way
  (T) and a 4-way intersection. Roads have 2-3 lanes per direction of width 3.5-3.8 m; lane
  centerlines are stored as polylines with a point every ~1.5 m, cut into segments of <= 40 m.
  Intersections carry connector lanes (``is_intersection=True``) for through, left, right and
  U-turn movements; pedestrian crossings (closed 5-point polygons) sit at intersection arms and
  mid-block on roads; some roads carry bike lanes (``LaneType.BIKE``). The whole scene is rotated
  by a random angle and translated 300-5000 m from the origin (like real city coordinates), so
  models must be translation/rotation invariant.
* **Agents** (``min_agents``..``max_agents`` = 8..24 by default, moderately small so CPU training
  is feasible): vehicles, buses and cyclists are simulated along lane paths with the Intelligent
  Driver Model (desired speed, time headway, minimum gap, max acceleration, comfortable
  deceleration) following leaders on the same lanes, slowing for curves, stopping at red lights
  (a signal phase per intersection: one axis green, or one arm green "split phase") and yielding
  to pedestrians on crossings. Pedestrians walk along sidewalks or cross at crossings; a few
  vehicles are parked. Vehicles enter and leave the scene (partial validity masks); some
  context tracks have short occlusion gaps. T = ``num_observed`` + ``num_future`` = 50 + 60
  steps at 10 Hz.
* **Categories**: one ``FOCAL`` agent per scene carrying the scene's behaviour; ``SCORED``
  agents (focal included: ``min_scored``..``max_scored`` = 2..5) are vehicles/cyclists valid
  for all T steps and moving; other tracks are ``UNSCORED`` (valid at the last observed step
  and >= 20 steps) or ``FRAGMENT``.
* **Labels** (``Scenario.behaviour``): every vehicle / bus / cyclist gets the behaviour it shows
  over the 11 s window (one of ``BEHAVIOURS``); pedestrians and parked vehicles get "". Unscored
  context vehicles turn at intersections too (labelled ``turn_*`` when the turn is visible), so
  count behaviours over ``scored_mask`` only. ``Scenario.rarity`` is "rare" when any scored
  agent has a behaviour in ``RARE_BEHAVIOURS``, else "common". The focal behaviour is checked on
  the simulated trajectory (turn completed, hard braking happened, ...); a scene that does not
  realise it is redrawn from the same (seed, index) random stream.

Behaviour rates (``DEFAULT_BEHAVIOUR_RATES``)
---------------------------------------------
The rates are the distribution of the **focal agent's** behaviour, i.e. the fraction of scenes of
each kind; the defaults are exactly::

    lane_keeping         0.700      yield_to_pedestrian  0.030
    turn_left            0.060      cyclist              0.030
    turn_right           0.060      u_turn               0.015
    lane_change          0.050      erratic              0.015
    sudden_braking       0.040

so 70 % of scenes are "common" and 30 % "rare". The other scored agents drive normally
(``lane_keeping``); in rare scenes they are relabelled by what physics made them do (a follower
of a hard-braking focal agent that brakes harder than 4 m/s^2 becomes ``sudden_braking``, a
vehicle that stops for a crossing pedestrian ``yield_to_pedestrian``). Turns and U-turns need an
intersection: they are drawn only in intersection maps with their rate divided by the
intersection map weight, and the other behaviours are rescaled so the marginals equal the
configured rates exactly (requires sum(turn_left, turn_right, u_turn) <= intersection weight;
with no intersection map at all, turns and U-turns are dropped and the rest renormalised).

Default map weights (``DEFAULT_MAP_WEIGHTS``): straight 0.25, curve 0.15, three_way 0.25,
four_way 0.35.

How the rare behaviours look (timings relative to the end of the observed window, t = 5.0 s)
--------------------------------------------------------------------------------------------
* ``turn_left`` / ``turn_right``: the vehicle enters the turn connector between -0.8 s and
  +1.4 s (left) / -0.6 s and +1.8 s (right); cues in the history: it is in the left-most /
  right-most lane and decelerates (2 m/s^2) for the turn. Heading changes by ~90 degrees.
* ``u_turn``: from the left-most lane into the far lane of the same arm (entering the connector
  between -1.6 s and +0.4 s, slowing strongly before); heading changes by ~180 degrees.
* ``lane_change``: lateral move of one lane width over 3.0-4.2 s starting between -0.8 s and
  +2.0 s, preceded by a 0.2-0.4 m "indicator-like" drift towards the target lane.
* ``sudden_braking``: 4.5-8 m/s^2 braking starting between -0.2 s and +3.0 s down to 0-35 % of the
  speed, spontaneous (half the scenes) or after a slower vehicle cuts in from the adjacent lane
  (then up to 9 m/s^2; the cutter's drift starts ~0.8 s before it enters the lane).
* ``yield_to_pedestrian``: one to three pedestrians step onto a crossing ahead; the vehicle
  starts braking (~2-3 m/s^2) between -0.5 s and +1.5 s and slows to a crawl or stops before the
  crossing while they pass (typically to below 30 % of its speed). Other vehicles whose lane
  the pedestrians cross yield as well.
* ``erratic``: weaving (0.4-1.0 m at 0.15-0.4 Hz) and jerky accelerations (+-2.5 m/s^2), weak in
  the history and full strength in the future.
* ``cyclist``: a cyclist riding in the right-most lane (or the bike lane when there is one).

Observation noise (positions 0.05 m, headings 0.01 rad, velocities 0.05 m/s, all configurable) is
added to the recorded tracks, never to the labels. Positions / headings / velocities of invalid
steps are 0.

Size and speed (default config): ~16 agents per scene (3.5 scored), ~1 550 valid agent-steps and
~1 900 stored centerline points per scene (~87 KB per scene in a shard); ~150 scenes/s of CPU
time on one core (measured 2026-12 on the 2-core dev box; ~100-120/s wall-clock while it was
shared). The car-following model steps at 5 Hz, output steps in between are exact for its
piecewise-constant accelerations.

Modules (one concept each; imports flow down this list)
-------------------------------------------------------
``config``           SyntheticConfig and the behaviour / map-kind vocabulary
``geometry``         polylines, arcs, Bezier connectors, rotations
``road_network``     lanes, routes, crossings, signal phase, conversion to the stored VectorMap
``layouts``          the four map layouts (straight, curve, three_way, four_way)
``paths``            a route as one path with arc length and curve speeds
``vehicles``         simulated road users and their driver-model parameters
``draft``            a scene under construction and the rules for placing agents in it
``pedestrians``      crossing and sidewalk pedestrians
``behaviours``       the focal agent and how it shows its behaviour
``context_agents``   the other vehicles: scored lane keepers, queues, context traffic
``traffic``          the car-following simulation of all vehicles at once
``labelling``        tracks from the simulation, focal-behaviour check, incidental labels
``scene``            one attempt at a scene: map, counts, placement, simulation, labels
``assembly``         the stored Scenario: categories, rigid transform, ids, noise
``corpus``           generate_scenario / generate_scenarios (retries and fallback)
``preview``          plot_scenarios
"""

from storage.synthetic.config import (
    BEHAVIOURS,
    DEFAULT_BEHAVIOUR_RATES,
    DEFAULT_MAP_WEIGHTS,
    INTERSECTION_BEHAVIOURS,
    MAP_KINDS,
    RARE_BEHAVIOURS,
    SUDDEN_BRAKE_DECEL,
    SyntheticConfig,
)
from storage.synthetic.corpus import generate_scenario, generate_scenarios
from storage.synthetic.preview import plot_scenarios

__all__ = [
    "BEHAVIOURS",
    "RARE_BEHAVIOURS",
    "INTERSECTION_BEHAVIOURS",
    "MAP_KINDS",
    "DEFAULT_BEHAVIOUR_RATES",
    "DEFAULT_MAP_WEIGHTS",
    "SUDDEN_BRAKE_DECEL",
    "SyntheticConfig",
    "generate_scenario",
    "generate_scenarios",
    "plot_scenarios",
]
