"""Collection in its own process, beside the learner (``learner_mode=async``).

The paper's robot runs at 7 Hz while its learner trains in parallel. ``ActorProcess`` runs
TorchRL's ``Collector`` on the collection env in a child process: it steps the env (at
7 Hz of wall-clock time when ``realtime`` is on), runs its copy of the policy, and puts
every batch on a queue the learner drains. It never waits for the learner: a queue put
returns at once, and new weights are picked up between batches if there are any.

The learner publishes weights with ``publish(policy)``: they are copied into a
shared-memory staging copy under a lock, and the actor copies them into its own policy
under the same lock between two batches, so a policy call never reads half-updated
weights.

Why not TorchRL's ``AsyncCollector``: its worker runs an endless collector and starts the
next batch as soon as it hands one over, so when the learner stops at its budget the
worker has already executed transitions that never reach the learner. With a person in
the loop those are real robot time and real corrections. Here the child's ``Collector``
has the exact budget, and the last message says how many transitions the env stepped, so
``ActorProcess.produced`` can be checked against what the learner stored.
"""

from __future__ import annotations

import copy
import dataclasses
import multiprocessing as mp
import pickle
import queue
import traceback
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase


@dataclasses.dataclass(frozen=True)
class ActorFinished:
    """The actor's last message: its collector reached the budget."""

    produced: int  # transitions the env stepped, counted in the env (TransitionCounter)
    pacing: dict | None  # RealTimePacing.stats() in the actor, when the env was paced


@dataclasses.dataclass(frozen=True)
class ActorFailed:
    """The actor process raised; ``message`` holds its traceback."""

    message: str


class ActorProcess:
    """Runs ``Collector(make_env(), policy)`` for ``total_frames`` in a child process.

    Args:
      make_env: a picklable factory of the collection env (the child makes its own).
      policy: the exploration policy; the child works on a private copy.
      frames_per_batch, total_frames: as TorchRL's ``Collector``.
      seed: seeds torch in the child (exploration noise).
      threads: torch threads in the child.
    """

    def __init__(self, make_env: Callable[[], EnvBase], policy: TensorDictModuleBase, *,
                 frames_per_batch: int, total_frames: int, seed: int, threads: int = 1
                 ) -> None:
        context = mp.get_context("spawn")  # a fresh interpreter: no forked GL or threads
        self._staging = TensorDict.from_module(policy).data.clone().share_memory_()
        self._version = context.Value("q", 0)
        self._lock = context.Lock()
        self._queue = context.Queue()
        self.produced: int | None = None
        self.pacing: dict | None = None
        self._process = context.Process(
            target=_actor_main, name="reshil-actor", daemon=True,
            args=(make_env, policy, self._staging, self._version, self._lock, self._queue,
                  frames_per_batch, total_frames, seed, threads))
        self._process.start()

    def publish(self, policy: TensorDictModuleBase) -> None:
        """Makes ``policy``'s current weights the ones the actor loads next."""
        with self._lock:
            self._staging.update_(TensorDict.from_module(policy).data)
            self._version.value += 1

    def get(self, timeout: float) -> TensorDictBase | ActorFinished | None:
        """The next batch, the final ``ActorFinished``, or None if nothing arrived within
        ``timeout`` s. Raises if the actor failed or died."""
        try:
            item = self._queue.get(timeout=timeout)
        except queue.Empty:
            if self._process.is_alive():
                return None
            try:  # it may have exited right after its last put, still in the pipe
                item = self._queue.get(timeout=5.0)
            except queue.Empty:
                raise RuntimeError(f"the actor process died (exit code "
                                   f"{self._process.exitcode}) without a message") from None
        if isinstance(item, ActorFailed):
            self.close()
            raise RuntimeError(f"the actor process failed:\n{item.message}")
        if isinstance(item, ActorFinished):
            self.produced, self.pacing = item.produced, item.pacing
            return item
        return pickle.loads(item)

    def close(self) -> None:
        self._process.join(timeout=30)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join()


def _actor_main(make_env, policy, staging, version, lock, out, frames_per_batch,
                total_frames, seed, threads) -> None:
    from torchrl.collectors import Collector

    from reshil.realtime import RealTimePacing
    from reshil.transforms import InterventionTransform, TransitionCounter, find_transform

    try:
        torch.set_num_threads(threads)
        torch.manual_seed(seed)
        policy = copy.deepcopy(policy)  # private: never shares memory with the learner
        with lock:  # a copy into the private weights, not a view of the shared ones
            TensorDict.from_module(policy).data.update_(staging)
            seen = version.value
        env = make_env()
        collector = Collector(env, policy, frames_per_batch=frames_per_batch,
                              total_frames=total_frames, env_device="cpu",
                              storing_device="cpu", auto_register_policy_transforms=False)
        parent = mp.parent_process()
        for batch in collector:
            if parent is not None and not parent.is_alive():
                break  # the learner is gone: stop stepping (nobody would store it)
            # Bytes, not shared-memory tensors: the learner may read a batch after this
            # process has reused or freed its memory (or exited).
            out.put(pickle.dumps(batch.clone()))
            if version.value != seen:  # new weights: copied in between two batches
                with lock:
                    collector.update_policy_weights_(staging)
                    seen = version.value
        counter = find_transform(env, TransitionCounter)
        pacing = find_transform(env, RealTimePacing)
        intervention = find_transform(env, InterventionTransform)
        for operator in intervention.operators if intervention is not None else ():
            if hasattr(operator, "close"):  # a viewer reads the physics: close it first
                operator.close()
        collector.shutdown()
        out.put(ActorFinished(produced=counter.count if counter is not None else -1,
                              pacing=pacing.stats() if pacing is not None else None))
    except BaseException:  # noqa: BLE001 - reported to the learner, which raises it
        out.put(ActorFailed(traceback.format_exc()))


__all__ = ["ActorFailed", "ActorFinished", "ActorProcess"]
