"""The online training loop: ``train(setup, config, run_dir)``.

It reads top to bottom in the order it runs: collect a batch (exploration noise on the
residual, the operator in the loop), store it (the buffers' transforms make stored rows of
it: layout, reward shaping, n-step), update at ``learner.utd_ratio`` (the recipe's learner), and
at every evaluation point evaluate (``reshil.evaluation``), log, write the run folder
(``reshil.run_folder``) and checkpoint. A resumed run goes on exactly as the one that
never stopped (``Collection``, ``_restore``).

What is trained and how it is wired (env, base policy, actor, loss) is a recipe's job
(``reshil.recipes``); this module only runs it.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import random
import time
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from reshil import files, keys
from reshil.buffers import PairedReplayBuffer
from reshil.config import TRANSITIONS_PER_MINUTE, TrainConfig
from reshil.demos import observation_facts
from reshil.encoder import load_encoder
from reshil.evaluation import evaluate_actor, film_actor
from reshil.learners import LOSS_TERMS, SACLearner, TD3Learner
from reshil.report import percent
from reshil.run_folder import (POLICY_FORMAT, STATE_FORMAT, RunFolder, forget_logged_after,
                               hyperparameters, log_row)


@dataclasses.dataclass
class Setup:
    """What a recipe wires for ``train``.

    Attributes:
      env: the collection env (the residual and intervention transforms inside it); None
        in async mode, where the actor process makes its own with ``make_env``.
      make_env: a picklable factory of the collection env (for the actor process).
      policy: the exploration policy the collector runs (writes ``action``: the residual).
      actor: the residual actor, evaluated without noise; ``policy`` shares its weights.
      eval_env: an env with the residual transform and no operator; batched (sub-envs
        evaluated side by side) or not.
      eval_configs: the fixed evaluation configurations; ``set_configs(configs)`` pins the
        next reset of ``eval_env``'s first ``len(configs)`` sub-envs to them (a list of one
        for an unbatched env).
      learner: the update (``TD3Learner``, ``SACLearner``); None for a frozen policy,
        which ``train`` only evaluates (the ``act`` recipe).
      buffers: the paired replay buffers, demo buffer already filled; collected batches go
        in as they are, their transform makes stored rows of them (``reshil.storing``: the
        stored layout, the reward shaping, n-step returns).
      random_states: numpy generators outside torch (env, operator, evaluation sub-envs)
        a checkpoint saves.
      episode_start: the states of the collection env's generators (``random_states``
        names) at the start of its running episode; with that episode's actions, a
        checkpoint replays it on resume, so a resumed run continues exactly (sync mode).
      policy_file: what ``policy.pt`` holds besides the actor weights (base checkpoint,
        sizes), so ``reshil eval --policy run:DIR`` can rebuild the policy.
      base_files: the files the run's base comes from (``checkpoint``: the base policy,
        ``demos``: the demonstration dataset), which a new run copies into its folder
        (``RunFolder.keep_base``) so that the folder rebuilds anywhere.
      success_key: the evaluation env's success flag, read at each episode's last step
        (reshil's tasks write ``("next", "success")``); None for a task with none, whose
        ``success_rate`` and ``mean_cycle_time_s`` are then empty.
      lenient_success_key: a looser success flag, read likewise where the evaluation env
        writes it (reshil's vent writes ``("next", "lenient_success")``: a lid pushed through
        counts); ``success_rate_lenient`` is empty where it does not.
      episode_start: None for a collection env whose episode cannot be replayed: a resumed
        run then starts a new episode at the checkpoint (as async mode does).
    """

    env: EnvBase | None
    policy: TensorDictModuleBase
    actor: TensorDictModuleBase
    eval_env: EnvBase
    eval_configs: list
    set_configs: Callable[[list], None]
    learner: TD3Learner | SACLearner | None
    buffers: PairedReplayBuffer | None
    random_states: dict[str, np.random.RandomState]
    policy_file: dict
    device: torch.device = torch.device("cpu")
    make_env: Callable[[], EnvBase] | None = None
    episode_start: Callable[[], dict[str, tuple]] | None = None
    success_key: tuple | str | None = ("next", "success")
    lenient_success_key: tuple | str | None = ("next", "lenient_success")
    base_files: dict = dataclasses.field(default_factory=dict)



def _random_state_to_tensors(state: np.random.RandomState) -> dict:
    name, key, position, has_gauss, cached = state.get_state()
    return {"name": name, "key": torch.from_numpy(key.astype(np.int64)),
            "position": int(position), "has_gauss": int(has_gauss), "cached": float(cached)}


def _random_state_from_tensors(state: np.random.RandomState, saved: dict) -> None:
    state.set_state((saved["name"], saved["key"].numpy().astype(np.uint32),
                     saved["position"], saved["has_gauss"], saved["cached"]))




# ---------------------------------------------------------------------------- the loop

@dataclasses.dataclass
class Counters:
    """What a run has done so far (saved in checkpoints)."""

    transitions: int = 0
    human_transitions: int = 0
    episodes: int = 0
    next_eval: int = 0
    window_transitions: int = 0
    window_human: int = 0
    # Episodes that ended in this window, those of them the operator took over at least
    # once, and whether the running episode has been taken over so far.
    window_episodes: int = 0
    window_taken_over: int = 0
    episode_taken_over: bool = False
    wall_s: float = 0.0
    update_debt: float = 0.0  # fractional updates owed at a non-integer utd_ratio
    # Wall seconds by phase (timing.json); collect_s is sync mode only (in async mode the
    # actor process collects).
    collect_s: float = 0.0
    update_s: float = 0.0
    evaluate_s: float = 0.0
    checkpoint_s: float = 0.0
    # CPU seconds of the training process, all its threads (in async mode not the actor
    # process's): unlike the wall clock, not inflated while the process is stopped or
    # waits for a core. None: resumed from a checkpoint from before it was counted.
    cpu_s: float | None = None


def count_takeovers(counters: Counters, intervention: torch.Tensor,
                    done: torch.Tensor) -> None:
    """Counts the episodes that end in a batch of consecutive transitions, and those the
    operator took control of at least once; an episode may span batches."""
    for human, ends in zip(intervention.reshape(-1).tolist(), done.reshape(-1).tolist()):
        counters.episode_taken_over |= human
        if ends:
            counters.window_episodes += 1
            counters.window_taken_over += counters.episode_taken_over
            counters.episode_taken_over = False


def _mean_terms(terms: list[dict]) -> dict:
    return {name: (float(np.mean(values)) if (values := [t[name] for t in terms if name in t])
                   else None) for name in LOSS_TERMS}


class Collection:
    """Sync mode's collection: the exploration policy steps the collection env with
    TorchRL's ``step_and_maybe_reset``, ``frames`` transitions a batch, and the running
    episode's actions are kept.

    Why not TorchRL's ``Collector``: it always starts with a reset, and a resumed run must
    continue the episode that was running at its checkpoint. ``start(replay)`` rebuilds
    that episode instead: the env's and the operator's generators set back to the
    episode's start, a reset, and the saved actions stepped again (the physics, the base
    policy's chunks and the operator are deterministic given those). The generators must
    then be where the checkpoint saved them, or the resume stops with an error.
    """

    def __init__(self, setup: Setup) -> None:
        self.setup = setup
        self.actions: list[torch.Tensor] = []
        self.carrier: TensorDictBase | None = None

    def start(self, replay: dict | None = None, expected: dict | None = None) -> None:
        env = self.setup.env
        with torch.no_grad():
            if replay is None:
                self.carrier = env.reset()
                return
            for name, saved in replay["start"].items():
                _random_state_from_tensors(self.setup.random_states[name], saved)
            torch_state = torch.get_rng_state()
            self.carrier = env.reset()
            for action in replay["actions"]:
                self.carrier.set(keys.ACTION, action.clone())
                out, self.carrier = env.step_and_maybe_reset(self.carrier)
                self.actions.append(action.clone())
                if out.get(("next", keys.DONE)).any():
                    raise RuntimeError("resume: the replayed episode ended before the "
                                       "checkpoint did; the run cannot continue exactly")
            torch.set_rng_state(torch_state)
        for name in replay["start"]:
            now = _random_state_to_tensors(self.setup.random_states[name])
            if not torch.equal(now["key"], expected[name]["key"]) or \
                    now["position"] != expected[name]["position"]:
                raise RuntimeError(f"resume: replaying the running episode did not bring the "
                                   f"{name} generator back to its checkpoint (another "
                                   "library version or thread count?); the run cannot "
                                   "continue exactly")

    def batch(self, frames: int) -> TensorDictBase:
        """The next ``frames`` transitions, ``[frames]``."""
        env, steps = self.setup.env, []
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            for _ in range(frames):
                carrier = self.setup.policy(self.carrier.to(self.setup.device)).to("cpu")
                self.actions.append(carrier.get(keys.ACTION).clone())
                out, self.carrier = env.step_and_maybe_reset(carrier)
                if out.get(("next", keys.DONE)).any():
                    self.actions.clear()
                steps.append(out)
        return torch.stack(steps)

    def state(self) -> dict | None:
        """The running episode: its generators' start states and its actions so far (None
        before the first reset)."""
        if self.carrier is None or self.setup.episode_start is None:
            return None  # not started, or an env that cannot replay its episode
        start = self.setup.episode_start()
        shape = self.setup.env.full_action_spec[keys.ACTION].shape
        return {"start": {name: _random_state_to_tensors(_generator(state))
                          for name, state in start.items()},
                "actions": torch.stack(self.actions) if self.actions
                else torch.zeros(0, *shape)}


def _generator(state: tuple) -> np.random.RandomState:
    generator = np.random.RandomState()
    generator.set_state(state)
    return generator


def train(setup: Setup, config: TrainConfig, run_dir: str | pathlib.Path, *,
          recipe: str, resume: bool = False, logger=None,
          progress: bool = True) -> list[dict]:
    """Runs (or resumes) a training run into ``run_dir``; returns the metric rows."""
    folder = RunFolder(run_dir)
    folder.lock()
    try:
        folder.clean()  # what a crash left: staging files, checkpoints not pointed at
        if setup.learner is None:
            return _evaluate_frozen(setup, config, folder, recipe=recipe, logger=logger)
        return _train(setup, config, folder, recipe=recipe, resume=resume, logger=logger,
                      progress=progress)
    finally:
        folder.unlock()


def _train(setup: Setup, config: TrainConfig, folder: RunFolder, *, recipe: str,
           resume: bool, logger, progress: bool) -> list[dict]:
    from tqdm import tqdm

    budget = config.budget_transitions()
    eval_every = config.eval_every_transitions()
    counters, rows, replay = Counters(), [], None
    if resume and folder.latest_checkpoint() is not None:
        counters, rows, replay = _restore(setup, folder)
        if budget < counters.transitions:
            raise ValueError(f"{folder.path} has collected {counters.transitions} transitions "
                             f"already, beyond a budget of {budget}")
        folder.record_resume(config)  # the budget may have been extended
        _keep_base(setup, folder)  # a folder from before runs kept their base keeps it now
    else:  # a new run, or one stopped before its first checkpoint: from the start
        _keep_base(setup, folder)
        folder.write_config(recipe, config, _config_facts(setup, config))
    if logger is not None:
        forget_logged_after(logger, folder.path / "logs", counters.transitions if rows else -1)
        if not rows:  # a new run (or one that never reached its first row): log its config
            logger.log_hparams(hyperparameters(recipe, config))
    collection = Collection(setup) if setup.env is not None else None  # None: async
    started = time.perf_counter() - counters.wall_s
    if not rows:
        counters.cpu_s = 0.0  # counted from the start
    cpu_started = time.process_time() - (counters.cpu_s or 0.0)

    def count_cpu() -> None:
        if counters.cpu_s is not None:
            counters.cpu_s = time.process_time() - cpu_started
    terms: list[dict] = []
    live = {"success": "-"}  # the progress bar's: last evaluation, and this window's ratio

    def evaluate_log_checkpoint() -> None:
        counters.wall_s = time.perf_counter() - started
        count_cpu()
        clock = time.perf_counter()
        result = evaluate_actor(setup)
        counters.evaluate_s += time.perf_counter() - clock
        row = {"transitions": counters.transitions,
               "simulated_minutes": counters.transitions / TRANSITIONS_PER_MINUTE,
               "wall_s": round(counters.wall_s, 1), "updates": setup.learner.updates,
               "episodes": counters.episodes, **result,
               # none before any transition: no made-up 0 at the start of the curves
               "intervention_ratio": (counters.human_transitions / counters.transitions
                                      if counters.transitions else None),
               "intervention_ratio_window": (counters.window_human
                                             / counters.window_transitions
                                             if counters.window_transitions else None),
               "episodes_window": counters.window_episodes,
               "taken_over_window": (counters.window_taken_over / counters.window_episodes
                                     if counters.window_episodes else None),
               **_mean_terms(terms)}
        rows.append(row)
        terms.clear()
        counters.window_transitions = counters.window_human = 0
        counters.window_episodes = counters.window_taken_over = 0
        counters.next_eval = counters.transitions + eval_every
        folder.write_metrics(rows)
        folder.plot(rows, title=f"{recipe} ({config.task}, seed {config.seed})",
                    start_label=_start_label(setup, config))
        if logger is not None:
            log_row(logger, row)
        clock = time.perf_counter()
        _checkpoint(setup, folder, counters, collection)
        counters.checkpoint_s += time.perf_counter() - clock
        folder.write_timing(counters, time.perf_counter() - started)
        live["success"] = percent(row["success_rate"])

    bar = tqdm(total=budget, initial=counters.transitions, unit="transition",
               desc=f"{recipe} {config.task} seed {config.seed}", disable=not progress)

    def store(batch: TensorDictBase) -> None:
        """Count what a collected batch did, store it (the buffers' transforms shape it,
        holding rows back until final), and owe its updates once learning has started."""
        human = int(batch["next", keys.INTERVENTION].sum())
        counters.transitions += batch.shape[0]
        counters.human_transitions += human
        counters.window_transitions += batch.shape[0]
        counters.window_human += human
        counters.episodes += int(batch["next", keys.DONE].sum())
        count_takeovers(counters, batch["next", keys.INTERVENTION], batch["next", keys.DONE])
        bar.update(batch.shape[0])
        bar.set_postfix(success=live["success"], interventions=(
            f"{counters.window_human / max(counters.window_transitions, 1):.2f}"),
            refresh=False)
        setup.buffers.extend(batch)
        if len(setup.buffers.online) >= config.learner.learning_starts:
            counters.update_debt += batch.shape[0] * config.learner.utd_ratio

    def update() -> None:
        clock = time.perf_counter()
        counters.update_debt -= 1
        sample = setup.buffers.sample(config.replay.batch_size).to(setup.device)
        terms.append(setup.learner.update(sample))
        counters.update_s += time.perf_counter() - clock

    if not rows:
        evaluate_log_checkpoint()  # the starting point: the base policy alone (zero init)
    remaining = budget - counters.transitions
    if remaining > 0 and config.is_async():
        report = _collect_and_learn_async(setup, config, remaining, store, update, counters,
                                          rows, evaluate_log_checkpoint)
        files.atomic_write_json(folder.path / "actor.json", report)
    elif remaining > 0:
        collection.start(replay, expected=replay and replay["expected"])
        while counters.transitions < budget:
            clock = time.perf_counter()
            # Collect, then shape and store both buffers.
            frames = min(config.collection.frames_per_batch, budget - counters.transitions)
            store(collection.batch(frames))
            counters.collect_s += time.perf_counter() - clock
            # Update at the update-to-data ratio once learning has started.
            while counters.update_debt >= 1:
                update()
            # Evaluate, log and checkpoint at fixed intervals.
            if counters.transitions >= counters.next_eval or counters.transitions >= budget:
                evaluate_log_checkpoint()
    # The run is over: what the buffers' transforms hold back is final now.
    setup.buffers.flush()
    bar.close()
    clock = time.perf_counter()
    _film_final(setup, config, folder)
    counters.evaluate_s += time.perf_counter() - clock
    count_cpu()
    folder.write_timing(counters, time.perf_counter() - started)
    return rows


def _collect_and_learn_async(setup: Setup, config: TrainConfig, remaining: int,
                             store: Callable, update: Callable, counters: Counters,
                             rows: list[dict], evaluate_log_checkpoint: Callable) -> dict:
    """``collection.learner_mode=async``: an actor process (``reshil.actor``) collects while this
    process stores what arrives and updates continuously, at most ``learner.utd_ratio`` updates
    per stored transition (the same updates as sync mode, at the learner's own pace).
    Weights go to the actor every ``collection.weight_sync_every`` updates. At an evaluation point
    the learner stops storing until it has done the updates owed up to there, so a row
    means what it means in sync mode (the same transitions and updates).
    Every transition the actor steps is stored: the check at the end raises if not.
    Returns the actor's report (RUN_DIR/actor.json): transitions produced and received,
    and its pacing statistics when it ran in real time."""
    from reshil.actor import ActorFinished, ActorProcess

    if setup.make_env is None:
        raise ValueError("collection.learner_mode=async needs the recipe's collection env factory "
                         "(Setup.make_env)")
    actor = ActorProcess(setup.make_env, setup.policy, total_frames=remaining,
                         frames_per_batch=min(config.collection.frames_per_batch, remaining),
                         seed=config.seed, threads=config.threads)
    first_index, received, finished = None, 0, None
    updates_since_sync = 0
    try:
        while True:
            # Store what has arrived, unless an evaluation is due: then the batches wait in
            # the queue (the actor does not) until the learner has done the updates owed
            # for the data up to that point, as sync mode has at its evaluations.
            due = counters.transitions >= counters.next_eval
            if finished is None and not due:
                item = actor.get(timeout=0.2 if counters.update_debt < 1 else 0.0)
                if isinstance(item, ActorFinished):
                    finished = item
                elif item is not None:
                    index = item["next", keys.TRANSITION_INDEX].reshape(-1)
                    first_index = int(index[0]) if first_index is None else first_index
                    expected = torch.arange(first_index + received,
                                            first_index + received + index.numel())
                    if not torch.equal(index, expected):
                        raise RuntimeError(f"transitions from the actor arrived out of order "
                                           f"or with a gap: got {index.tolist()}, expected "
                                           f"{expected.tolist()}")
                    received += index.numel()
                    store(item)
                    continue  # drain the queue before updating
            # Update, and sync weights to the actor at the configured period.
            if counters.update_debt >= 1:
                update()
                updates_since_sync += 1
                if updates_since_sync >= config.collection.weight_sync_every:
                    actor.publish(setup.policy)
                    updates_since_sync = 0
                continue
            # Caught up: evaluate, log and checkpoint at fixed intervals, and at the end.
            if due or (finished is not None and rows[-1]["transitions"] < counters.transitions):
                evaluate_log_checkpoint()
            elif finished is not None:
                break
    finally:
        actor.close()
    if finished.produced != received:
        raise RuntimeError(f"the actor stepped {finished.produced} transitions but the "
                           f"learner received {received}")
    return {"produced": finished.produced, "received": received, "pacing": finished.pacing}


def _evaluate_frozen(setup: Setup, config: TrainConfig, folder: RunFolder, *, recipe: str,
                     logger=None) -> list[dict]:
    """A frozen policy on the training schedule. Nothing is collected or learned, and its
    evaluation is deterministic (fixed configurations, no noise, no operator), so it is
    evaluated once and that result is the row of every evaluation point."""
    _keep_base(setup, folder)
    folder.write_config(recipe, config, _config_facts(setup, config))
    result = evaluate_actor(setup)
    every, budget = config.eval_every_transitions(), config.budget_transitions()
    points = sorted({*range(0, budget, every), budget})
    rows = [{"transitions": t, "simulated_minutes": t / TRANSITIONS_PER_MINUTE,
             "wall_s": 0.0, "updates": 0, "episodes": 0, **result} for t in points]
    folder.write_metrics(rows)
    folder.plot(rows, title=f"{recipe} ({config.task}, seed {config.seed})",
                start_label=_start_label(setup, config))
    if logger is not None:
        logger.log_hparams(hyperparameters(recipe, config))
        for row in rows:
            log_row(logger, row)
    _film_final(setup, config, folder)
    return rows


def _film_final(setup: Setup, config: TrainConfig, folder: RunFolder) -> None:
    """The final policy on the first ``evaluation.videos`` evaluation episodes, filmed into
    RUN_DIR/videos (replacing an earlier end's, as a resumed run's). A recipe on an env
    that is not one of reshil's tasks has no cameras to film."""
    from reshil import tasks

    if not config.evaluation.videos or not tasks.is_task_env(setup.eval_env):
        return
    target = folder.path / "videos"
    staging = files.staging_path(target)
    files.remove(staging)
    film_actor(setup, staging, episodes=config.evaluation.videos)
    files.remove(target)
    os.replace(staging, target)


def _start_label(setup: Setup, config: TrainConfig) -> str:
    """What the first evaluation is: a residual run with a zero-initialised residual
    starts as its base alone, others as their untrained policy."""
    demos = setup.policy_file.get("base_demonstrations")
    if setup.policy_file.get("base_checkpoint") and config.networks.zero_init:
        return f"the base alone (ACT-{demos})" if demos else "the base alone"
    return "at the start of training"


def _config_facts(setup: Setup, config: TrainConfig) -> dict:
    """What config.json records besides the config: what ``policy.pt`` holds, and the
    observations (``demos.observation_facts``). A pixel run's encoder is named by its
    fingerprint, as the caches name it, so the record holds when its file is replaced."""
    encoder = setup.base_files.get("encoder")
    fingerprint = None if encoder is None else load_encoder(encoder).fingerprint()
    return {"policy_file": setup.policy_file,
            "observation": observation_facts(config.obs, config.image_size, fingerprint)}


def _keep_base(setup: Setup, folder: RunFolder) -> None:
    """The run's base copied into its folder, and ``policy.pt`` naming it there."""
    kept = folder.keep_base(setup.base_files)
    if "checkpoint" in kept:
        setup.policy_file = {**setup.policy_file, "base_checkpoint": kept["checkpoint"]}


def _checkpoint(setup: Setup, folder: RunFolder, counters: Counters,
                collection: Collection | None) -> None:
    state = {
        "format": STATE_FORMAT,
        "counters": dataclasses.asdict(counters),
        "policy": setup.policy.state_dict(),
        "learner": setup.learner.state_dict(),
        "rng": {"torch": torch.get_rng_state(),
                "numpy": _random_state_to_tensors(_global_numpy_state()),
                "python": random.getstate(),
                **{name: _random_state_to_tensors(state)
                   for name, state in setup.random_states.items()}},
        # sync mode: the running episode, replayed on resume (None: not started, or async)
        "episode": None if collection is None else collection.state(),
    }
    folder.save_checkpoint(f"transitions-{counters.transitions:08d}", state, setup.buffers)
    folder.write_policy({**setup.policy_file, "format": POLICY_FORMAT,
                         "transitions": counters.transitions,
                         "actor": setup.actor.state_dict()})


def _global_numpy_state() -> np.random.RandomState:
    state = np.random.RandomState()
    state.set_state(np.random.get_state())
    return state


def _restore(setup: Setup, folder: RunFolder) -> tuple[Counters, list[dict], dict | None]:
    """Networks, optimisers, targets, both buffers (with the rows their transforms hold
    back), counters and RNG states from the last checkpoint, and the running episode to
    replay (sync mode).

    In async mode the actor process's env cannot be replayed: the episode that was running
    is cut there, the rows the transforms held are stored as they were, and collection
    restarts with a new episode."""
    state, checkpoint = folder.load_checkpoint()
    known = {field.name for field in dataclasses.fields(Counters)}
    if not set(state["counters"]) <= known:
        raise files.DataFileError(f"{checkpoint / 'state.pt'}: unknown counters "
                                  f"{sorted(set(state['counters']) - known)}")
    counters = Counters(**state["counters"])  # a checkpoint older than a field: its default
    try:
        setup.policy.load_state_dict(state["policy"])
        setup.learner.load_state_dict(state["learner"])
    except (RuntimeError, KeyError, ValueError) as error:
        raise files.DataFileError(f"{checkpoint / 'state.pt'}: its networks do not fit this "
                                  f"run's ({str(error).splitlines()[0][:160]})") from None
    setup.buffers.loads(checkpoint / "buffers")
    rng = state["rng"]
    missing = [name for name in ("torch", "numpy", "python", *setup.random_states)
               if name not in rng]
    if missing:
        raise files.DataFileError(f"{checkpoint / 'state.pt'}: no saved state of the "
                                  f"{missing[0]} generator")
    torch.set_rng_state(rng["torch"])
    numpy_state = np.random.RandomState()
    _random_state_from_tensors(numpy_state, rng["numpy"])
    np.random.set_state(numpy_state.get_state())
    random.setstate(_as_tuple(rng["python"]))
    for name, generator in setup.random_states.items():
        _random_state_from_tensors(generator, rng[name])
    replay = state.get("episode")
    if replay is not None:
        replay = {**replay, "expected": {name: rng[name] for name in replay["start"]}}
    if setup.env is None or replay is None:  # async, or an older checkpoint: cut there
        counters.episode_taken_over = False
        setup.buffers.flush()
        replay = None
    rows = [row for row in folder.read_metrics() if row["transitions"] <= counters.transitions]
    if not rows or rows[-1]["transitions"] != counters.transitions:
        # the row of an evaluation point is written before its checkpoint
        raise files.DataFileError(f"{folder.metrics} has no row for the checkpoint at "
                                  f"{counters.transitions} transitions (truncated or altered)")
    return counters, rows, replay


def _as_tuple(value):
    return tuple(_as_tuple(item) for item in value) if isinstance(value, (list, tuple)) \
        else value


