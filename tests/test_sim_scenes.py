"""Procedural scenes: determinism, splits, semantic map, bad specs."""

import json

import pytest

from mobilevla.sim.scenes import CATALOG, SPLITS, SceneOptions, generate_scene, scene_seeds, split_of_seed


def test_same_seed_same_scene_and_different_seeds_differ():
    a, b, c = generate_scene(7), generate_scene(7), generate_scene(8)
    assert a.semantic_map() == b.semantic_map()
    assert a.semantic_map()["objects"] != c.semantic_map()["objects"]


def test_splits_disjoint_and_val_seen_reuses_train():
    train, seen, unseen, test = (set(scene_seeds(s, 50)) for s in ("train", "val_seen", "val_unseen", "test"))
    assert seen <= train
    assert not (unseen & train) and not (test & train) and not (unseen & test)
    assert all(split_of_seed(s) == "val_unseen" for s in unseen)
    with pytest.raises(ValueError, match="belongs to split range"):
        generate_scene(3, "val_unseen")
    with pytest.raises(ValueError, match="unknown split"):
        scene_seeds("validation", 3)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_scene_contents_are_consistent(seed):
    s = generate_scene(seed)
    assert 1 <= len(s.rooms) <= 6
    assert len(s.doors) >= len(s.rooms) - 1  # a spanning tree of doorways at least
    m = json.loads(json.dumps(s.semantic_map()))
    for o in m["objects"]:
        for key in ("object_id", "category", "color", "room", "position", "yaw", "size", "graspable", "on_surface"):
            assert key in o
    for o in s.objects:
        if o.kind == "furniture":
            assert o.category in CATALOG
            room = next(r for r in s.rooms if r.room_id == o.room_id)
            x0, y0, x1, y1 = o.footprint()
            rx0, ry0, rx1, ry1 = room.bounds
            assert rx0 - 1e-6 <= x0 and x1 <= rx1 + 1e-6 and ry0 - 1e-6 <= y0 and y1 <= ry1 + 1e-6
        if o.kind == "small":
            sup = s.object(o.on_surface)
            assert o.graspable and any(abs(o.z_min - h) < 1e-6 for h in sup.surfaces)


def test_room_types_and_sizes_vary_over_seeds():
    types, counts = set(), set()
    for seed in range(20):
        s = generate_scene(seed)
        types |= {r.type for r in s.rooms}
        counts.add(len(s.rooms))
    assert len(types) >= 6 and len(counts) >= 4


def test_broken_scene_specs_say_what_is_wrong():
    with pytest.raises(ValueError, match="unknown key"):
        generate_scene(0, options={"n_room": 2})
    with pytest.raises(ValueError, match="n_rooms must be 1..6"):
        generate_scene(0, options={"n_rooms": 9})
    with pytest.raises(ValueError, match="room_size"):
        generate_scene(0, options={"room_size": [0.5, 3]})
    with pytest.raises(ValueError, match="missing field"):
        generate_scene(0, options={"extra_objects": [{"object_id": "x", "category": "box"}]})
    with pytest.raises(ValueError, match="unknown colour"):
        generate_scene(0, options={"extra_objects": [{"object_id": "x", "category": "box", "position": [1, 1, 0.2], "size": [0.2, 0.2, 0.2], "color": "mauve"}]})
    with pytest.raises(ValueError, match="non-negative integer"):
        generate_scene(-1)
    assert SceneOptions.from_dict({"n_rooms": 2}).n_rooms == 2
    assert set(SPLITS) == {"train", "val_seen", "val_unseen", "test"}
