"""ResFiT (Ankile et al. 2025, "Residual Off-Policy RL for Finetuning Behavior Cloning
Policies"): residual off-policy RL on the frozen ACT-100 base with no operator.

    reshil train resfit task=peg_in_hole_easy seed=0

It is Res-HIL's wiring with ResFiT's objective and values, so it reuses ``res_hil.build``:
a zero-initialised residual head, the 100 demonstrations relabelled as residual targets
(``a - a_base``) in the demo buffer, 50/50 batches, a pure TD3 objective (no BC term, no
residual penalty, no shaping) and 3-step returns.

The values are ResFiT's own (``resfit/rl_finetuning/config/residual_td3.py`` and its RLPD
base config in the authors' release): gamma 0.99, batch 256, n-step 3, actor lr 1e-6,
critic lr 1e-4, tau 0.005, residual scale 0.1, exploration and target noise std 0.05,
one actor step per 4 critic steps, gradient clips 1.0, layer-norm critics. The target-noise
clip is not in those files; 0.3 is the DrQ-v2 value their agent code descends from.
Schedules scale with our budget: ResFiT waits 10,000 of its 300,000 steps (3%) before
learning and warms the critic up for 10,000 steps; here learning starts after 256
transitions (3% of 8,400, as every method) and the critic warms up for 1,000 updates. The
update-to-data ratio is the shared 4 (ResFiT's own is 4 too).
"""

from __future__ import annotations

from .res_hil import build

DEFAULTS: dict = {
    "base.n_demos": 100, "operator": "none", "shaping.lambda_int": 0.0,
    "td3.lambda_bc": 0.0, "td3.lambda_res": 0.0, "td3.policy_noise": 0.05, "td3.noise_clip": 0.3,
    "replay.n_step": 3, "replay.batch_size": 256,
    "learner.gamma": 0.99, "learner.actor_lr": 1e-6, "learner.critic_lr": 1e-4,
    "learner.policy_delay": 4, "learner.grad_clip_actor": 1.0, "learner.grad_clip_critic": 1.0,
    "learner.critic_warmup_updates": 1000,
    "networks.residual_scale": 0.1, "networks.critic_layer_norm": True,
    "collection.exploration_noise": 0.05,
}

__all__ = ["DEFAULTS", "build"]


if __name__ == "__main__":
    from .common import run_as_script

    run_as_script("resfit")
