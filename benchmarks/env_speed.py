"""Control steps per second of every task, with state and with pixel observations: the raw
composer env and the TorchRL env with its transforms, measured in one run, in free motion
(the held object never touches anything).

    python benchmarks/env_speed.py                             # every task, state + pixels
    python benchmarks/env_speed.py --tasks peg_in_hole_easy --obs pixels --one-core
    python benchmarks/env_speed.py --tasks peg_in_hole_hard --steps 3000 --json

For pixels it also times the encoder on one step's images (every camera, one batch; the
frozen encoder's channels-last weights, and the same weights laid out contiguously,
interleaved) and the pixel training env (render, encode, concatenate: what ``obs=pixels``
steps).

The TorchRL rows also give the pipeline's own cost: the microseconds per step spent outside
the composer env's ``step`` and ``reset``, timed inside the same loop. With state
observations, the same pipeline is timed with the physics taken out (the composer env's
``step`` returns a stored time step), for the TorchRL env and for its base env alone.

``--one-core`` pins the process to one CPU and the software renderer (llvmpipe) to one
thread. For state observations it also times dm_control's ``physics.step()`` called once
per physics step against one call for a whole control step: the cost that
``reshil_envs.Environment`` removes.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import time

import numpy as np
import torch

import reshil_envs  # before dm_control: sets MUJOCO_GL
from reshil.tasks import composer_env_of, load, make_env, task_names


def free_motion_actions(steps: int) -> np.ndarray:
    """A smooth, bounded figure of motion 4-8 cm above the hole (excursions ~1.5 cm)."""
    t = np.arange(steps)[:, None]
    phases = np.array([[0.0, 1.0, 2.0, 0.5, 1.5, 2.5]])
    periods = np.array([[19.0, 23.0, 29.0, 31.0, 37.0, 41.0]])
    scale = np.array([[0.5, 0.5, 0.3, 0.3, 0.3, 0.3]])
    return scale * np.sin(2 * np.pi * t / periods + phases)


def time_raw(task: str, obs: str, image_size: int, actions: np.ndarray,
             episode_steps: int) -> tuple[float, int]:
    env = load(task, seed=0, obs=obs, image_size=image_size)
    env.reset()
    contacts = 0
    start = time.perf_counter()
    for i, action in enumerate(actions):
        if i % episode_steps == 0:
            env.reset()
        env.step(action)
        contacts += env.physics.data.ncon > 0
    elapsed = time.perf_counter() - start
    env.close()
    return len(actions) / elapsed, contacts


def time_torchrl(task: str, obs: str, image_size: int, actions: np.ndarray,
                 episode_steps: int, encoder=None) -> tuple[float, float]:
    """Steps per second of the TorchRL env, and the microseconds per step spent outside
    the composer env's own ``step`` and ``reset`` (the TorchRL pipeline's cost, timed in
    the same loop: less exposed to the machine's noise than a ratio of two loops)."""
    env = make_env(task, seed=0, obs=obs, image_size=image_size, encoder=encoder)
    composer = composer_env_of(env)
    inside = [0.0]

    def timed(method):
        def call(*args, **kwargs):
            start = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                inside[0] += time.perf_counter() - start
        return call

    composer.step, composer.reset = timed(composer.step), timed(composer.reset)
    actions = torch.as_tensor(actions, dtype=torch.float32)
    td = env.reset()
    inside[0] = 0.0
    start = time.perf_counter()
    for i, action in enumerate(actions):
        if i % episode_steps == 0:
            td = env.reset()
        td["action"] = action
        _, td = env.step_and_maybe_reset(td)
    elapsed = time.perf_counter() - start
    env.close()
    return len(actions) / elapsed, (elapsed - inside[0]) / len(actions) * 1e6


def time_pipeline_without_physics(task: str, steps: int = 3000) -> tuple[float, float]:
    """Microseconds per ``step_and_maybe_reset`` with the physics taken out (the composer
    env's ``step`` returns one stored time step): the TorchRL env of ``make_env``, and its
    base env (``ComposerEnv``, no transforms). The difference is the transform layer's."""
    env = make_env(task, seed=0)
    composer = composer_env_of(env)
    env.reset()
    stored = composer.step(np.zeros(composer.action_spec().shape))
    observation = dict(stored.observation)
    # a fresh dict each call: TorchRL's reading of a step adds entries to it
    composer.step = lambda action: stored._replace(observation=dict(observation))
    timings = []
    for stepped in (env, env.base_env):
        td = stepped.reset()
        action = torch.zeros(stepped.action_spec.shape, dtype=stepped.action_spec.dtype)
        start = time.perf_counter()
        for _ in range(steps):
            td["action"] = action
            _, td = stepped.step_and_maybe_reset(td)
        timings.append((time.perf_counter() - start) / steps * 1e6)
    env.close()
    return timings[0], timings[1]


def time_physics_calls(task: str, control_steps: int = 200) -> tuple[float, float]:
    """Microseconds per control step: ``physics.step()`` per physics step, and one
    ``physics.step(n)`` call."""
    env = load(task, seed=0)
    env.reset()
    physics, n = env.physics, env.task.physics_substeps
    start = time.perf_counter()
    for _ in range(control_steps):
        for _ in range(n):
            physics.step()
    per_call = (time.perf_counter() - start) / control_steps * 1e6
    start = time.perf_counter()
    for _ in range(control_steps):
        physics.step(n)
    batched = (time.perf_counter() - start) / control_steps * 1e6
    env.close()
    return per_call, batched


def time_render(task: str, image_size: int, images: int = 100) -> tuple[float, float]:
    """Milliseconds per wrist-camera image: a kept renderer (what pixel observations use)
    and ``physics.render``, which builds a camera for every image (what dm_control's
    ``MJCFCamera`` observable does)."""
    from reshil_envs.base import CameraImage

    env = load(task, seed=0)
    env.reset()
    physics, camera = env.physics, env.task.cameras["wrist_left"]
    kept = CameraImage(camera, image_size, image_size)
    kept(physics)  # the first image makes the GL context
    start = time.perf_counter()
    for _ in range(images):
        kept(physics)
    kept_ms = (time.perf_counter() - start) / images * 1e3
    camera_id = int(physics.bind(camera).element_id)
    start = time.perf_counter()
    for _ in range(images):
        physics.render(image_size, image_size, camera_id=camera_id)
    fresh_ms = (time.perf_counter() - start) / images * 1e3
    env.close()
    return kept_ms, fresh_ms


def time_encode(task: str, image_size: int, encoder, steps: int = 50) -> float:
    """Milliseconds to encode one control step's images (every camera of the task, one
    batch, as ``EncodeImages`` does)."""
    env = load(task, seed=0, obs="pixels", image_size=image_size)
    cameras = list(env.task.cameras)
    observation = env.reset().observation
    images = torch.from_numpy(np.stack([observation[c] for c in cameras]))
    env.close()
    with torch.no_grad():
        encoder(images)  # the first call allocates
        start = time.perf_counter()
        for _ in range(steps):
            encoder(images)
    return (time.perf_counter() - start) / steps * 1e3


def measure(task: str, obs: str, args: argparse.Namespace) -> dict:
    actions = free_motion_actions(args.steps)
    raw, wrapped, ratios, pipeline = [], [], [], []
    contacts = 0
    for _ in range(args.repeats):  # interleaved, so both see the same machine load
        rate, touched = time_raw(task, obs, args.image_size, actions, args.episode_steps)
        raw.append(rate)
        contacts += touched
        rate, outside_us = time_torchrl(task, obs, args.image_size, actions,
                                        args.episode_steps)
        wrapped.append(rate)
        pipeline.append(outside_us)
        ratios.append(wrapped[-1] / raw[-1])
    result = {
        "task": task,
        "obs": obs,
        "image_size": args.image_size if obs == "pixels" else None,
        "steps": args.steps,
        "repeats": args.repeats,
        "raw_steps_per_s": statistics.median(raw),
        "torchrl_steps_per_s": statistics.median(wrapped),
        "torchrl_over_raw": statistics.median(ratios),
        "torchrl_overhead_ms_per_step": 1e3 * (1 / statistics.median(wrapped)
                                              - 1 / statistics.median(raw)),
        "torchrl_pipeline_us_per_step": statistics.median(pipeline),
        "steps_in_contact": contacts,
    }
    if obs == "pixels":
        kept_ms, fresh_ms = time_render(task, args.image_size)
        result["ms_per_image_kept_renderer"] = kept_ms
        result["ms_per_image_physics_render"] = fresh_ms
        encoder = _encoder(args.encoder)
        result["encoder"] = args.encoder
        result["cameras"] = len(load(task).task.cameras)
        # the frozen encoder computes channels-last; the same weights laid out contiguously
        # (as before that), interleaved in one run
        contiguous = copy.deepcopy(encoder).to(memory_format=torch.contiguous_format)
        timed = [(time_encode(task, args.image_size, encoder),
                  time_encode(task, args.image_size, contiguous))
                 for _ in range(max(1, args.repeats))]
        result["encode_ms_per_step"] = statistics.median(t for t, _ in timed)
        result["encode_contiguous_ms_per_step"] = statistics.median(t for _, t in timed)
        result["encode_contiguous_over_channels_last"] = statistics.median(
            c / t for t, c in timed)
        # the pixel training env: render, encode, concatenate (what obs=pixels steps)
        trained = [time_torchrl(task, obs, args.image_size, actions, args.episode_steps,
                                encoder)[0] for _ in range(max(1, args.repeats // 2))]
        result["pixel_training_env_steps_per_s"] = statistics.median(trained)
        result["pixel_training_env_ms_per_step"] = 1e3 / statistics.median(trained)
    if obs == "state":
        without = [time_pipeline_without_physics(task) for _ in range(max(1, args.repeats))]
        result["torchrl_us_per_step_without_physics"] = statistics.median(t for t, _ in without)
        result["base_env_us_per_step_without_physics"] = statistics.median(b for _, b in without)
        per_call, batched = time_physics_calls(task)
        result["physics_us_per_control_step_one_call_per_physics_step"] = per_call
        result["physics_us_per_control_step_one_call"] = batched
    return result


def _encoder(spec: str):
    from reshil.encoder import ResNetEncoder, load_encoder

    if spec == "resnet10":
        torch.manual_seed(0)
        return ResNetEncoder().freeze()
    return load_encoder(spec)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=task_names(), choices=task_names(),
                        help="tasks to time (default: all)")
    parser.add_argument("--obs", nargs="+", default=["state", "pixels"],
                        choices=["state", "pixels"], help="observation modes (default: both)")
    parser.add_argument("--image-size", type=int, default=84,
                        help="pixel observations: image height and width (default: 84)")
    parser.add_argument("--encoder", default="resnet10",
                        help="pixels: the encoder timed in the pixel training env: resnet10 "
                             "(untrained weights: the same cost) or a weights file")
    parser.add_argument("--steps", type=int, default=2000, help="control steps per repeat")
    parser.add_argument("--repeats", type=int, default=5, help="medians are over repeats")
    parser.add_argument("--episode-steps", type=int, default=100,
                        help="reset every this many steps (resets are part of the cost)")
    parser.add_argument("--one-core", action="store_true",
                        help="pin to one CPU; the software renderer on one thread")
    parser.add_argument("--json", action="store_true", help="print one JSON object per line")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.one_core:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        os.environ["LP_NUM_THREADS"] = "1"  # read when the first GL context is made

    results = []
    for task in args.tasks:
        for obs in args.obs:
            result = {**measure(task, obs, args), "one_core": args.one_core,
                      "torch_threads": torch.get_num_threads()}
            results.append(result)
            if args.json:
                print(json.dumps(result), flush=True)
            else:
                _print(result)
    if not args.json:
        print("\n| task | obs | raw env steps/s | TorchRL env steps/s | TorchRL / raw | "
              "pipeline us/step | encode ms/step | pixel training env steps/s |\n"
              "|---|---|---|---|---|---|---|---|")
        for r in results:
            obs = r["obs"] + (f" {r['image_size']}x{r['image_size']}" if r["image_size"] else "")
            pixel = (f"{r['encode_ms_per_step']:.1f} | {r['pixel_training_env_steps_per_s']:.0f}"
                     if "encode_ms_per_step" in r else "- | -")
            print(f"| {r['task']} | {obs} | {r['raw_steps_per_s']:.0f} | "
                  f"{r['torchrl_steps_per_s']:.0f} | {r['torchrl_over_raw']:.2f} | "
                  f"{r['torchrl_pipeline_us_per_step']:.0f} | {pixel} |")


def _print(result: dict) -> None:
    obs = result["obs"] + (f" {result['image_size']}x{result['image_size']}"
                           if result["image_size"] else "")
    print(f"task {result['task']}, {obs}, {result['steps']} control steps x "
          f"{result['repeats']} repeats, 1 torch thread"
          f"{', one core' if result['one_core'] else ''}, free motion "
          f"({result['steps_in_contact']} steps with contact)")
    print(f"  raw composer env         {result['raw_steps_per_s']:8.0f} steps/s (median)")
    print(f"  TorchRL env + transforms {result['torchrl_steps_per_s']:8.0f} steps/s (median)")
    print(f"  ratio TorchRL / raw      {result['torchrl_over_raw']:8.2f} "
          f"(+{result['torchrl_overhead_ms_per_step']:.2f} ms per step)")
    print(f"  TorchRL pipeline         {result['torchrl_pipeline_us_per_step']:8.0f} us per step "
          f"outside the composer env's step and reset (same loop)")
    if "encode_ms_per_step" in result:
        print(f"  encode one step's {result['cameras']} images ({result['encoder']}): "
              f"{result['encode_ms_per_step']:.1f} ms channels-last, "
              f"{result['encode_contiguous_ms_per_step']:.1f} ms contiguous "
              f"({result['encode_contiguous_over_channels_last']:.2f}x in one run); "
              f"pixel training env (render + "
              f"encode): {result['pixel_training_env_steps_per_s']:.0f} steps/s, "
              f"{result['pixel_training_env_ms_per_step']:.1f} ms per step")
    if "ms_per_image_kept_renderer" in result:
        print(f"  one wrist image: {result['ms_per_image_kept_renderer']:.2f} ms with the "
              f"renderer kept, {result['ms_per_image_physics_render']:.2f} ms through "
              f"physics.render")
    if "torchrl_us_per_step_without_physics" in result:
        print(f"  physics taken out: {result['torchrl_us_per_step_without_physics']:.0f} us per "
              f"step for the TorchRL env, {result['base_env_us_per_step_without_physics']:.0f} "
              f"us for its base env without transforms")
    if "physics_us_per_control_step_one_call" in result:
        print(f"  physics per control step: "
              f"{result['physics_us_per_control_step_one_call_per_physics_step']:.0f} us as "
              f"{reshil_envs.base.PHYSICS_SUBSTEPS} physics.step() calls, "
              f"{result['physics_us_per_control_step_one_call']:.0f} us as one call")


if __name__ == "__main__":
    main()
