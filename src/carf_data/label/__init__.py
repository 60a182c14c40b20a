"""The label stage: subtasks from the gripper signal (``subtasks``), progress labels of successful
episodes (``progress``, paper eq. 1-3) and synthetic failures (``synthetic``: gripper flips;
``synthetic_kinds``: the other kinds); ``stage`` is ``carf label``.

Reads: ``episodes``, ``steps``. Writes: ``labels``, ``synthetic``, ``num_subtasks`` in ``episodes``.
May import: ``core``.
"""
