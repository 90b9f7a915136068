"""Tensordict keys of the method, in one place.

Stored transitions (what the replay buffers hold and ``TD3BCResidualLoss`` reads) have:

- ``observation``, ``action_base`` (a_base = pi_BC(o)) at the root and under ``next``;
- ``action``: the *executed* action (a_base + a_res, or a_human when the operator acted);
- ``action_residual``: the residual the policy proposed;
- ``action_human``: the operator's (or demonstrator's) action, zeros where there is none;
- ``intervention``: True where ``action_human`` was executed (every demonstration row too);
- ``next/reward`` (the task's) and ``next/reward_shaped`` (with the intervention penalty);
- ``steps_to_next_obs``: how many steps ``next`` is ahead (1; n for n-step returns,
  ``reshil.nstep``), TorchRL's key, read by its TD(0) estimator;
- ``is_demo``: set by ``PairedReplayBuffer.sample``: True for rows from the demo buffer.

While collecting, the environment step reports what it executed under ``next``
(``action_executed``, ``intervention``, ``action_human``, ``residual_nan``), and the policy's
``action`` is the residual; ``reshil.storing.StoredLayout`` turns that into the stored layout.
"""

from __future__ import annotations

OBSERVATION = "observation"
ACTION = "action"
ACTION_BASE = "action_base"
ACTION_RESIDUAL = "action_residual"
ACTION_HUMAN = "action_human"
ACTION_EXECUTED = "action_executed"
INTERVENTION = "intervention"
RESIDUAL_NAN = "residual_nan"  # the policy's residual was not finite; a_base was executed
REWARD = "reward"
REWARD_SHAPED = "reward_shaped"
DONE = "done"
TERMINATED = "terminated"
IS_DEMO = "is_demo"
STEPS_TO_NEXT_OBS = "steps_to_next_obs"  # TorchRL's name (MultiStep, value estimators)
STATE_ACTION_VALUE = "state_action_value"
ENV_INDEX = "env_index"  # which sub-env a row belongs to, for stateful base policies
# Written under ``next`` by collection envs that need them, never stored:
STEP_STARTED = "step_started_s"  # RealTimePacing: when the step started (monotonic clock, s)
STEP_LATE = "step_late"  # RealTimePacing: the step started after its deadline
TRANSITION_INDEX = "transition_index"  # TransitionCounter: 0, 1, 2, ... over an env's life
