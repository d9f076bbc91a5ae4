"""Versions, declared extras and machine facts: one helper for benchmark JSON and ``hmarl verify-install``."""

from __future__ import annotations

import os
import platform
import re
from importlib import metadata

#: This project's distribution name.
DISTRIBUTION = "hmarl-cbf"


def version(dist: str) -> str | None:
    """Installed version of a distribution, or ``None``."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def declared_extras() -> dict[str, list[str]]:
    """The optional-dependency groups ``pyproject.toml`` declares, as installed metadata has them:
    ``{extra: [distribution names]}`` in declaration order (empty when the package is not installed)."""
    try:
        meta = metadata.metadata(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return {}
    extras = {name: [] for name in meta.get_all("Provides-Extra") or []}
    for req in meta.get_all("Requires-Dist") or []:
        marker = re.search(r"""extra\s*==\s*["']([^"']+)["']""", req)
        if marker and marker.group(1) in extras:
            extras[marker.group(1)].append(re.split(r"[\s<>=!~;\[(]", req, maxsplit=1)[0])
    return extras


def machine_info(packages: tuple[str, ...] = ()) -> dict:
    """Platform, CPU and thread counts, and the versions of ``torch``, ``numpy``, this project and ``packages``."""
    import torch

    info = {"platform": platform.platform(), "processor": platform.processor(), "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    for dist in ("torch", "numpy", DISTRIBUTION, *packages):
        info[dist] = version(dist)
    return info
