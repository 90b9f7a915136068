"""Updates per second of the Res-HIL learner: ``TD3BCResidualLoss`` (its two critics run
as one batched forward, ``CriticMLP.forward_ensemble``, the default; through TorchRL's
vmapped call, as ``TD3Loss`` runs them; or in a plain loop, ``deactivate_vmap``; Adam as torch's fused kernel, the ``learner.fused_adam=true`` default,
or the per-tensor loop) against a plain-PyTorch update of the same networks and the same
math, and that update with its critics as one batched ensemble (the fastest eager form of
it found here), measured in one run.

One update = critic step (both critics, MSE, grad-norm clip 10), and every ``learner.policy_delay``
updates an actor step (-Q1 + residual penalty + masked BC, clip 1) and a soft target update.

    python benchmarks/update_speed.py                 # 1 thread, batch 64, 256x256 MLPs
    python benchmarks/update_speed.py --iterations 2000 --repeats 5 --json
    python benchmarks/update_speed.py --profile       # the matrix products' share
    python benchmarks/update_speed.py --critic-layer-norm   # the recipes' critics

``--critic-layer-norm`` puts LayerNorm after each critic's hidden layers in every learner,
as the recipes' critics have it (``networks.critic_layer_norm=true``).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import SoftUpdate

from reshil import networks
from reshil.loss import TD3BCResidualLoss
from reshil.networks import make_critic, make_residual_actor

GAMMA, TAU, NOISE, NOISE_CLIP = 0.97, 0.005, 0.2, 0.5
LAMBDA_RES, LAMBDA_BC, POLICY_DELAY = 0.005, 0.4, 2


def make_batches(count: int, batch: int, observation_dim: int, action_dim: int) -> list:
    g = torch.Generator().manual_seed(0)

    def rand(*shape):
        return torch.rand(*shape, generator=g) * 2 - 1

    return [TensorDict({
        "observation": rand(batch, observation_dim), "action_base": 0.5 * rand(batch, action_dim),
        "action": rand(batch, action_dim), "action_human": rand(batch, action_dim),
        "intervention": torch.rand(batch, 1, generator=g) < 0.5,
        "next": TensorDict({
            "observation": rand(batch, observation_dim),
            "action_base": 0.5 * rand(batch, action_dim),
            "reward_shaped": rand(batch, 1), "done": torch.zeros(batch, 1, dtype=torch.bool),
            "terminated": torch.zeros(batch, 1, dtype=torch.bool)}, batch_size=[batch]),
    }, batch_size=[batch]) for _ in range(count)]


class TorchRLLearner:
    """``TD3BCResidualLoss`` with TD3's update schedule; ``torch_vmap``: its critics through
    TorchRL's own vmapped call (what ``TD3Loss`` does) instead of one batched forward."""

    def __init__(self, observation_dim: int, action_dim: int, hidden: tuple[int, ...], *,
                 layer_norm: bool = False, deactivate_vmap: bool = False,
                 fused_adam: bool = True, torch_vmap: bool = False) -> None:
        self.loss = TD3BCResidualLoss.res_hil(
            make_residual_actor(observation_dim, action_dim, hidden=hidden),
            make_critic(observation_dim, action_dim, hidden=hidden, layer_norm=layer_norm),
            bounds=(-1.0, 1.0),
            gamma=GAMMA, lambda_res=LAMBDA_RES, lambda_bc=LAMBDA_BC,
            policy_noise=NOISE, noise_clip=NOISE_CLIP, deactivate_vmap=deactivate_vmap)
        if torch_vmap:
            from torchrl.objectives.utils import _vmap_func

            self.loss._vmap_qvalue_network00 = _vmap_func(
                self.loss.qvalue_network, randomness=self.loss.vmap_randomness)
        self.actor_params = list(self.loss.actor_network_params.values(True, True))
        self.critic_params = list(self.loss.qvalue_network_params.values(True, True))
        fused = fused_adam or None  # None: PyTorch's CPU default, the per-tensor loop
        self.actor_opt = torch.optim.Adam(self.actor_params, lr=3e-4, fused=fused)
        self.critic_opt = torch.optim.Adam(self.critic_params, lr=3e-4, fused=fused)
        self.updater = SoftUpdate(self.loss, tau=TAU)

    def update(self, batch: TensorDict, step: int) -> None:
        critic_loss, _ = self.loss.value_loss(batch)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critic_params, 10.0)
        self.critic_opt.step()
        if step % POLICY_DELAY == 0:
            actor_loss, _ = self.loss.actor_loss(batch)
            self.actor_opt.zero_grad()
            actor_loss.backward()
            nn.utils.clip_grad_norm_(self.actor_params, 1.0)
            self.actor_opt.step()
            self.updater.step()


class PlainLearner:
    """The same update written directly in PyTorch (what CleanRL's TD3 file does)."""

    def __init__(self, observation_dim: int, action_dim: int, hidden: tuple[int, ...], *,
                 layer_norm: bool = False) -> None:
        def mlp(inputs, outputs, norm=False):
            layers, width = [], inputs
            for h in hidden:
                layers += [nn.Linear(width, h), *([nn.LayerNorm(h)] if norm else []), nn.ReLU()]
                width = h
            return nn.Sequential(*layers, nn.Linear(width, outputs))

        self.layer_norm = layer_norm
        self.actor = mlp(observation_dim + action_dim, action_dim)
        self.critics = nn.ModuleList([mlp(observation_dim + action_dim, 1, layer_norm)
                                      for _ in range(2)])
        self.actor_target = copy.deepcopy(self.actor)
        self.critics_target = copy.deepcopy(self.critics)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=3e-4, fused=True)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=3e-4, fused=True)

    def residual(self, actor, observation, base):
        return torch.tanh(actor(torch.cat([observation, base], -1)))

    def update(self, batch: TensorDict, step: int) -> None:
        o, a, base = batch["observation"], batch["action"], batch["action_base"]
        nxt = batch["next"]
        with torch.no_grad():
            noise = (torch.randn_like(a) * NOISE).clamp(-NOISE_CLIP, NOISE_CLIP)
            next_action = (nxt["action_base"] + self.residual(
                self.actor_target, nxt["observation"], nxt["action_base"]) + noise).clamp(-1, 1)
            next_input = torch.cat([nxt["observation"], next_action], -1)
            next_q = torch.min(*(q(next_input) for q in self.critics_target))
            target = nxt["reward_shaped"] + GAMMA * (1 - nxt["terminated"].float()) * next_q
        current = torch.cat([o, a], -1)
        critic_loss = sum(((q(current) - target) ** 2).mean() for q in self.critics)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critics.parameters(), 10.0)
        self.critic_opt.step()
        if step % POLICY_DELAY == 0:
            residual = self.residual(self.actor, o, base)
            q1 = self.critics[0](torch.cat([o, base + residual], -1))
            human = batch["intervention"].squeeze(-1)
            bc = ((residual - (batch["action_human"] - base)) ** 2).sum(-1)[human].mean()
            actor_loss = (-q1.mean() + LAMBDA_RES * (residual ** 2).sum(-1).mean()
                          + LAMBDA_BC * bc)
            self.actor_opt.zero_grad()
            actor_loss.backward()
            nn.utils.clip_grad_norm_(self.actor.parameters(), 1.0)
            self.actor_opt.step()
            with torch.no_grad():
                for net, target_net in ((self.actor, self.actor_target),
                                        (self.critics, self.critics_target)):
                    for p, p_target in zip(net.parameters(), target_net.parameters()):
                        p_target.lerp_(p, TAU)


class EnsemblePlainLearner(PlainLearner):
    """``PlainLearner``'s math with the two critics as one batched ensemble (a ``baddbmm``
    per layer for both), gradient clipping on the foreach kernels and the target update
    as one foreach lerp: how fast this update can go in eager PyTorch on this machine,
    the reference a faster learner is measured against."""

    def __init__(self, observation_dim: int, action_dim: int, hidden: tuple[int, ...], *,
                 layer_norm: bool = False) -> None:
        super().__init__(observation_dim, action_dim, hidden, layer_norm=layer_norm)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.norm_weights = nn.ParameterList()
        self.norm_biases = nn.ParameterList()
        for critic_layers in zip(*self.critics):  # the plain critics' initial weights, stacked
            if isinstance(critic_layers[0], nn.Linear):
                self.weights.append(nn.Parameter(
                    torch.stack([layer.weight.detach().t() for layer in critic_layers])))
                self.biases.append(nn.Parameter(
                    torch.stack([layer.bias.detach() for layer in critic_layers]).unsqueeze(1)))
            elif isinstance(critic_layers[0], nn.LayerNorm):
                for name, stacked in (("weight", self.norm_weights),
                                      ("bias", self.norm_biases)):
                    stacked.append(nn.Parameter(torch.stack(
                        [getattr(layer, name).detach() for layer in critic_layers]).unsqueeze(1)))
        self.critic_params = [*self.weights, *self.biases, *self.norm_weights,
                              *self.norm_biases]
        self.target_weights = [w.detach().clone() for w in self.weights]
        self.target_biases = [b.detach().clone() for b in self.biases]
        self.target_norms = [[p.detach().clone() for p in self.norm_weights],
                             [p.detach().clone() for p in self.norm_biases]]
        self.critic_opt = torch.optim.Adam(self.critic_params, lr=3e-4, fused=True)
        self.actor_params = list(self.actor.parameters())
        self.online = [*self.actor_params, *self.critic_params]
        self.targets = [*self.actor_target.parameters(), *self.target_weights,
                        *self.target_biases, *self.target_norms[0], *self.target_norms[1]]

    def ensemble(self, weights, biases, x: torch.Tensor, norms=None) -> torch.Tensor:
        norm_weights, norm_biases = norms or (self.norm_weights, self.norm_biases)
        x = x.expand(weights[0].shape[0], *x.shape)
        for index, (weight, bias) in enumerate(zip(weights, biases)):
            x = torch.baddbmm(bias, x, weight)
            if index < len(weights) - 1:
                if self.layer_norm:
                    x = nn.functional.layer_norm(x, x.shape[-1:]) * norm_weights[index] \
                        + norm_biases[index]
                x = torch.relu(x)
        return x

    def update(self, batch: TensorDict, step: int) -> None:
        o, a, base = batch["observation"], batch["action"], batch["action_base"]
        nxt = batch["next"]
        with torch.no_grad():
            noise = (torch.randn_like(a) * NOISE).clamp(-NOISE_CLIP, NOISE_CLIP)
            next_action = (nxt["action_base"] + self.residual(
                self.actor_target, nxt["observation"], nxt["action_base"]) + noise).clamp(-1, 1)
            next_q = self.ensemble(self.target_weights, self.target_biases,
                                   torch.cat([nxt["observation"], next_action], -1),
                                   self.target_norms).amin(0)
            target = nxt["reward_shaped"] + GAMMA * (1 - nxt["terminated"].float()) * next_q
        q = self.ensemble(self.weights, self.biases, torch.cat([o, a], -1))
        critic_loss = (q - target).pow(2).mean((1, 2)).sum()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critic_params, 10.0, foreach=True)
        self.critic_opt.step()
        if step % POLICY_DELAY == 0:
            residual = self.residual(self.actor, o, base)
            q1 = torch.cat([o, base + residual], -1)
            for index, (weight, bias) in enumerate(zip(self.weights, self.biases)):
                q1 = torch.addmm(bias[0].detach(), q1, weight[0].detach())
                if index < len(self.weights) - 1:
                    if self.layer_norm:
                        q1 = nn.functional.layer_norm(q1, q1.shape[-1:]) \
                            * self.norm_weights[index][0].detach() \
                            + self.norm_biases[index][0].detach()
                    q1 = torch.relu(q1)
            human = batch["intervention"].squeeze(-1)
            bc = ((residual - (batch["action_human"] - base)) ** 2).sum(-1)[human].mean()
            actor_loss = (-q1.mean() + LAMBDA_RES * (residual ** 2).sum(-1).mean()
                          + LAMBDA_BC * bc)
            self.actor_opt.zero_grad()
            actor_loss.backward()
            nn.utils.clip_grad_norm_(self.actor_params, 1.0, foreach=True)
            self.actor_opt.step()
            with torch.no_grad():
                torch._foreach_lerp_(self.targets, self.online, TAU)


def rate(learner, batches: list, iterations: int) -> float:
    for step in range(20):  # warm-up
        learner.update(batches[step % len(batches)], step)
    start = time.perf_counter()
    for step in range(iterations):
        learner.update(batches[step % len(batches)], step)
    return iterations / (time.perf_counter() - start)


MATRIX_PRODUCTS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")


def profile_products(learner, batches: list, updates: int = 200) -> None:
    """Where an update's time goes: the matrix products' share, what no overhead cut can
    take away."""
    from torch.profiler import ProfilerActivity, profile

    rate(learner, batches, 20)
    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        for step in range(updates):
            learner.update(batches[step % len(batches)], step)
    events = profiler.key_averages()
    total = sum(event.self_cpu_time_total for event in events)
    products = sum(event.self_cpu_time_total for event in events
                   if event.key in MATRIX_PRODUCTS)
    print(f"{updates} updates under torch.profiler: {total / updates / 1000:.2f} ms each, of "
          f"which matrix products {products / updates / 1000:.2f} ms ({products / total:.0%})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=1000, help="updates per repeat")
    parser.add_argument("--repeats", type=int, default=5, help="medians are over repeats")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--observation-dim", type=int, default=28, help="the peg tasks' 28")
    parser.add_argument("--action-dim", type=int, default=6)
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--critic-layer-norm", action="store_true",
                        help="LayerNorm in every learner's critics, as the recipes have them")
    parser.add_argument("--wide-layer-inputs", type=int, default=None, metavar="N",
                        help="batched critic layers with N or more inputs compute (W x^T)^T "
                             "(reshil.networks.WIDE_LAYER_INPUTS, default "
                             f"{networks.WIDE_LAYER_INPUTS}): 1 for every layer, a large N "
                             "for none")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--profile", action="store_true",
                        help="instead: 200 updates of the ensemble plain learner under "
                             "torch.profiler, and the time per update in matrix products")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.wide_layer_inputs is not None:
        networks.WIDE_LAYER_INPUTS = args.wide_layer_inputs
    torch.manual_seed(0)
    hidden = tuple(args.hidden)
    batches = make_batches(32, args.batch, args.observation_dim, args.action_dim)
    if args.profile:
        profile_products(EnsemblePlainLearner(args.observation_dim, args.action_dim, hidden,
                                              layer_norm=args.critic_layer_norm), batches)
        return
    shape = dict(observation_dim=args.observation_dim, action_dim=args.action_dim,
                 hidden=hidden, layer_norm=args.critic_layer_norm)
    torchrl = TorchRLLearner(**shape)
    vmapped = TorchRLLearner(**shape, torch_vmap=True)
    looped = TorchRLLearner(**shape, deactivate_vmap=True)
    unfused = TorchRLLearner(**shape, fused_adam=False)
    plain = PlainLearner(**shape)
    ensemble = EnsemblePlainLearner(**shape)
    ours, vmaps, loops, singles, theirs, ensembles = [], [], [], [], [], []
    ratios, vmap_ratios, loop_ratios, fused_ratios = [], [], [], []
    for _ in range(args.repeats):  # interleaved: all see the same machine load
        ours.append(rate(torchrl, batches, args.iterations))
        vmaps.append(rate(vmapped, batches, args.iterations))
        loops.append(rate(looped, batches, args.iterations))
        singles.append(rate(unfused, batches, args.iterations))
        theirs.append(rate(plain, batches, args.iterations))
        ensembles.append(rate(ensemble, batches, args.iterations))
        ratios.append(ours[-1] / theirs[-1])
        vmap_ratios.append(ours[-1] / vmaps[-1])
        loop_ratios.append(loops[-1] / ours[-1])
        fused_ratios.append(ours[-1] / singles[-1])
    result = {"torchrl_updates_per_s": statistics.median(ours),
              "torchrl_vmap_updates_per_s": statistics.median(vmaps),
              "torchrl_loop_updates_per_s": statistics.median(loops),
              "torchrl_unfused_adam_updates_per_s": statistics.median(singles),
              "plain_updates_per_s": statistics.median(theirs),
              "plain_ensemble_updates_per_s": statistics.median(ensembles),
              "torchrl_over_plain": statistics.median(ratios),
              "batched_over_vmap": statistics.median(vmap_ratios),
              "loop_over_batched": statistics.median(loop_ratios),
              "fused_over_unfused_adam": statistics.median(fused_ratios),
              "batch": args.batch, "hidden": list(hidden), "threads": args.threads,
              "critic_layer_norm": args.critic_layer_norm,
              "wide_layer_inputs": networks.WIDE_LAYER_INPUTS,
              "iterations": args.iterations, "repeats": args.repeats}
    if args.json:
        print(json.dumps(result))
        return
    print(f"batch {args.batch}, MLPs {hidden}"
          f"{' (critics with LayerNorm)' if args.critic_layer_norm else ''}, obs "
          f"{args.observation_dim}, action {args.action_dim}, {args.threads} thread(s), "
          f"{args.repeats} x {args.iterations}")
    print(f"  TD3BCResidualLoss, critics batched    "
          f"{result['torchrl_updates_per_s']:7.0f} updates/s (median)")
    print(f"  TD3BCResidualLoss, TorchRL's vmap     "
          f"{result['torchrl_vmap_updates_per_s']:7.0f} updates/s (median)")
    print(f"  TD3BCResidualLoss, critics in a loop  "
          f"{result['torchrl_loop_updates_per_s']:7.0f} updates/s (median)")
    print(f"  TD3BCResidualLoss, per-tensor Adam    "
          f"{result['torchrl_unfused_adam_updates_per_s']:7.0f} updates/s (median)")
    print(f"  plain PyTorch                         "
          f"{result['plain_updates_per_s']:7.0f} updates/s (median)")
    print(f"  plain PyTorch, critics as an ensemble "
          f"{result['plain_ensemble_updates_per_s']:7.0f} updates/s (median)")
    print(f"  batched / plain                       {result['torchrl_over_plain']:7.2f}")
    print(f"  batched / TorchRL's vmap              {result['batched_over_vmap']:7.2f}")
    print(f"  loop / batched                        {result['loop_over_batched']:7.2f}")
    print(f"  fused / per-tensor Adam               {result['fused_over_unfused_adam']:7.2f}")


if __name__ == "__main__":
    main()
