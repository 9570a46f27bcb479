"""Generated instructions are true of the scene: landmarks exist, turns are where they are said."""

from __future__ import annotations

import pytest

from mobilevla.tasks.instructions import MapObject, MapRoom, SceneMap, check_instruction, generate_instruction
from mobilevla.tasks.pathgeom import analyse, follow_discrete, resample, simplify


def hand_map() -> SceneMap:
    rooms = [MapRoom("room_0", "living room", (0, 0, 5, 4)), MapRoom("room_1", "kitchen", (5, 0, 10, 4))]
    objs = [
        MapObject("plant_0", "plant", "green", (3.0, 1.8)),  # left of the first leg
        MapObject("chair_0", "chair", "blue", (6.6, 0.5)),  # at the first turn
        MapObject("fridge_0", "fridge", "black", (5.5, 3.6)),  # at the second turn
        MapObject("table_0", "table", "white", (9.0, 2.2)),  # at the goal
        MapObject("sofa_0", "sofa", "red", (0.5, 3.5)),  # near the start
    ]
    return SceneMap(rooms, objs, categories=("plant", "chair", "fridge", "table", "sofa", "bed"),
                    colors=("green", "blue", "black", "white", "red", "purple"), room_types=("living room", "kitchen", "bedroom"))


PATH = [(1.0, 1.0), (2.0, 1.0), (4.0, 1.02), (6.0, 1.0), (6.0, 2.0), (6.0, 3.0), (7.5, 3.0), (9.0, 3.0)]


def test_path_analysis_finds_the_two_turns():
    legs, turns = analyse(PATH, start_yaw=0.0)
    assert [t.direction for t in turns] == ["left", "right"]
    assert turns[0].xy == pytest.approx((6.0, 1.0)) and turns[1].xy == pytest.approx((6.0, 3.0))
    # facing west at the start adds a turn around in place
    _, turns = analyse(PATH, start_yaw=3.14)
    assert [t.direction for t in turns] == ["around", "left", "right"]
    assert len(simplify(PATH)) == 4


@pytest.mark.parametrize("style", ["r2r", "rxr"])
@pytest.mark.parametrize("yaw", [0.0, 1.5708, 3.1])
def test_generated_instructions_pass_the_checker(style, yaw):
    smap = hand_map()
    ins = generate_instruction(smap, PATH, yaw, style=style, seed=3)
    assert check_instruction(ins.text, smap, PATH, yaw) == [], ins.text
    assert "stop" in ins.text.lower()
    for oid in ins.landmarks:
        assert any(o.object_id == oid for o in smap.objects)
    if style == "r2r":
        assert 12 <= ins.words <= 50, ins.text
        assert "blue chair" in ins.text and "white table" in ins.text
    else:
        assert ins.words >= 70, ins.text
        assert "on your left" in ins.text  # the green plant, passed on the left
        assert "kitchen" in ins.text and "living room" in ins.text


def test_rxr_is_longer_than_r2r():
    smap = hand_map()
    assert generate_instruction(smap, PATH, 0.0, "rxr").words > 2 * generate_instruction(smap, PATH, 0.0, "r2r").words


def test_checker_rejects_false_instructions():
    smap = hand_map()
    good = generate_instruction(smap, PATH, 0.0, style="rxr").text
    assert check_instruction(good, smap, PATH, 0.0) == []
    # a landmark the scene does not have
    bad = good.replace("white table", "purple bed")
    assert any("purple bed" in p for p in check_instruction(bad, smap, PATH, 0.0))
    # turns swapped
    swapped = good.replace("turn left", "TMP").replace("turn right", "turn left").replace("TMP", "turn right")
    assert any("turns said" in p for p in check_instruction(swapped, smap, PATH, 0.0))
    # the plant is on the left, not the right
    side = good.replace("green plant on your left", "green plant on your right")
    assert side != good
    assert any("passed on the right" in p for p in check_instruction(side, smap, PATH, 0.0))
    # a turn at a landmark far from that turn
    far = "Walk forward. Turn left at the red sofa. Turn right. Stop next to the white table."
    assert any("not within" in p for p in check_instruction(far, smap, PATH, 0.0))
    # a room the path does not visit
    room = "Walk forward into the bedroom. Turn left. Turn right. Stop."
    assert any("bedroom" in p for p in check_instruction(room, smap, PATH, 0.0))
    # the goal landmark far from the goal
    goal = "Walk forward. Turn left. Turn right. Stop next to the red sofa."
    assert any("goal" in p for p in check_instruction(goal, smap, PATH, 0.0))


def test_discrete_follower_makes_dense_reference_locations():
    actions, poses = follow_discrete(simplify(PATH), 0.0)
    assert actions[-1] == 0 and set(actions) <= {0, 1, 2, 3}
    assert len(poses) == len(actions) + 1
    end = poses[-1]
    assert abs(end[0] - 9.0) < 0.2 and abs(end[1] - 3.0) < 0.2
    # six 15-degree turns left at the first corner, six right at the second
    assert actions.count(2) == 6 and actions.count(3) == 6
    pts = resample(PATH, 0.25)
    assert pts[0] == (1.0, 1.0) and pts[-1] == (9.0, 3.0)


@pytest.mark.parametrize("style", ["r2r", "rxr"])
def test_instruction_parts_are_its_sentences_in_route_order(style):
    from mobilevla.tasks.instructions import current_part

    smap = hand_map()
    ins = generate_instruction(smap, PATH, 0.0, style=style, seed=3)
    texts = [t for t, _ in ins.parts]
    assert " ".join(texts) == ins.text  # the same text, sentence by sentence
    left = [m for _, m in ins.parts]
    assert all(m >= 0 for m in left) and left[-1] == 0.0
    route = sum(leg.length for leg in analyse(PATH, 0.0)[0])  # 5 m east, 2 north, 3 east
    assert route == pytest.approx(10.0)
    if style == "r2r":  # walk (until 1 m before the turn), turn left at the chair, turn right at the fridge, stop
        assert texts[0].startswith("Walk forward") and "Turn left at the blue chair." in texts and texts[-1].startswith("Stop next to")
        assert current_part(ins.parts, route) == texts[0]
        assert current_part(ins.parts, route - 4.5) == "Turn left at the blue chair."  # half a metre before the turn
        assert current_part(ins.parts, route - 5.2) == "Turn left at the blue chair."  # 0.2 m into the next leg
        assert current_part(ins.parts, 2.0) == texts[-1]  # past the last turn, on the way to the goal
    else:  # the description of the start is carried out before the first step
        assert texts[0].startswith("You are starting") and current_part(ins.parts, route) == texts[1]
    assert current_part(ins.parts, route, at_goal=True) == texts[-1]
    assert current_part([], 3.0) is None
