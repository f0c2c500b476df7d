"""The column struct a task's observation kernel writes by: each term's first column from its
subtask's layouts and the arm's joint count, and layouts it cannot serve refused in one line."""

import pytest

from symdex.tasks.observations import (ABSENT, ARM_TERMS, LAST_ACTION, ObsLayout, ObsTerm, column_struct,
                                       subtask_columns)

PLAIN = ObsLayout(ARM_TERMS + (ObsTerm("cube_position", "position"), LAST_ACTION))
WITH_GOAL = ObsLayout(ARM_TERMS + (ObsTerm("goal", "position"), ObsTerm("cube_position", "position"), LAST_ACTION))
PRIVILEGED = (ObsTerm("cube_mass", "scalar"), ObsTerm("cube_rotation", "rotation"))
Columns = column_struct("ExampleColumns", __name__, ObsLayout(PLAIN.terms + PRIVILEGED),
                        ObsLayout(WITH_GOAL.terms + PRIVILEGED))


@pytest.mark.parametrize("joints", [22, 7])
def test_each_term_starts_where_its_subtasks_layout_puts_it(joints):
    """palm 3 + rotation 9, then the joints' two blocks of ``joints`` each: every later term moves
    with the joint count, and by the terms its own layout has before it."""
    plain, with_goal = subtask_columns(Columns, [(PLAIN, ObsLayout(PLAIN.terms + PRIVILEGED)),
                                                 (WITH_GOAL, ObsLayout(WITH_GOAL.terms + PRIVILEGED))],
                                       joints, "cpu").numpy()
    arm = 12 + 2 * joints
    assert (plain["palm_rotation"], plain["joint_position"], plain["joint_velocity"]) == (3, 12, 12 + joints)
    assert (plain["goal"], plain["cube_position"], plain["last_action"]) == (ABSENT, arm, arm + 3)
    assert (with_goal["goal"], with_goal["cube_position"], with_goal["last_action"]) == (arm, arm + 3, arm + 6)
    for row, policy_end in ((plain, arm + 3 + joints), (with_goal, arm + 6 + joints)):
        assert (row["policy_end"], row["cube_mass"], row["cube_rotation"], row["critic_end"]) == (
            policy_end, policy_end, policy_end + 1, policy_end + 10)


def test_layouts_without_columns_are_refused():
    with pytest.raises(ValueError, match="critic layout must start with its policy's terms"):
        subtask_columns(Columns, [(WITH_GOAL, ObsLayout(PLAIN.terms + PRIVILEGED))], 22, "cpu")
    with pytest.raises(ValueError, match=r"terms \['tote_position'\] have no column in .*ExampleColumns"):
        unknown = ObsLayout(PLAIN.terms + (ObsTerm("tote_position", "position"),))
        subtask_columns(Columns, [(PLAIN, unknown)], 22, "cpu")
    with pytest.raises(ValueError, match="'goal' is a .* in one layout and a .* in another"):
        column_struct("Clash", __name__, WITH_GOAL, ObsLayout((ObsTerm("goal", "scalar"),)))
    for name in ("policy_end", "goal-point", "lambda"):
        with pytest.raises(ValueError, match=f"observation term '{name}' cannot name a column"):
            column_struct("Bad", __name__, ObsLayout((ObsTerm(name, "scalar"),)))
    with pytest.raises(ValueError, match="distinct names"):
        ObsLayout(PLAIN.terms + (ObsTerm("cube_position", "position"),))
