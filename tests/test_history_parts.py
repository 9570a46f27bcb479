"""The instruction's sentence a rationale names, read back for the next step's history."""

from mobilevla.history import history_entry, part_phrase, prompt_history, reasoning_part
from mobilevla.types import Pose2D, TaskAction


def test_the_rationale_opening_is_read_back_as_the_entry_part():
    assert part_phrase(" Turn left at the black counter. ") == "turn left at the black counter."
    text = "Now: turn left at the black counter. My target is the desk. So I turn left on the spot."
    assert reasoning_part(text) == "turn left at the black counter."
    assert reasoning_part("<think>Now: stop next to the desk. The goal is in view.</think><answer>{}</answer>") == "stop next to the desk."
    for other in ("My target is the desk. Now: turn left.", "", None, "Now: no sentence end"):
        assert reasoning_part(other) is None
    go = TaskAction(0.5, 0.0, 0.0, "locomotion")
    e = history_entry(3, [1.0, 2.0, 0.0], go, "move forward 25 cm", reasoning_part(text))
    assert e["part"] == "turn left at the black counter."
    assert "part" not in history_entry(3, [1.0, 2.0, 0.0], go, "move forward 25 cm", reasoning_part("My target is the desk."))
    # the policy's own history keeps it through prompt_history (which rewrites only nav_action)
    hist = prompt_history([e], Pose2D(1.0, 2.0, 0.0), Pose2D(1.25, 2.0, 0.0), 4)
    assert hist[-1]["part"] == "turn left at the black counter." and hist[-1]["nav_action"] == "move forward 25 cm"
