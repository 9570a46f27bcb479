"""DAgger's policy rollouts on G1 trials (eval.rollouts): the plan's oracle labels every state,
and the history of the recorded steps is the one the policy saw."""

import json
from pathlib import Path


def _g1_trial():
    from mobilevla.tasks.suites import build_episodes

    return build_episodes("g1", "train", 1)[0]


def test_a_g1_rollout_that_always_executes_the_expert_is_the_plans_demonstration(lockstep_ckpt, tmp_path):
    from mobilevla.data.plan_expert import record_plan_trajectory
    from mobilevla.eval.rollouts import record_policy_rollouts
    from mobilevla.sim.env import MobileVLAEnv
    from mobilevla.sim.config import SimConfig
    from mobilevla.trajectory import Trajectory

    ep = _g1_trial()
    [folder] = record_policy_rollouts(lockstep_ckpt, [ep], tmp_path / "dagger", beta=1.0, image_size=32)
    got = Trajectory.load(folder)
    env = MobileVLAEnv(SimConfig(robot="g1", image_size=32, render=False))
    try:
        demo = record_plan_trajectory(env, ep, tmp_path / "demo")
    finally:
        env.close()
    assert got.source == "policy-rollout" and got.suite == "g1" and got.embodiment == "g1"
    assert [s.action for s in got.steps] == [s.action for s in demo.steps]  # the oracle's decisions, step by step
    assert got.success and demo.success and got.extras["g1"] == demo.extras["g1"]
    assert {"reach", "grasp", "lift"} <= {s.action.behavior for s in got.steps}
    assert all(s.executed is None for s in got.steps)  # the expert's command ran at every step
    steps = json.loads((Path(folder) / "trajectory.json").read_text())["steps"]
    assert not any("executed" in s for s in steps)  # written as the expert's own files are


def test_a_g1_rollout_of_the_policy_keeps_its_commands_in_the_history(lockstep_ckpt, tmp_path):
    from mobilevla.eval.rollouts import record_policy_rollouts
    from mobilevla.history import history_entry, trajectory_history
    from mobilevla.trajectory import Trajectory

    ep = _g1_trial()
    [folder] = record_policy_rollouts(lockstep_ckpt, [ep], tmp_path / "dagger", beta=0.0, image_size=32, max_steps=6)
    t = Trajectory.load(folder)  # the executed commands survive the file
    assert len(t.steps) == 6 and all(s.executed is not None for s in t.steps)
    # the first stage walks to the manipulation site: every label is the oracle's locomotion
    assert {s.action.behavior for s in t.steps} == {"locomotion"}
    hist = trajectory_history(t.steps, 6, 6)
    assert hist == [history_entry(s.step_index, s.pose.to_list(), s.executed, s.nav_action) for s in t.steps]
    assert any(s.executed != s.action for s in t.steps)  # the policy's commands, not the labels
    assert not t.success and t.extras["g1"]["nav_success"] is False
