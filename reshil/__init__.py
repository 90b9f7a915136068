"""reshil: human-in-the-loop residual reinforcement learning on TorchRL."""

from __future__ import annotations

import datetime
import importlib.metadata
import os
import pathlib
import platform
import subprocess

from reshil import gym_registration

__version__ = "0.1.0"

# The libraries whose numerics a dataset, a base policy or a run depends on: the same seed
# and code can give a different ACT base when one of them changes version.
NUMERIC_LIBRARIES = ("torch", "torchrl", "tensordict", "mujoco", "dm_control", "numpy")


def library_versions() -> dict[str, str]:
    """Python, reshil and ``NUMERIC_LIBRARIES`` versions, recorded beside every dataset,
    checkpoint and run so that a result that moves between machines can be traced."""
    versions = {"python": platform.python_version(), "reshil": __version__}
    for name in NUMERIC_LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


# Environment variables that make torch's, oneDNN's or MKL's kernels use another instruction
# set than the CPU's best: they change the numerics as much as another CPU does.
KERNEL_OVERRIDES = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA",
                    "MKL_ENABLE_INSTRUCTIONS", "MKL_CBWR")


def cpu_features() -> dict:
    """The instruction sets torch's CPU kernels pick from on this machine: ATen's vector
    capability, the extensions oneDNN and MKL dispatch on, and any variable in
    ``KERNEL_OVERRIDES`` that is set. Training the same seed on the same library versions
    gives other weights when these differ (forcing AVX2 on an AVX-512 machine changed a
    pretrained encoder's weights through each of ATen and oneDNN alone), so they key the
    default encoder's cache and are recorded wherever a run says where it ran."""
    import torch

    # torch.cpu's checks are the cpuinfo queries its own dispatch uses; they are private,
    # and this torch is pinned (constraints.txt)
    extensions = {"avx2": torch.cpu._is_avx2_supported,
                  "avx512": torch.cpu._is_avx512_supported,
                  "avx512_bf16": torch.cpu._is_avx512_bf16_supported,
                  "vnni": torch.cpu._is_vnni_supported,
                  "amx_tile": torch.cpu._is_amx_tile_supported,
                  "amx_fp16": torch.cpu._is_amx_fp16_supported}
    return {"capability": torch.backends.cpu.get_cpu_capability(),
            "extensions": [name for name, supported in extensions.items() if supported()],
            "overrides": {name: os.environ[name] for name in KERNEL_OVERRIDES
                          if name in os.environ}}


def provenance() -> dict:
    """Where and when a result is being made: the UTC time, the machine (CPU model, core
    count, system, ``cpu_features``) and, for reshil run from a git checkout, its commit
    and whether the checkout's tracked files differ from it (``commit`` and ``tree`` are
    None for an installed copy). Recorded in every run's config.json, so a table built from runs can
    say which commit, date and machine gave each."""
    source = pathlib.Path(__file__).resolve().parent
    commit = tree = None
    try:
        # this file tracked there: not some other repository reshil happens to sit in
        subprocess.run(["git", "-C", str(source), "ls-files", "--error-unmatch",
                        "__init__.py"], check=True, capture_output=True, timeout=10)
        commit = subprocess.run(["git", "-C", str(source), "rev-parse", "HEAD"], check=True,
                                capture_output=True, text=True, timeout=10).stdout.strip()
        changes = subprocess.run(["git", "-C", str(source), "status", "--porcelain",
                                  "--untracked-files=no"], check=True, capture_output=True,
                                 text=True, timeout=10).stdout.strip()
        tree = "modified" if changes else "clean"
    except (OSError, subprocess.SubprocessError):
        pass  # no git, or not a checkout: an installed reshil has no commit to name
    return {"utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "commit": commit, "tree": tree,
            "machine": {"cpu": _cpu_model(), "cores": os.cpu_count(),
                        "system": platform.platform(), "cpu_features": cpu_features()}}


def _cpu_model() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


gym_registration.register()
