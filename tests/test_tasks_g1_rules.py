"""G1 success rules and failure attribution on hand-made traces."""

from __future__ import annotations

import math

import pytest

from mobilevla.tasks.g1_rules import G1Goal, G1Step, evaluate_g1

T = "cup_1"
SITE = (1.0, 0.0)
TARGET = (1.5, 0.0)


def goal(stages=("grasp", "lift"), **kw):
    return G1Goal("tabletop", "pick", T, TARGET, SITE, stages, **kw)


def at_site(**kw):
    return G1Step(SITE[0], SITE[1], 0.0, **kw)


def test_pick_success_needs_site_grasp_lift_and_still_holding():
    tr = [G1Step(0, 0, 0), at_site(), at_site(skill="grasp", skill_ok=True, skill_object=T, held_object=T),
          at_site(skill="lift", skill_ok=True, skill_object=T, held_object=T)]
    r = evaluate_g1(goal(), tr, TARGET)
    assert r.nav_success and r.manip_success and r.failure is None and r.stages_done == ["grasp", "lift"]
    # dropped it afterwards: not a success, a manipulation failure
    r = evaluate_g1(goal(), tr + [at_site()], TARGET)
    assert r.nav_success and not r.manip_success and r.failure == "manipulation"


def test_site_needs_position_and_heading():
    g = goal()
    facing_away = [G1Step(SITE[0], SITE[1], math.pi)]
    assert not evaluate_g1(g, facing_away, TARGET).nav_success
    assert evaluate_g1(g, [G1Step(SITE[0] - 0.45, 0.1, 0.0)], TARGET).nav_success  # 0.46 m, within 0.5; 5 degrees off
    assert not evaluate_g1(g, [G1Step(SITE[0] - 0.6, 0.0, 0.0)], TARGET).nav_success


def test_failure_attribution_order():
    g = goal(distractor_sites=((5.0, 5.0),))
    wrong = [at_site(skill="grasp", skill_ok=True, skill_object="cup_9", held_object="cup_9")]
    assert evaluate_g1(g, wrong, TARGET).failure == "grounding"
    at_distractor = [G1Step(5.0, 5.0, math.radians(45))]
    assert evaluate_g1(g, at_distractor, TARGET).failure == "grounding"
    lost = [G1Step(0, 0, 0)] * 3
    assert evaluate_g1(g, lost, TARGET).failure == "navigation"
    bumping = [G1Step(0, 0, 0, collided=True)] * 41
    assert evaluate_g1(g, bumping, TARGET).failure == "control"
    fault = [G1Step(0, 0, 0, control_fault=True)]
    assert evaluate_g1(g, fault, TARGET).failure == "control"
    missed = [at_site(), at_site(skill="grasp", skill_ok=False)]
    assert evaluate_g1(g, missed, TARGET).failure == "grasping"
    far_grasp = [G1Step(-2.0, 0.0, 0.0, skill="grasp", skill_ok=False), at_site()]
    assert evaluate_g1(g, far_grasp, TARGET).failure == "navigation"  # positioning error
    no_lift = [at_site(skill="grasp", skill_ok=True, skill_object=T, held_object=T), at_site(skill="lift", skill_ok=False, held_object=T)]
    assert evaluate_g1(g, no_lift, TARGET).failure == "manipulation"


def test_place_needs_transport_and_release_near_the_place_point():
    g = G1Goal("shelf", "pick_place", T, TARGET, SITE, ("grasp", "lift", "transport", "place"), place_xy=(3.0, 0.0))
    held = dict(skill_object=T, held_object=T)
    tr = [at_site(skill="grasp", skill_ok=True, **held), at_site(skill="lift", skill_ok=True, **held),
          G1Step(2.5, 0.0, 0.0, held_object=T), G1Step(2.6, 0.0, 0.0, skill="place", skill_ok=True)]
    assert evaluate_g1(g, tr, (3.1, 0.0)).full_success
    r = evaluate_g1(g, tr, (3.4, 0.0))  # released 0.4 m from the place point
    assert not r.manip_success and r.failure == "manipulation"
    no_carry = tr[:2] + [at_site(skill="place", skill_ok=True)]
    assert evaluate_g1(g, no_carry, (3.0, 0.0)).stages_done == ["grasp", "lift"]
    with pytest.raises(ValueError, match="place_xy"):
        G1Goal("shelf", "pick_place", T, TARGET, SITE, ("grasp", "place"))
    with pytest.raises(ValueError, match="unknown G1 scenario"):
        G1Goal("kitchen", "pick", T, TARGET, SITE, ("grasp",))
